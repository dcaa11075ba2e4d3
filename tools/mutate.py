"""Mutation testing of the core modules with mutmut 3 (``make mutate``).

    .venv/bin/python tools/mutate.py [--jobs N] [--all-mutants]

mutmut 3 names a mutant's module after its file path, and our flat layout puts
``minihumanoid.controllers.com_zmp`` at ``controllers/com_zmp.py``: run in place, the names
would not match what the tests import. So the package is staged at
``build/mutate/src/minihumanoid/`` (a copy of the working tree; mutmut drops the ``src.``
prefix and puts ``mutants/src`` first on sys.path, ahead of the editable install), with the
tests and a pyproject.toml holding the pytest settings and the mutmut configuration made
from TARGETS below. Nothing outside build/mutate is written.

mutmut's workers are forked from a process that has already imported the package, so a
function called at import time (IMPORT_TIME) would run unmutated: its mutants are run here
instead, each in a fresh interpreter.

Prints per-module counts and the score; every mutant not killed goes, with its diff, to
build/mutate/survivors.txt. Browse them with ``cd build/mutate && ../../.venv/bin/mutmut browse``.
"""

from __future__ import annotations

import argparse
import ast
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "build" / "mutate"
PACKAGE = "minihumanoid"

# module -> the functions mutated (fnmatch patterns over ``func`` and ``Class.method``).
# mutmut 3 mutates function bodies only: not class bodies, module constants, or functions
# with a decorator other than staticmethod/classmethod (IkOptions.acceleration_step_rad).
TARGETS = {
    "controllers/com_zmp.py": ["*"],
    "controllers/safety.py": ["safety_filter", "model_divergence"],  # tilt_rad: no fast test uses it
    "drivers/mit_protocol.py": ["*"],
    "controllers/ik/solver.py": ["IkOptions.*", "IkSolver.solve"],  # the tolerance and status logic
    "drivers/robot_driver.py": ["RobotDriver.send_targets"],  # the last gate before the buses
}
# (module, function) -> the tests its mutants run against, in a fresh interpreter each
IMPORT_TIME = {
    ("drivers/mit_protocol.py", "_special_torque_moves"): [
        "tests/test_mit_protocol.py",
        "tests/test_mit_firmware_oracle.py",
    ],
}
TESTS = [
    "tests/test_com_zmp.py",
    "tests/test_safety.py",
    "tests/test_safety_properties.py",
    "tests/test_mit_protocol.py",
    "tests/test_mit_firmware_oracle.py",
    "tests/test_ik.py",
    "tests/test_ik_codegen.py",
    "tests/test_can_stack.py",  # RobotDriver.send_targets
]
# 6 s each, and they only build the IK library (IkOptions() with its defaults, no solve)
DESELECT = [
    "tests/test_ik_codegen.py::test_compiled_once_then_loaded_from_the_cache",
    "tests/test_ik_codegen.py::test_a_compiler_with_arguments_and_a_damaged_cache_entry",
]
NOT_COPIED = shutil.ignore_patterns(
    ".git", ".venv", "build", "dist", "out", "docs", "tests", "tools", "mutants", "node_modules",
    "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache", "*.mcap",
)  # fmt: skip
KILLED = ("killed", "segfault", "timeout")  # segfault: the mutant crashed the tests
SHOW_ALL = (
    "import json, sys; from mutmut.mutation.diff_apply import get_diff_for_mutant as diff; "
    "print(json.dumps({name: diff(name) for name in json.load(sys.stdin)}))"
)


def module_name(path: str) -> str:
    return f"{PACKAGE}." + path.removesuffix(".py").replace("/", ".")


def functions(path: str) -> dict[str, str]:
    """``func`` / ``Class.method`` of a module -> mutmut's key (``x_func`` / ``xǁClassǁmethod``)."""
    keys = {}
    for node in ast.parse((ROOT / path).read_text()).body:
        if isinstance(node, ast.FunctionDef):
            keys[node.name] = f"x_{node.name}"
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.FunctionDef):
                    keys[f"{node.name}.{item.name}"] = f"xǁ{node.name}ǁ{item.name}"
    return keys


def mutants_of(path: str, name: str) -> str:
    return f"{module_name(path)}.{functions(path)[name]}__mutmut_*"


def selection() -> tuple[list[str], dict[str, list[str]]]:
    """Mutant-name globs for ``mutmut run``; those of the import-time pass, with their tests."""
    run = [
        mutants_of(path, name)
        for path, patterns in TARGETS.items()
        for name in functions(path)
        if any(fnmatch.fnmatchcase(name, p) for p in patterns) and (path, name) not in IMPORT_TIME
    ]
    return run, {mutants_of(path, name): tests for (path, name), tests in IMPORT_TIME.items()}


