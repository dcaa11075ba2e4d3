"""A paired comparison of the walking IK: this checkout against another commit, in one run.

    .venv/bin/python tools/paired_ik_walk.py REV [--runs N] [--walk RUN.mcap]

Checks REV out beside this tree (``git worktree``, under a temporary folder), then replays
the IK targets of a recorded walk (default: fig6 at the limit, recorded here first) through
each tree's walking-loop IK (250 Hz, the loop's acceleration limit), alternating the two
trees ``--runs`` times, each run in a fresh interpreter with that tree's package first on
``sys.path`` (its own compiled IK library: the cache is keyed by the generated code). Prints
per-tick time p50 / p99 / max and iterations for each run and the ratios of the medians of
the runs, so a speed-up is measured on the same machine in the same minutes, not hoped.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# the replay, written out rather than imported from runtime/bench: the commit compared
# against may predate the bench's walk case, and both trees must run the same code
REPLAY = r"""
import gc, json, sys, time
import numpy as np
import minihumanoid
from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.controllers.whole_body_ik import (
    LEFT_SOLE, RIGHT_SOLE, WholeBodyIk, loop_ik_options, nominal_stance_q,
)
from minihumanoid.runtime.telemetry.recording import read_recording

rec = read_recording(sys.argv[1])
robot = default_robot_model()
ik = WholeBodyIk(robot, loop_ik_options(0.004, 200.0))
ik.data.set_configuration(nominal_stance_q(WholeBodyIk(robot)))
left, right = rec.column("feet", "left_ref"), rec.column("feet", "right_ref")
com = rec.column("com", "ref")
times, iterations = [], []
eye = np.eye(3)
gc.disable()
for k in range(len(com)):
    ik.set_sole_pose(LEFT_SOLE, left[k, :3], eye)
    ik.set_sole_pose(RIGHT_SOLE, right[k, :3], eye)
    ik.set_com(com[k])
    started = time.perf_counter_ns()
    result = ik.solve()
    times.append(time.perf_counter_ns() - started)
    iterations.append(result.iterations)
t = np.array(times) * 1e-3
print(json.dumps({
    "package": minihumanoid.__file__, "p50_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
    "max_us": float(t.max()), "iterations_mean": float(np.mean(iterations)),
    "iterations_p99": float(np.percentile(iterations, 99)), "iterations_max": int(max(iterations)),
}))
"""


def replay(package_parent: Path, walk: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(package_parent))
    env.setdefault("MINIHUMANOID_CACHE_DIR", str(ROOT / ".venv" / "cache"))
    done = subprocess.run(
        [sys.executable, "-c", REPLAY, str(walk)], env=env, capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise SystemExit(f"the replay failed in {package_parent}:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.partition("\n\n")[0])
    parser.add_argument("rev", help="the commit to compare against (e.g. HEAD~1, main)")
    parser.add_argument("--runs", type=int, default=3, help="runs of each tree, alternating (default 3)")
    parser.add_argument("--walk", type=Path, help="the recording to replay (default: fig6, recorded here)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="minihumanoid-paired-") as tmp:
        tmp_path = Path(tmp)
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tmp_path / "base"), args.rev],
            check=True,
        )
        try:
            trees = {"base": tmp_path / "base", "this": ROOT}
            parents = {}
            for name, tree in trees.items():  # import name minihumanoid -> the tree (flat layout)
                (tmp_path / f"{name}-pkg").mkdir()
                (tmp_path / f"{name}-pkg" / "minihumanoid").symlink_to(tree)
                parents[name] = tmp_path / f"{name}-pkg"
            walk = args.walk
            if walk is None:
                walk = tmp_path / "fig6.mcap"
                subprocess.run(
                    [sys.executable, "-m", "minihumanoid.runtime.cli", "sim", "fig6", "--out", str(walk)],
                    check=True,
                    capture_output=True,
                )
            runs: dict[str, list[dict]] = {"base": [], "this": []}
            for k in range(args.runs):
                for name in ("base", "this"):
                    figures = replay(parents[name], walk)
                    runs[name].append(figures)
                    f = figures
                    print(
                        f"run {k + 1} {name:4s}: p50 {f['p50_us']:7.1f} us  p99 {f['p99_us']:7.1f} us  "
                        f"max {f['max_us']:7.1f} us  iterations mean {f['iterations_mean']:.2f} "
                        f"p99 {f['iterations_p99']:.0f} max {f['iterations_max']}",
                        flush=True,
                    )
            for key in ("p50_us", "p99_us", "max_us"):
                base = statistics.median(r[key] for r in runs["base"])
                this = statistics.median(r[key] for r in runs["this"])
                print(f"{key}: {args.rev} {base:.1f}, this tree {this:.1f}, ratio {this / base:.2f}")
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp_path / "base")], check=False
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
