"""Rollout lanes on real Meta-World: each process with its own policy plays the episodes one lane would."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.errors import InputError, MissingError, StateError
from icadapt.lanes import rollout_lanes
from icadapt.policies import PolicySpec
from icadapt.records import episode_jobs
from icadapt.rollout import rollout
from icadapt.sweep import LocalExecutor, SweepSpec, load_cells, run_sweep

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "docs/results/demo/pretrained/in-context")  # the demo's published in-context policy
PICK = "metaworld/pick-place-v3"


@pytest.fixture(scope="module")
def task():
    return make_task(PICK)


def _jobs():
    return episode_jobs(parse_dynamics("additive:x:=0.5"), 3)


def test_a_sweep_in_two_lanes_plays_the_episodes_of_one_step_for_step(task, tmp_path):
    spec = SweepSpec(task=task, policy=PolicySpec(POLICY), grid="additive:x:-0.5..0.5:2", episodes=1, traces=True)
    one = run_sweep(spec, tmp_path / "one", executor=LocalExecutor(workers=0, slots=1), progress=False,
                    print_results=False)
    two = run_sweep(spec, tmp_path / "two", executor=LocalExecutor(workers=0, slots=1, lanes=2), progress=False,
                    print_results=False)
    loaded = load_cells(tmp_path / "two", spec)  # as written to cells.jsonl, in episode order
    for a_cell, b_cell in zip(one.cells, two.cells):
        assert [r.outcome() for r in loaded[a_cell.cell].records] == [r.outcome() for r in a_cell.records]
        for a, b in zip(a_cell.records, b_cell.records):
            assert a.outcome() == b.outcome()
            np.testing.assert_array_equal(a.trace.commanded, b.trace.commanded)  # bit for bit, one slot each
            np.testing.assert_array_equal(a.trace.executed, b.trace.executed)


def test_results_come_back_in_job_order_and_as_they_finish(task):
    jobs = _jobs()
    streamed = []
    results = rollout_lanes(task, PolicySpec("expert"), jobs, lanes=2, slots=1, workers=1,
                            on_result=streamed.append)  # env workers inside lanes too
    assert [(r.index, r.seed) for r in results] == [(j.index, j.seed) for j in jobs]
    assert sorted(r.outcome() for r in streamed) == sorted(r.outcome() for r in results)
    assert [r.outcome() for r in results] == [r.outcome() for r in rollout(task, task.make_expert(), jobs, slots=1,
                                                                           workers=0)]


def test_a_lane_that_fails_raises_its_error_here_with_its_traceback(task, tmp_path):
    spec = PolicySpec(str(tmp_path / "no-such-run"))
    with pytest.raises(MissingError) as info:
        rollout_lanes(task, spec, _jobs(), lanes=1, slots=1)
    assert any("raised in rollout lane" in note for note in info.value.__notes__)


def test_an_error_while_reporting_stops_every_lane(task):
    def refuse(result):
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        rollout_lanes(task, PolicySpec("expert"), _jobs(), lanes=2, slots=1, on_result=refuse)
    import multiprocessing

    assert not [p for p in multiprocessing.active_children() if p.is_alive()]


def test_bad_lanes_are_refused(task):
    with pytest.raises(InputError, match="lanes"):
        rollout_lanes(task, PolicySpec("expert"), _jobs(), lanes=0)
    with pytest.raises(InputError, match="lanes"):
        LocalExecutor(lanes=0)
    with pytest.raises(StateError, match="one lane"):
        rollout_lanes(task, PolicySpec("python:mine"), _jobs(), lanes=2)


def test_the_lanes_flag_is_checked_where_it_is_given(capsys, tmp_path):
    from icadapt.cli import main

    for argv, message in ((["--lanes", "0"], "--lanes must be >= 1"),
                          (["--lanes", "2", "--executor", "ray"], "--lanes applies to the local executor")):
        assert main(["eval", "--policy", "expert", "--task", PICK, "--out", str(tmp_path / "unused"),
                     "--sweep", "additive:x:0..1:2", *argv]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "unused").exists()
