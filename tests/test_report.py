"""`icadapt report` gathers sweeps and probes into one generated markdown report."""

import json

import pytest

from icadapt.envs import make_task
from icadapt.evaluate import PolicySpec
from icadapt.report import ReportConfig, write_report
from icadapt.sweep import LocalExecutor, SweepSpec, run_sweep


def test_report_tables_every_cell_with_its_interval(tmp_path):
    task = make_task("metaworld/reach-v3")
    for name, grid in (("expert-a", "additive:x:-0.2..0.2:3"), ("expert-b", "additive:x:-0.2..0.2:3")):
        spec = SweepSpec(task=task, policy=PolicySpec("expert"), grid=grid, episodes=2)
        run_sweep(spec, tmp_path / name, executor=LocalExecutor(workers=0, slots=2), progress=False, print_results=False)
    readout = {"slope": [1.0, 1.0], "bias": [0.0, 0.0], "count": [8, 8]}
    probe = {"teacher_forced": {"steps": [1, 2], "r2": [0.9, 0.8], **readout},
             "closed_loop": {"steps": [1, 2], "r2": [0.1, 0.0], **readout},
             "horizon": 10, "gap": 0.8, "self_deluded": True, "closed_loop_r2_at_horizon": 0.0}
    (tmp_path / "expert-a" / "probe").mkdir()
    (tmp_path / "expert-a" / "probe" / "probe.json").write_text(json.dumps(probe))
    text = write_report(ReportConfig(dir=tmp_path, title="two experts")).read_text()
    assert text.startswith("# two experts")
    assert "| expert-a | " in text and "| expert-b | " in text
    assert "2/2 (100%) [34, 100]" in text  # reach-v3 at eps 0, Wilson interval of 2/2
    assert "| expert-a | 0.85 | 0.05 | 0.00 | 0.80 | self-deluded | — |" in text
    assert (tmp_path / "success_curves.png").exists()


def test_report_refuses_a_directory_without_sweeps(tmp_path):
    with pytest.raises(ValueError, match="no subdirectory holds a sweep.json"):
        write_report(ReportConfig(dir=tmp_path))
