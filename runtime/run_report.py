"""The figures of a recorded run: what ``minihumanoid report`` prints and docs/walking.md
quotes — per command phase the COM heights reached, the knees (the lowest, and the
median and range of each whole stance's lowest stance knee), the model-robot gap, and
over the run the distance walked, how well the soles were held, the IK statuses and the
joint accelerations. A whole-body run adds PyBullet's ground truth: the true distance and
speed, the torso's tilt, how far the soles slipped and the estimate's error while both
soles are flat (in the world, and in the soles' frame, where slip does not enter)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from minihumanoid.controllers.ik.solver import IkStatus
from minihumanoid.controllers.params import DEFAULTS
from minihumanoid.controllers.robot_model import default_robot_model, sole_box_size
from minihumanoid.controllers.safety import tilt_rad
from minihumanoid.controllers.support import Support, edge_margin, support_polygon
from minihumanoid.runtime.telemetry.recording import Recording

# which soles touch the ground (left, right) -> what carries the robot
CONTACT_SUPPORT = {(True, True): Support.DOUBLE, (True, False): Support.LEFT, (False, True): Support.RIGHT}


def _phases(rec: Recording) -> list[tuple[float, float, float]]:
    """(start, end, d_z) of each stretch with one commanded height."""
    t = rec.column("command", "t")
    d_z = rec.column("command", "d_z")
    changes = [0, *[i for i in range(1, len(t)) if d_z[i] != d_z[i - 1]], len(t)]
    return [(float(t[a]), float(t[b - 1]), float(d_z[a])) for a, b in zip(changes, changes[1:], strict=False)]


def _run_name(rec: Recording) -> str:
    """The scenario's name (a lockstep run), or what the daemon played (its recordings
    carry its configuration, not a scenario)."""
    if "scenario" in rec.metadata:
        return rec.scenario()["name"]
    try:
        commands = tomllib.loads(rec.metadata["config"]["toml"])["commands"]
    except (KeyError, TypeError, ValueError):
        return "daemon"
    played = commands.get("scenario") if commands.get("source") == "scenario" else None
    return f"daemon ({Path(played).stem if played else 'zenoh commands'})"


WHOLE_STANCE = 0.85  # a stance this much of the gait's single support is a whole one


def _single_support_s(rec: Recording) -> float:
    """The gait's single-support time the run was made with (the default if unrecorded)."""
    try:
        return float(rec.config()["gait"]["single_support_s"])
    except (KeyError, TypeError, ValueError):
        return DEFAULTS.gait.single_support_s


def _acceleration_limit_rad_s2(rec: Recording) -> float:
    """The IK's joint acceleration limit the run was made with (the default if unrecorded)."""
    try:
        return float(rec.config()["joint_acceleration_limit_rad_s2"])
    except (KeyError, TypeError, ValueError):
        return float(DEFAULTS.joint_acceleration_limit_rad_s2)


def _stances(support: np.ndarray, t: np.ndarray, single_support_s: float) -> list[tuple[int, np.ndarray]]:
    """(knee column 0 left / 1 right, cycle indices) of each whole single-support stance:
    at least ``WHOLE_STANCE`` of ``single_support_s`` (not cut by the run's ends)."""
    stances = []
    for column, side in enumerate(("left", "right")):
        cycles = np.flatnonzero(support == side)
        for run in np.split(cycles, np.flatnonzero(np.diff(cycles) > 1) + 1):
            if len(run) and t[run[-1]] - t[run[0]] >= WHOLE_STANCE * single_support_s:
                stances.append((column, run))
    return stances


