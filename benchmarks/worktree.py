"""Git for the benchmarks that compare this checkout with an earlier commit (`bench_demo.py`, `bench_eval.py`)."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git(*args: str) -> str:
    """``git ARGS`` in this checkout; its output, stripped."""
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True).stdout.strip()


@contextmanager
def worktree(commit: str, path: Path) -> Iterator[Path]:
    """A detached worktree of ``commit`` at ``path``, removed on exit."""
    git("worktree", "add", "--detach", str(path), commit)
    try:
        yield path
    finally:
        git("worktree", "remove", "--force", str(path))
