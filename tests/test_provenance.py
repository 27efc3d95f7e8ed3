"""What a result records of where it came from: the code's commit and the machine's kernels."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from icadapt.provenance import checkout_commit, environment, git_commit, kernel_differences, machine


def test_the_environment_names_the_cpu_the_blas_kernels_and_the_numeric_libraries():
    env = environment()
    assert json.loads(json.dumps(env)) == env
    assert env["cpu"] and env["torch_cpu"]
    assert env["packages"]["numpy"] == np.__version__ and "torch" in env["packages"]
    openblas = [lib for lib in env["blas"] if lib["internal_api"] == "openblas"]
    assert openblas and all(lib["architecture"] for lib in openblas)  # numpy's wheels ship OpenBLAS
    assert machine(env).startswith(f"{env['cpu']}; OpenBLAS ") and machine(None) == "unknown"


def test_the_record_does_not_depend_on_which_other_wheels_bundled_a_blas_were_imported():
    before = environment()
    pytest.importorskip("cv2")  # opencv-python ships its own, older OpenBLAS (LIBERO imports it)
    assert environment() == before


def test_the_record_lists_the_blas_libraries_in_one_order_whatever_order_they_were_loaded_in(monkeypatch):
    import threadpoolctl

    before = environment()
    loaded = threadpoolctl.threadpool_info()
    monkeypatch.setattr(threadpoolctl, "threadpool_info", lambda: loaded[::-1])
    assert environment() == before


def test_kernel_differences_name_what_changed_and_nothing_else():
    here = environment()
    assert kernel_differences(here, here) == []
    assert kernel_differences(None, here) == []  # written before environments were recorded
    other_kernels = {**here, "blas": [{**lib, "architecture": "SkylakeX"} for lib in here["blas"]]}
    (difference,) = kernel_differences(other_kernels, here)
    assert difference.startswith("machine: ") and "OpenBLAS SkylakeX" in difference
    older = {**here, "packages": {**here["packages"], "numpy": "1.0"}, "platform": "another kernel"}
    assert kernel_differences(older, here) == [f"numpy 1.0 there, {np.__version__} here"]


def test_a_result_records_its_commit_and_whether_its_code_differs_from_it(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    assert checkout_commit(tmp_path) is None  # not a checkout
    git("init", "-q")
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "code.py").write_text("x = 1\n")
    (tmp_path / "notes.md").write_text("results\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert checkout_commit(tmp_path / "pkg") == head
    (tmp_path / "notes.md").write_text("results being written\n")  # outside the code: still clean
    assert checkout_commit(tmp_path / "pkg") == head
    (tmp_path / "pkg" / "code.py").write_text("x = 2\n")
    assert checkout_commit(tmp_path / "pkg") == head + "-dirty"
    assert git_commit() is git_commit()  # asked once per process: the code it imported
