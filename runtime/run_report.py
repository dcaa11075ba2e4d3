"""The figures of a recorded run: what ``minihumanoid report`` prints and the README
quotes — per command phase the COM heights reached, the knees, the model-robot gap,
and over the run the distance walked, how well the soles were held, the IK statuses and
the joint accelerations."""

from __future__ import annotations

import numpy as np

from minihumanoid.runtime.telemetry.recording import Recording

ACCELERATION_LIMIT_RAD_S2 = 200.0  # ControllerConfig's default


def _phases(rec: Recording) -> list[tuple[float, float, float]]:
    """(start, end, d_z) of each stretch with one commanded height."""
    t = rec.column("command", "t")
    d_z = rec.column("command", "d_z")
    changes = [0, *[i for i in range(1, len(t)) if d_z[i] != d_z[i - 1]], len(t)]
    return [(float(t[a]), float(t[b - 1]), float(d_z[a])) for a, b in zip(changes, changes[1:], strict=False)]


def run_report(rec: Recording) -> dict:
    """The run's figures as plain data."""
    t = rec.column("com", "t")
    actual, ref = rec.column("com", "actual"), rec.column("com", "ref")
    names = rec.messages["joints"][0].name
    q = rec.column("joints", "q")
    knees = q[:, [names.index("left_knee"), names.index("right_knee")]]
    gap = np.linalg.norm(ref - actual, axis=1)
    phases = []
    for start, end, d_z in _phases(rec):
        m = (t >= start) & (t <= end)
        phases.append(
            {
                "t_s": [start, end],
                "d_z_m": d_z,
                "com_z_actual_m": [float(actual[m, 2].min()), float(actual[m, 2].max())],
                "com_z_ref_m": [float(ref[m, 2].min()), float(ref[m, 2].max())],
                "knee_min_rad": float(knees[m].min()),
                "gap_max_m": float(gap[m].max()),
                "gap_mean_m": float(gap[m].mean()),
            }
        )
    left, right = rec.column("feet", "left"), rec.column("feet", "right")
    applied = 0.0
    for side, now in (("left", left), ("right", right)):
        target = rec.column("feet", f"{side}_ref")
        applied = max(applied, float(np.abs(now[1:, :3] - target[:-1, :3]).max()))
    statuses = rec.strings("ik", "status")
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    accelerations = np.abs(np.diff(q, 2, axis=0)).max(axis=1) / dt**2 if len(q) > 2 else np.zeros(1)
    heading = 0.5 * (left[:, 5] + right[:, 5])
    return {
        "scenario": rec.scenario()["name"],
        "duration_s": float(t[-1]),
        "displacement_m": [float(x) for x in actual[-1] - actual[0]],
        "heading_change_rad": float(heading[-1] - heading[0]),
        "gap_max_m": float(gap.max()),
        "ik_status_cycles": {s: statuses.count(s) for s in ("converged", "limited", "infeasible")},
        "sole_error_ik_max_m": max(
            max(m.errors["left_sole"], m.errors["right_sole"]) for m in rec.messages["ik"]
        ),
        "sole_error_applied_max_m": applied,
        "acceleration_within_limit": float((accelerations <= ACCELERATION_LIMIT_RAD_S2 * 1.005).mean()),
        "acceleration_max_rad_s2": float(accelerations.max()),
        "faults": [e.message for e in rec.messages.get("events", []) if e.kind == "fault"],
        "phases": phases,
    }


def format_report(report: dict) -> str:
    dx, dy, _ = report["displacement_m"]
    statuses = report["ik_status_cycles"]
    lines = [
        f"{report['scenario']}: {report['duration_s']:.2f} s, moved x {dx:+.3f} m, y {dy:+.3f} m, "
        f"turned {report['heading_change_rad']:+.3f} rad",
        f"  model-robot gap   max {report['gap_max_m'] * 100:.2f} cm",
        f"  soles             IK residual max {report['sole_error_ik_max_m']:.1e} m, "
        f"applied joints max {report['sole_error_applied_max_m']:.1e} m",
        f"  IK status cycles  converged {statuses['converged']}, limited {statuses['limited']}, "
        f"infeasible {statuses['infeasible']}",
        f"  joint accel       {report['acceleration_within_limit'] * 100:.1f} % of cycles within "
        f"{ACCELERATION_LIMIT_RAD_S2:g} rad/s^2, max {report['acceleration_max_rad_s2']:.0f}",
        f"  {'phase (s)':<14}{'d_z m':>7}{'actual z m':>18}{'ref z m':>18}{'knee min':>10}{'gap max cm':>11}",
    ]
    for p in report["phases"]:
        a, r = p["com_z_actual_m"], p["com_z_ref_m"]
        lines.append(
            f"  {p['t_s'][0]:5.2f}-{p['t_s'][1]:<8.2f}{p['d_z_m']:>7.3f}{a[0]:>9.4f}{a[1]:>9.4f}"
            f"{r[0]:>9.4f}{r[1]:>9.4f}{p['knee_min_rad']:>10.3f}{p['gap_max_m'] * 100:>11.2f}"
        )
    for fault in report["faults"]:
        lines.append(f"  fault: {fault}")
    return "\n".join(lines)