def stage(keep_pragmas: bool = True) -> None:
    """The staged copy; ``keep_pragmas=False`` drops the ``# pragma: no mutate`` marks of
    equivalent mutants from it (every mutant, the marked lines' too, is then run)."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    shutil.copytree(ROOT, STAGE / "src" / PACKAGE, ignore=NOT_COPIED)
    if not keep_pragmas:
        for path in TARGETS:
            staged = STAGE / "src" / PACKAGE / path
            staged.write_text(staged.read_text().replace("# pragma: no mutate", "# (pragma dropped)"))
    shutil.copytree(ROOT / "tests", STAGE / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    pytest_options = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    mutmut = {
        "source_paths": [f"src/{PACKAGE}"],
        "only_mutate": [f"src/{PACKAGE}/{path}" for path in TARGETS],
        "pytest_add_cli_args_test_selection": TESTS + [f"--deselect={test}" for test in DESELECT],
        "pytest_add_cli_args": ["-p", "no:cacheprovider"],
    }
    lines = ["[tool.pytest.ini_options]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in pytest_options.items()]  # JSON strings, lists: TOML
    lines += ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in mutmut.items()]
    (STAGE / "pyproject.toml").write_text("\n".join(lines) + "\n")


def mutmut(*args: str, **kwargs: object) -> subprocess.CompletedProcess:
    # the console script, not python -m mutmut: mutmut forks from its own __main__
    command = [str(Path(sys.executable).with_name("mutmut")), *args]
    return subprocess.run(command, cwd=STAGE, check=True, text=True, **kwargs)


def run_fresh(name: str, tests: list[str], timeout_s: float) -> str:
    """One mutant (or none: "") in a fresh interpreter; the status mutmut would give it."""
    env = dict(os.environ, MUTANT_UNDER_TEST=name, PYTHONPATH=str(STAGE / "mutants" / "src"))
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        proc = subprocess.run(command, cwd=STAGE / "mutants", env=env, capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return "timeout"
    # 1: a test failed; 2: collection failed (the mutant raised at import); 3: internal error
    return {0: "survived", 1: "killed", 2: "killed", 3: "killed"}.get(proc.returncode, "suspicious")


def import_time_pass(names: list[str], tests: list[str], jobs: int) -> dict[str, str]:
    started = time.monotonic()
    if run_fresh("", tests, 600) != "survived":
        raise SystemExit(f"the import-time pass: the unmutated code fails {' '.join(tests)}")
    limit = 10 * (time.monotonic() - started) + 30
    with ThreadPoolExecutor(jobs) as pool:
        return dict(zip(names, pool.map(lambda name: run_fresh(name, tests, limit), names), strict=True))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.partition("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 2, help="mutants tested at once")
    parser.add_argument(
        "--all-mutants",
        action="store_true",
        help="also the mutants of lines marked '# pragma: no mutate' (equivalent ones: they survive)",
    )
    args = parser.parse_args()
    jobs = args.jobs
    os.environ.setdefault("MINIHUMANOID_CACHE_DIR", str(ROOT / ".venv" / "cache"))
    started = time.monotonic()
    stage(keep_pragmas=not args.all_mutants)
    run_globs, fresh = selection()
    log = STAGE / "mutmut.log"
    print(f"mutmut run ({jobs} at once; progress: tail -f {log.relative_to(ROOT)})", flush=True)
    with log.open("w") as out:
        try:
            mutmut("run", f"--max-children={jobs}", *run_globs, stdout=out, stderr=subprocess.STDOUT)
        except subprocess.CalledProcessError:
            tail = "\n".join(log.read_text().splitlines()[-30:])
            sys.exit(f"mutmut run failed; the end of {log.relative_to(ROOT)}:\n{tail}")
    listed = mutmut("results", "--all", "true", capture_output=True).stdout
    results = dict(re.findall(r"^\s*(\S+): (.+)$", listed, flags=re.MULTILINE))
    for glob, tests in fresh.items():
        names = [name for name in results if fnmatch.fnmatchcase(name, glob)]
        print(f"import-time pass: {len(names)} mutants, a fresh interpreter each", flush=True)
        results.update(import_time_pass(names, tests, jobs))
    globs = run_globs + list(fresh)
    results = {k: v for k, v in results.items() if any(fnmatch.fnmatchcase(k, g) for g in globs)}

    statuses = ("killed", "segfault", "timeout", "survived", "no tests")
    print(f"\n{'module':36s}" + "".join(f"{s:>10s}" for s in (*statuses, "other")))
    for path in TARGETS:
        mine = [v for k, v in results.items() if k.startswith(module_name(path) + ".")]
        counts = [mine.count(s) for s in statuses]
        print(f"{module_name(path):36s}" + "".join(f"{n:10d}" for n in (*counts, len(mine) - sum(counts))))
    killed = sum(v in KILLED for v in results.values())
    print(f"score (killed, segfault, timeout) / all: {killed}/{len(results)} = {killed / len(results):.1%}")

    alive = sorted(k for k, v in results.items() if v not in KILLED)
    diffs = json.loads(
        subprocess.run(
            [sys.executable, "-c", SHOW_ALL], cwd=STAGE, input=json.dumps(alive), capture_output=True,
            text=True, check=True,
        ).stdout
    )  # fmt: skip
    report = STAGE / "survivors.txt"
    report.write_text("".join(f"# {name}: {results[name]}\n{diffs[name]}\n\n" for name in alive))
    print(f"{len(alive)} not killed, with their diffs: {report.relative_to(ROOT)}")
    print(f"{time.monotonic() - started:.0f} s in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
