"""``minihumanoid ik``: solve the standing stance for a COM target.

Soles flat on z = 0 at y = +-W/2 around the origin, torso upright, arms down; the COM
target (X, Y, Z) is in that frame. The solve starts from the nominal stance (COM 0.26 m
above the stance centre) and runs the robust prioritized IK to convergence.
"""

from __future__ import annotations

import argparse
import json

from minihumanoid.runtime.cli import bounded_float, positive_float

SINGLE_SOLVE_ITERATIONS = 100


def _stance_width(text: str) -> float:
    value = positive_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must be at most 1 m, got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ik", help="solve the standing stance for a COM target")
    p.add_argument(
        "--com",
        nargs=3,
        type=bounded_float(10.0),
        required=True,
        metavar=("X", "Y", "Z"),
        help="COM target (m) in the stance frame",
    )
    p.add_argument(
        "--stance-width",
        type=_stance_width,
        default=None,
        metavar="W",
        help="distance between the sole centres (m); default: the model's nominal stance",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def solve_stance(com_target_m, stance_width_m: float | None = None) -> dict:  # noqa: ANN001
    """Solve the standing stance for a COM target (x, y, z); returns the CLI's JSON object."""
    import numpy as np

    from minihumanoid.controllers.ik.solver import IkOptions
    from minihumanoid.controllers.robot_model import default_robot_model
    from minihumanoid.controllers.whole_body_ik import WholeBodyIk, com_position_m, nominal_stance_q

    robot = default_robot_model()
    ik = WholeBodyIk(robot, IkOptions(max_iterations=SINGLE_SOLVE_ITERATIONS))
    nominal_stance_q(ik, stance_width_m)
    ik.set_com(np.asarray(com_target_m, dtype=float))
    result = ik.solve()
    q = ik.q
    return {
        "q": {name: float(q[7 + i]) for i, name in enumerate(robot.joint_names)},
        "base": {"pos": q[0:3].tolist(), "quat_xyzw": q[3:7].tolist()},
        "com": com_position_m(robot, q).tolist(),
        "com_target": [float(x) for x in com_target_m],
        "errors": ik.data.task_errors(),
        "iterations": result.iterations,
        "solve_us": result.solve_us,
        "status": str(result.status),
        "compiled": ik.solver.compiled,
    }


def run(args: argparse.Namespace) -> int:
    import numpy as np

    out = solve_stance(np.array(args.com), args.stance_width)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"status      {out['status']}  ({out['iterations']} iterations, {out['solve_us']:.0f} us)")
    x, y, z = out["com"]
    tx, ty, tz = out["com_target"]
    print(f"COM         achieved [{x:+.5f} {y:+.5f} {z:+.5f}] m   target [{tx:+.5f} {ty:+.5f} {tz:+.5f}] m")
    px, py, pz = out["base"]["pos"]
    quat = np.round(out["base"]["quat_xyzw"], 6)
    print(f"base        pos [{px:+.5f} {py:+.5f} {pz:+.5f}] m   quat_xyzw {quat}")
    print("task errors " + "  ".join(f"{k} {v:.2e}" for k, v in out["errors"].items()))
    print("joints (rad)")
    for name, value in out["q"].items():
        print(f"  {name:<22}{value:+.5f}")
    return 0