def _whole_body(rec: Recording, t: np.ndarray, support: np.ndarray) -> tuple[dict, np.ndarray] | None:
    """Ground truth against the run, and the true COM per cycle (the ``sim`` topic's first
    len(t) samples are the walk's, each taken when its cycle measured; the rest are the
    safe stop's)."""
    n = len(t)
    if len(rec.messages.get("sim", [])) < n or n < 2:
        return None
    sim = rec.messages["sim"][:n]
    com = rec.column("sim", "com")[:n]
    estimate = rec.column("com", "actual")
    flat = (rec.column("sim", "contact_points")[:n] >= 3).all(axis=1) & (support == Support.DOUBLE)
    world = np.linalg.norm(estimate - com, axis=1)
    figures = {
        "true_displacement_m": [float(x) for x in com[-1] - com[0]],
        "true_speed_m_s": float((com[-1, 0] - com[0, 0]) / (t[-1] - t[0])),
        "tilt_max_rad": max(tilt_rad(np.asarray(m.base_quat_xyzw)) for m in sim),
        "estimate_error_flat_max_m": float(world[flat].max()) if flat.any() else None,
        "estimate_error_flat_soles_frame_max_m": None,
        "sole_slip_end_m": None,  # true sole - estimated, (left, right), xy
        "sole_yaw_slip_end_rad": None,
    }
    if sim[0].left_sole is None:  # recorded before the true soles were
        return figures, com
    if sim[0].cop is not None:  # where the ground really pushed, against the soles it pushed on
        figures |= _centre_of_pressure(rec, sim)
    soles_true = np.stack([rec.column("sim", f"{side}_sole")[:n] for side in ("left", "right")])
    soles_estimated = np.stack([rec.column("feet", side) for side in ("left", "right")])
    centre_true, centre_estimated = soles_true[:, :, :3].mean(axis=0), soles_estimated[:, :, :3].mean(axis=0)
    in_soles = np.linalg.norm((estimate - centre_estimated) - (com - centre_true), axis=1)
    yaw_slip = soles_true[:, -1, 3] - soles_estimated[:, -1, 5]
    figures["estimate_error_flat_soles_frame_max_m"] = float(in_soles[flat].max()) if flat.any() else None
    slip = np.linalg.norm(soles_true[:, -1, :2] - soles_estimated[:, -1, :2], axis=1)
    figures["sole_slip_end_m"] = [float(x) for x in slip]
    figures["sole_yaw_slip_end_rad"] = [float(x) for x in np.angle(np.exp(1j * yaw_slip))]  # within +-pi
    return figures, com


def _stance_slip(rec: Recording, n: int, stances: list[tuple[int, np.ndarray]]) -> dict:
    """How far each stance sole really slid on the ground while it stood on it (PyBullet's
    sole, from the stance's first cycle to its last, in the ground plane): what is lost to
    the feet, step by step, that the estimate (which anchors the soles) cannot see."""
    soles = [rec.column("sim", f"{side}_sole")[:n, :2] for side in ("left", "right")]
    slips = [float(np.hypot(*(soles[c][run[-1]] - soles[c][run[0]]))) for c, run in stances]
    if not slips:
        return {"stance_slip_mean_m": None, "stance_slip_max_m": None}
    return {"stance_slip_mean_m": float(np.mean(slips)), "stance_slip_max_m": float(np.max(slips))}


def _centre_of_pressure(rec: Recording, sim: list) -> dict:
    """The robot's centre of pressure (PyBullet's contact forces) each cycle on the ground:
    its margin to the edge of the true support polygon (the soles in contact, where they
    really are), and its distance from the ZMP the controller commanded (after (10))."""
    urdf = rec.attachments.get("minihumanoid.urdf")  # the robot that walked
    size = (sole_box_size(urdf.decode()) if urdf else default_robot_model().sole_size_m)[:2]
    zmp = rec.column("com", "zmp_ref")
    margins, gaps = [], []
    for i, sample in enumerate(sim):
        if sample.cop is None:
            continue
        left, right = sample.left_sole, sample.right_sole
        support = CONTACT_SUPPORT.get(tuple(sample.contact))
        if support is None:
            continue
        polygon = support_polygon(support, np.array(left[:2]), left[3], np.array(right[:2]), right[3], size)
        margins.append(edge_margin(polygon, np.array(sample.cop)))
        gaps.append(float(np.hypot(*(np.array(sample.cop) - zmp[i, :2]))))
    if not margins:
        return {}
    margins_m = np.array(margins)
    return {
        "cop_edge_margin_min_m": float(margins_m.min()),
        "cop_edge_margin_median_m": float(np.median(margins_m)),
        "cop_near_edge_fraction": float((margins_m < 0.005).mean()),  # within 5 mm of tipping
        "cop_zmp_distance_median_m": float(np.median(gaps)),
        "cop_zmp_distance_p95_m": float(np.percentile(gaps, 95)),
    }


