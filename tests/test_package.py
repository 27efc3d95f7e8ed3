"""The package's declared dependencies match what src/ imports (the wheel itself: .ci/wheel-check)."""

import ast
import functools
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Imported only where installed (inside try/except ImportError, or after a find_spec check), never required.
# triton comes with torch where torch has it; icadapt only loads it early (icadapt.envs.base.before_gl_context).
OPTIONAL = {"rich", "scipy", "triton"}
# Declared but never imported: what the code needs at run time all the same.
RUNTIME_ONLY = {"imageio-ffmpeg"}  # imageio's ffmpeg plugin, which writes the rollout videos


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements() -> tuple[set[str], set[str]]:
    """The distribution names pyproject declares: (dependencies, dependencies or any extra's)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = lambda reqs: {_canonical(re.match(r"[A-Za-z0-9_.-]+", r).group()) for r in reqs}  # noqa: E731
    core = names(project["dependencies"])
    return core, core | names(r for extra in project["optional-dependencies"].values() for r in extra)


def _third_party_imports() -> set[str]:
    """Top-level modules that src/ imports, other than the standard library's and icadapt's own."""
    found = set()
    for path in (ROOT / "src").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m != "icadapt"}


@functools.cache
def _installed() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _distributions(module: str) -> set[str]:
    """The installed distributions that provide ``module`` (its own name where none is installed)."""
    return {_canonical(d) for d in _installed().get(module, [module])}


def test_every_third_party_module_src_imports_is_declared():
    _, declared = _requirements()
    undeclared = {m: sorted(_distributions(m)) for m in _third_party_imports() - OPTIONAL
                  if not _distributions(m) & declared}
    assert not undeclared, f"imported by src/ but not in pyproject.toml's dependencies or extras: {undeclared}"


def test_every_declared_dependency_is_imported():
    core, _ = _requirements()
    imported = set().union(*(_distributions(m) for m in _third_party_imports()))
    assert core - imported - RUNTIME_ONLY == set()
