"""``minihumanoid model``: the robot model's summary, or the path of its URDF."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="summary of the robot model (mass, DOF, limits, COM range)")
    p.add_argument("--urdf", action="store_true", help="print only the absolute path of the installed URDF")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(handler=run)


def model_summary() -> dict:
    """Everything ``minihumanoid model`` reports, as plain data."""
    from minihumanoid.controllers.robot_model import default_robot_model, standing_height_m
    from minihumanoid.controllers.whole_body_ik import com_height_range_m, com_position_m

    robot = default_robot_model()
    low_m, high_m = com_height_range_m(robot)
    return {
        "urdf": str(robot.urdf_path),
        "mass_kg": robot.mass_kg,
        "dof": robot.n_joints,
        "nq": robot.nq,
        "nv": robot.nv,
        "standing_height_m": standing_height_m(robot),
        "upright_com_height_m": float(com_position_m(robot, robot.neutral_q())[2]),
        "com_height_range_m": [low_m, high_m],
        "nominal_stance_width_m": robot.nominal_stance_width_m,
        "sole_size_m": list(robot.sole_size_m),
        "joints": {
            name: {
                "lower_rad": float(robot.q_lower_rad[i]),
                "upper_rad": float(robot.q_upper_rad[i]),
                "velocity_rad_s": float(robot.velocity_limit_rad_s[i]),
                "effort_nm": float(robot.effort_limit_nm[i]),
            }
            for i, name in enumerate(robot.joint_names)
        },
    }


def run(args: argparse.Namespace) -> int:
    if args.urdf:
        from minihumanoid.controllers.robot_model import default_urdf_path

        print(default_urdf_path())
        return 0
    summary = model_summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    low_m, high_m = summary["com_height_range_m"]
    print(f"minihumanoid  {summary['urdf']}")
    print(f"  mass             {summary['mass_kg']:.3f} kg")
    print(
        f"  DOF              {summary['dof']} joints + floating base (nq {summary['nq']}, nv {summary['nv']})"
    )
    print(f"  standing height  {summary['standing_height_m']:.4f} m")
    print(f"  upright COM      {summary['upright_com_height_m']:.4f} m")
    print(
        f"  COM height range {low_m:.4f} .. {high_m:.4f} m (soles flat at the nominal stance, torso upright)"
    )
    print(f"  stance width     {summary['nominal_stance_width_m']:.3f} m;  sole {summary['sole_size_m']} m")
    print(f"  {'joint':<22}{'lower rad':>10}{'upper rad':>10}{'vel rad/s':>10}{'effort Nm':>10}")
    for name, lim in summary["joints"].items():
        print(
            f"  {name:<22}{lim['lower_rad']:>10.3f}{lim['upper_rad']:>10.3f}"
            f"{lim['velocity_rad_s']:>10.1f}{lim['effort_nm']:>10.1f}"
        )
    return 0