def _yaw_rad(quat_xyzw: np.ndarray) -> np.ndarray:
    """The heading of each orientation (rotation about the world's z), unwrapped."""
    x, y, z, w = quat_xyzw.T
    return np.unwrap(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _walked(xy: np.ndarray, yaw: np.ndarray, span_s: float) -> np.ndarray:
    """The mean velocity [forward, left] of a path ``xy`` in the frame of the heading
    ``yaw`` (each cycle's displacement turned into that cycle's heading, so a turning walk is
    measured along its path)."""
    step = np.diff(xy, axis=0)
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    local = np.stack([c * step[:, 0] + s * step[:, 1], -s * step[:, 0] + c * step[:, 1]], axis=1)
    return local.sum(axis=0) / span_s


def _fraction(velocity: np.ndarray, yaw_rate: float, command) -> float | None:  # noqa: ANN001 (a Command)
    """The fraction of the commanded velocity walked: the velocity's component along the
    command's direction (a yaw rate alone: the yaw rates'); None when standing."""
    wanted = np.array([command.vx, command.vy])
    if np.hypot(*wanted) > 1e-9:
        return float(velocity @ wanted / (wanted @ wanted))
    if abs(command.yaw_rate) > 1e-9:
        return yaw_rate / command.yaw_rate
    return None


def _walk_figures(rec: Recording, inside: np.ndarray, t: np.ndarray, true_com: np.ndarray | None) -> dict:
    """How far the walk of a phase got, against its command, at each link of the chain:
    the model's COM (``ref p_G``: what the VLF let it do), the estimated robot's (anchored
    soles: no slip seen) and, in a whole-body run, PyBullet's (slip included). Each as the
    fraction of the commanded velocity walked, so the speed lost to the virtual force
    (command -> model), to tracking (model -> estimate) and to slip (estimate -> truth)
    read apart. Headings: the soles' estimated yaw; the truth's, the pelvis's true yaw."""
    span_s = float(t[inside[-1]] - t[inside[0]])
    commands, command_t = rec.messages["command"], rec.column("command", "t")
    command = commands[max(int(np.searchsorted(command_t, t[inside[-1]], side="right")) - 1, 0)]
    feet_yaw = 0.5 * (rec.column("feet", "left")[inside, 5] + rec.column("feet", "right")[inside, 5])
    yaw_rate = float((feet_yaw[-1] - feet_yaw[0]) / span_s)
    figures: dict = {"commanded": [float(command.vx), float(command.vy), float(command.yaw_rate)]}
    for name, column in (("model", "ref"), ("estimate", "actual")):
        velocity = _walked(rec.column("com", column)[inside, :2], feet_yaw, span_s)
        figures[f"{name}_speed_fraction"] = _fraction(velocity, yaw_rate, command)
    if true_com is not None:
        yaw = _yaw_rad(rec.column("sim", "base_quat_xyzw")[: len(t)])[inside]
        true_yaw_rate = float((yaw[-1] - yaw[0]) / span_s)
        velocity = _walked(true_com[inside, :2], yaw, span_s)
        figures |= {
            "true_velocity_m_s": [float(v) for v in velocity],
            "true_yaw_rate_rad_s": true_yaw_rate,
            "true_speed_fraction": _fraction(velocity, true_yaw_rate, command),
        }
    return figures


def run_report(rec: Recording) -> dict:
    """The run's figures as plain data."""
    t = rec.column("com", "t")
    actual, ref = rec.column("com", "actual"), rec.column("com", "ref")
    names = rec.messages["joints"][0].name
    q = rec.column("joints", "q")
    knees = q[:, [names.index("left_knee"), names.index("right_knee")]]
    gap = np.linalg.norm(ref - actual, axis=1)
    support = np.array(rec.strings("feet", "support"))
    stances = _stances(support, t, _single_support_s(rec))
    whole_body, true_com = _whole_body(rec, t, support) or (None, None)
    if whole_body is not None and whole_body["sole_slip_end_m"] is not None:
        whole_body |= _stance_slip(rec, len(t), stances)
    phases = []
    for start, end, d_z in _phases(rec):
        m = (t >= start) & (t <= end)
        stance_minima = [
            knees[run, c].min() for c, run in stances if t[run[0]] >= start and t[run[-1]] <= end
        ]
        phase = {
            "t_s": [start, end],
            "d_z_m": d_z,
            "com_z_actual_m": [float(actual[m, 2].min()), float(actual[m, 2].max())],
            "com_z_ref_m": [float(ref[m, 2].min()), float(ref[m, 2].max())],
            "knee_min_rad": float(knees[m].min()),
            # the lowest stance knee of each whole stance in the phase: [lowest, median, highest]
            "stance_knee_min_rad": [float(x) for x in np.percentile(stance_minima, [0, 50, 100])]
            if stance_minima
            else None,
            "gap_max_m": float(gap[m].max()),
            "gap_mean_m": float(gap[m].mean()),
            "com_z_actual_mean_m": float(actual[m, 2].mean()),
            "com_z_ref_mean_m": float(ref[m, 2].mean()),
            "whole_stances": len(stance_minima),
        }
        inside = np.flatnonzero(m)
        if len(inside) > 1 and t[inside[-1]] > t[inside[0]]:
            phase |= _walk_figures(rec, inside, t, true_com)
        if true_com is not None and len(inside) > 1:
            phase["true_speed_m_s"] = float(
                (true_com[inside[-1], 0] - true_com[inside[0], 0]) / (t[inside[-1]] - t[inside[0]])
            )
            phase["true_com_z_mean_m"] = float(true_com[m, 2].mean())
        phases.append(phase)
    left, right = rec.column("feet", "left"), rec.column("feet", "right")
    applied = 0.0
    for side, now in (("left", left), ("right", right)):
        target = rec.column("feet", f"{side}_ref")
        applied = max(applied, float(np.abs(now[1:, :3] - target[:-1, :3]).max()))
    statuses = rec.strings("ik", "status")
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    accelerations = np.abs(np.diff(q, 2, axis=0)).max(axis=1) / dt**2 if len(q) > 2 else np.zeros(1)
    limit = _acceleration_limit_rad_s2(rec)
    heading = 0.5 * (left[:, 5] + right[:, 5])
    return {
        "scenario": _run_name(rec),
        "duration_s": float(t[-1]),
        "displacement_m": [float(x) for x in actual[-1] - actual[0]],
        "heading_change_rad": float(heading[-1] - heading[0]),
        "gap_max_m": float(gap.max()),
        "ik_status_cycles": {str(s): statuses.count(s) for s in IkStatus},
        "sole_error_ik_max_m": max(
            max(m.errors["left_sole"], m.errors["right_sole"]) for m in rec.messages["ik"]
        ),
        "sole_error_applied_max_m": applied,
        "acceleration_limit_rad_s2": limit,
        "acceleration_within_limit": float((accelerations <= limit * 1.005).mean()),
        "acceleration_max_rad_s2": float(accelerations.max()),
        "faults": [e.message for e in rec.messages.get("events", []) if e.kind == "fault"],
        "phases": phases,
        "whole_body": whole_body,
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
        f"{report['acceleration_limit_rad_s2']:g} rad/s^2, max {report['acceleration_max_rad_s2']:.0f}",
    ]
    body = report["whole_body"]
    if body is not None:
        tdx, tdy, _ = body["true_displacement_m"]
        lines.append(
            f"  ground truth      moved x {tdx:+.3f} m, y {tdy:+.3f} m ({body['true_speed_m_s']:.3f} m/s), "
            f"tilt max {body['tilt_max_rad']:.3f} rad"
        )
        if body["sole_slip_end_m"] is not None:
            (slip_l, slip_r), (yaw_l, yaw_r) = body["sole_slip_end_m"], body["sole_yaw_slip_end_rad"]
            lines.append(
                f"  soles slipped     by the end {slip_l * 1000:.1f} / {slip_r * 1000:.1f} mm "
                f"(left / right), yaw {yaw_l:+.3f} / {yaw_r:+.3f} rad"
            )
        if "cop_edge_margin_min_m" in body:
            lines.append(
                f"  centre of press.  to the support edge min {body['cop_edge_margin_min_m'] * 1000:.1f} mm, "
                f"median {body['cop_edge_margin_median_m'] * 1000:.1f} mm "
                f"({body['cop_near_edge_fraction'] * 100:.0f} % of cycles within 5 mm); from the "
                f"commanded ZMP median {body['cop_zmp_distance_median_m'] * 1000:.1f} mm, "
                f"p95 {body['cop_zmp_distance_p95_m'] * 1000:.1f} mm"
            )
        if body["estimate_error_flat_max_m"] is not None:
            soles_frame = body["estimate_error_flat_soles_frame_max_m"]
            lines.append(
                f"  estimate (flat)   COM error max {body['estimate_error_flat_max_m'] * 1000:.1f} mm"
                + (f", {soles_frame * 1000:.1f} mm in the soles' frame" if soles_frame is not None else "")
            )
    # the robot's true walk in its own frame: forward, left (m/s), yaw rate (rad/s), and the
    # fraction of the commanded velocity it really walked
    extra = f"{'true fwd':>9}{'left':>7}{'yaw/s':>7}{'of cmd':>7}" if body is not None else ""
    lines.append(
        f"  {'phase (s)':<14}{'d_z m':>7}{'actual z m':>18}{'ref z m':>18}{'knee min':>10}"
        f"{'stance knee [range]':>22}{'gap max cm':>11}{extra}"
    )
    for p in report["phases"]:
        a, r = p["com_z_actual_m"], p["com_z_ref_m"]
        stance = p["stance_knee_min_rad"]
        stance_text = f"{stance[1]:.3f} [{stance[0]:.3f}-{stance[2]:.3f}]" if stance else "-"
        true_v = ""
        if "true_velocity_m_s" in p:
            (forward, left), fraction = p["true_velocity_m_s"], p["true_speed_fraction"]
            true_v = f"{forward:>9.3f}{left:>7.3f}{p['true_yaw_rate_rad_s']:>7.3f}" + (
                f"{fraction * 100:>6.0f}%" if fraction is not None else f"{'-':>7}"
            )
        lines.append(
            f"  {p['t_s'][0]:5.2f}-{p['t_s'][1]:<8.2f}{p['d_z_m']:>7.3f}{a[0]:>9.4f}{a[1]:>9.4f}"
            f"{r[0]:>9.4f}{r[1]:>9.4f}{p['knee_min_rad']:>10.3f}{stance_text:>22}"
            f"{p['gap_max_m'] * 100:>11.2f}{true_v}"
        )
    for fault in report["faults"]:
        lines.append(f"  fault: {fault}")
    return "\n".join(lines)
