"""The Python API: ``import icadapt`` is light, every name of ``__all__`` is what its module defines, and the
README's Python example and docs/examples/train_and_sweep.py run as written, at a tiny budget.

Each runs in a fresh interpreter, as a notebook or a script starts: this one has imported everything.
"""

from __future__ import annotations

import csv
import importlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import icadapt

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "diffusers", "accelerate", "gymnasium", "metaworld", "mujoco", "ray", "matplotlib", "h5py")


def python(code: str, cwd: Path | None = None) -> str:
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_importing_icadapt_loads_none_of_its_modules():
    loaded = json.loads(python("import sys, json, icadapt; print(json.dumps(sorted(m for m in sys.modules if "
                               f"m.partition('.')[0] in {(*HEAVY, 'icadapt')!r})))"))
    assert loaded == ["icadapt"]


def test_every_exported_name_is_its_modules_own_and_listed():
    assert set(icadapt.__all__) <= set(dir(icadapt)) and "__version__" in dir(icadapt)
    for name, module in icadapt._EXPORTS.items():
        assert getattr(icadapt, name) is getattr(importlib.import_module(module), name), name
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        icadapt.no_such_name  # noqa: B018


def test_no_exported_name_is_also_a_submodule_which_importing_would_set_over_it():
    out = python("import icadapt, icadapt.training, icadapt.config, icadapt.sweep, icadapt.pretrained; "
                 "print(icadapt.train.__module__, icadapt.train.__name__)")
    assert out.split() == ["icadapt.training", "train"]
    package = ROOT / "src" / "icadapt"
    submodules = {p.stem for p in package.glob("*.py")} | {p.name for p in package.iterdir() if (p / "__init__.py").exists()}
    assert not submodules & set(icadapt.__all__)


def readme_python() -> str:
    section = (ROOT / "README.md").read_text().partition("\n## Python API\n")[2].partition("\n## ")[0]
    blocks = re.findall(r"^```python\n(.*?)^```$", section, flags=re.MULTILINE | re.DOTALL)
    assert len(blocks) == 1, "the README's Python API section has one python block"
    return blocks[0]


@pytest.mark.slow
def test_the_readmes_python_example_runs_as_written(tmp_path):
    printed = python(readme_python(), cwd=tmp_path)
    with open(tmp_path / "results" / "pp" / "cells.csv", newline="") as f:
        cells = [row["cell"] for row in csv.DictReader(f)]
    assert cells == ["additive:x:=-0.5", "additive:x:=0.5"]
    for cell in cells:
        assert re.search(rf"^{re.escape(cell)} \d+\.\d% \[[\d.]+, [\d.]+\] \(\d/1\)$", printed, flags=re.MULTILINE)
    assert (tmp_path / "runs" / "pp" / "config.json").exists()


@pytest.mark.slow
def test_the_docs_example_trains_sweeps_and_plots_at_the_tiny_budget(tmp_path):
    out = tmp_path / "example"
    done = subprocess.run([sys.executable, str(ROOT / "docs" / "examples" / "train_and_sweep.py"), "--budget", "tiny",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (out / "success_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "success_curves.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted({row["label"] for row in rows}) == ["in-context policy", "scripted expert"]
    assert [float(row["eps"]) for row in rows] == [-0.5, 0.5, -0.5, 0.5]
    assert re.search(r"^RED", done.stdout, flags=re.MULTILINE)
