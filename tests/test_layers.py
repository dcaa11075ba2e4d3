"""The package's layers (DESIGN §3): ``controllers/`` and ``drivers/`` know nothing of the
simulation or the runtime, ``sim/`` nothing of the runtime. Every import in every module,
at its top or inside a function, is read from the source (``ast``), so a new one that
breaks a rule fails here, naming the module, the line and the import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the packages it must not import
FORBIDDEN = {
    "controllers": ("sim", "runtime"),
    "drivers": ("sim", "runtime"),
    "sim": ("runtime",),
}


def imported_packages(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, the first package under ``minihumanoid``) of every import in ``path``, in
    line order (relative imports resolved against the module's package under ``root``)."""
    package = path.relative_to(root).parts[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # from . import x / from ..sim import y
                base = list(package[: len(package) - node.level + 1])
                names = [".".join(["minihumanoid", *base, *([node.module] if node.module else [])])]
            else:
                names = [node.module or ""]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "minihumanoid" and len(parts) > 1:
                found.append((node.lineno, parts[1]))
    return sorted(found)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_above_it(package: str) -> None:
    modules = sorted((ROOT / package).rglob("*.py"))
    assert modules, f"no modules under {package}/"
    broken = [
        f"{path.relative_to(ROOT)}:{line} imports minihumanoid.{imported}"
        for path in modules
        for line, imported in imported_packages(path)
        if imported in FORBIDDEN[package]
    ]
    assert broken == [], "\n".join(broken)


def test_the_rule_reads_every_kind_of_import(tmp_path: Path) -> None:
    """The reader itself: top-level, inside a function, relative; each is seen."""
    (tmp_path / "sim").mkdir()
    module = tmp_path / "sim" / "probe.py"
    module.write_text(
        "import minihumanoid.runtime.cli\n"
        "def f():\n"
        "    from minihumanoid.runtime import daemon\n"
        "from ..runtime import config\n"
        "from . import faults\n"
    )
    assert imported_packages(module, tmp_path) == [(1, "runtime"), (3, "runtime"), (4, "runtime"), (5, "sim")]
