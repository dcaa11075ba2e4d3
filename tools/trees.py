"""Other commits checked out beside this tree, each importable as ``minihumanoid`` (for the
paired tools: ``paired_loop.py``, ``cycle_instructions.py``)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def trees_beside(revs: Sequence[str]) -> Iterator[tuple[Path, dict[str, Path]]]:
    """A temporary folder and, by name ("this", then each rev), a folder holding one
    ``minihumanoid`` link to that tree: put it first on ``PYTHONPATH``. Each rev is a
    ``git worktree`` removed on exit."""
    with tempfile.TemporaryDirectory(prefix="trees-") as tmp:
        tmp_path = Path(tmp)
        worktrees: list[Path] = []
        try:
            trees: dict[str, Path] = {}
            for name in ("this", *dict.fromkeys(revs)):
                tree = ROOT
                if trees:  # a rev: checked out beside
                    tree = tmp_path / f"tree-{len(trees)}"
                    command = ["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(tree), name]
                    added = subprocess.run(command, capture_output=True, text=True)
                    if added.returncode != 0:
                        why = (added.stderr.strip().splitlines() or ["git worktree add failed"])[-1]
                        print(f"{sys.argv[0]}: cannot check {name!r} out: {why}", file=sys.stderr)
                        raise SystemExit(2)
                    worktrees.append(tree)
                link = tmp_path / f"pkg-{len(trees)}"
                link.mkdir()
                (link / "minihumanoid").symlink_to(tree)
                trees[name] = link
            yield tmp_path, trees
        finally:
            for tree in worktrees:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False
                )
