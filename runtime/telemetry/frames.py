"""Turn a cycle's record into its telemetry structs (one per topic), and detect events."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.controller import CycleRecord
from minihumanoid.controllers.gait import GaitCommand, step_limited
from minihumanoid.controllers.params import GaitParams
from minihumanoid.runtime.telemetry.types import (
    TOPIC_OF,
    CanBus,
    Com,
    Command,
    Event,
    Feet,
    Ik,
    Joints,
    Timing,
)


def _v(x: np.ndarray) -> list[float]:
    return np.asarray(x, dtype=float).tolist()  # one C call, not a Python loop per element


def _sole_ref(position: np.ndarray, yaw: float) -> list[float]:
    return [float(position[0]), float(position[1]), float(position[2]), 0.0, 0.0, float(yaw)]


# what cycle_messages returns, in order, and their topics (the daemon's publisher builds
# them off the loop: TelemetryPublisher.offer_built)
CYCLE_MESSAGE_TYPES = (Com, Joints, Feet, Ik, Timing, Command)
CYCLE_TOPICS = tuple(TOPIC_OF[kind] for kind in CYCLE_MESSAGE_TYPES)


def cycle_messages(record: CycleRecord, joint_names: list[str], coupling: str, timing: Timing) -> list:
    """The per-cycle telemetry of one record and the loop's ``timing`` of it (the daemon's
    also carries period, lateness, overruns and phases), one of each ``CYCLE_MESSAGE_TYPES``
    in that order."""
    t = record.t_s
    est, com, gait, cmd = record.estimate, record.com, record.gait, record.command
    step = gait.footstep
    return [
        Com(
            t=t,
            desired=_v(gait.desired.position_m),
            desired_vel=_v(gait.desired.velocity_m_s),
            desired_zmp=_v(gait.desired.zmp_m),
            ref=_v(com.state.position_m),
            ref_vel=_v(com.state.velocity_m_s),
            actual=_v(est.com.position_m),
            actual_vel=_v(est.com.velocity_m_s),
            zmp_cmd=_v(com.zmp_cmd_m),
            zmp_ref=_v(com.zmp_ref_m),
            fz_cmd=com.fz_cmd_n,
            fz_ref=com.fz_ref_n,
            vlf_force=_v(com.vlf_accel_m_s2),
            coupling=coupling,
        ),
        Joints(
            t=t,
            name=joint_names,
            q_ref=_v(record.q_ref[7:]),
            q=_v(est.q[7:]),
            dq=_v(est.dq_joints_rad_s),
            tau=_v(est.tau_joints_nm),
            base=_v(est.q[:7]),
        ),
        Feet(
            t=t,
            support=gait.support,
            left_ref=_sole_ref(gait.left_sole_m, gait.left_yaw_rad),
            left=_v(est.left_sole),
            right_ref=_sole_ref(gait.right_sole_m, gait.right_yaw_rad),
            right=_v(est.right_sole),
            next_step=None if step is None else [step.x, step.y, step.yaw],
        ),
        Ik(
            t=t,
            status=str(record.ik.status),
            iterations=record.ik.iterations,
            solve_us=record.ik.solve_us,
            errors=record.ik_residual.norms(),
        ),
        timing,
        Command(
            t=t, vx=cmd.vx_m_s, vy=cmd.vy_m_s, yaw_rate=cmd.yaw_rate_rad_s, d_z=cmd.height_m, mode=cmd.mode
        ),
    ]


def can_bus_messages(buses: list, loads: dict, t: float) -> list[CanBus]:
    """The ``can`` topic: one message per bus (``ServoBus`` running totals and faults)."""
    out = []
    for bus in buses:
        c = bus.counters
        out.append(
            CanBus(
                t=t,
                bus=bus.name,
                sent=c.sent,
                received=c.received,
                missing=c.missing,
                late=c.late,
                duplicated=c.duplicated,
                malformed=c.malformed,
                adjusted=c.adjusted,
                tx_errors=c.tx_errors,
                load=loads[bus.name].load,
                faults=[str(fault) for fault in bus.faults],  # the messages (msgspec: plain str)
                backlog_cut=c.backlog_cut,
            )
        )
    return out


@dataclass
class EventDetector:
    """Lifecycle events from consecutive records: command changes (and a command the gait's
    step limits make slower), IK status changes, safety interventions."""

    # the pattern generator's parameters: a command its step limits clamp is said so
    gait: GaitParams | None = None
    last_command: GaitCommand | None = None
    last_ik_status: str | None = None
    clamping: bool = False

    def events(self, record: CycleRecord) -> list[Event]:
        t = record.t_s
        out = []
        cmd = record.command
        if cmd is not self.last_command and cmd != self.last_command:  # (most cycles: the same one)
            out.append(
                Event(
                    t,
                    "info",
                    "command",
                    f"{cmd.mode}: vx {cmd.vx_m_s:+.3f} m/s, vy {cmd.vy_m_s:+.3f} m/s, "
                    f"yaw rate {cmd.yaw_rate_rad_s:+.3f} rad/s, d_z {cmd.height_m:.3f} m",
                )
            )
            self.last_command = cmd
            limited = step_limited(cmd, self.gait) if self.gait is not None else None
            if limited is not None:
                out.append(Event(t, "warning", "command", f"the walk is slower than commanded: {limited}"))
        status = record.ik.status  # (a StrEnum: compared and formatted as its text)
        if status != self.last_ik_status:
            level = "warning" if status in ("infeasible", "held") else "info"
            detail = {
                "converged": "every IK task met",
                "limited": "the COM target is out of reach: the COM gives way, the soles hold",
                "infeasible": "the soles cannot be held (level 0 not met)",
                "held": "the robot is not answering (a bus silent): the plan and the last command hold",
            }[status]
            out.append(Event(t, level, "ik_status", f"IK {status}: {detail}"))
            self.last_ik_status = status
        if record.safety.rejected:
            out.append(
                Event(t, "error", "safety", "non-finite joint reference rejected; holding the last command")
            )
        if record.safety.clamped and not self.clamping:  # once per episode, not every cycle
            out.append(Event(t, "warning", "safety", "joint reference clamped to the joint or rate limits"))
        self.clamping = record.safety.clamped
        return out
