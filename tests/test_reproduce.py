"""`icadapt reproduce` runs every recipe end to end at the smoke profile, caches every stage, and refuses foreign DIRs.

This is the CI run of the recipes: every one at its smoke budget on the real Meta-World simulator.
On two idle CPU cores the five take about three minutes (fig5, with 13 policies and 42 sweeps,
about half of it), within the five minutes CI allows them; the module fixture prints each one's wall
time. The timeout only catches a hang: on cores shared with other work the same runs take several
times as long, and a time budget is not a test's to enforce.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from icadapt.recipe_parse import available_recipes, find_recipe
from icadapt.report import ReportConfig, write_report
from icadapt.reproduce import ReproduceConfig, _first_difference, run_reproduce

TASK = "metaworld/pick-place-v3"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


def smoke(recipe: str, out: Path, **changes) -> ReproduceConfig:
    return ReproduceConfig(recipe=recipe, task=TASK, profile="smoke", out=out, workers=0, progress=False, **changes)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[Path, float]]:
    """Every recipe at the smoke profile: its directory and wall time."""
    root = tmp_path_factory.mktemp("reproduce")
    done = {}
    for name in available_recipes():
        start = time.perf_counter()
        run_reproduce(smoke(name, root / name))
        done[name] = (root / name, time.perf_counter() - start)
    print("smoke wall time per recipe:", {k: f"{t:.0f} s" for k, (_, t) in done.items()})
    return done


def mtimes(paths) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in paths}


def test_every_recipe_writes_its_report_sweeps_and_manifest(runs):
    assert set(runs) == {"fig3", "fig4", "fig5", "fig6", "mt10", "timevarying"}
    for name, (out, _) in runs.items():
        manifest = json.loads((out / "reproduce.json").read_text())
        assert (manifest["recipe"]["name"], manifest["profile"], manifest["task"]) == (name, "smoke", TASK)
        assert manifest["recipe"]["contents"]["description"] and manifest["seeds"]["collect"] == 1000
        assert manifest["stages"]["collect"]["done"] and all(s["seconds"] >= 0 for s in manifest["stages"].values())
        for sweep in manifest["resolved"]["sweeps"]:
            cells = (out / "sweeps" / sweep["sweep"] / sweep["policy"] / "cells.jsonl").read_text().splitlines()
            assert len(cells) == (3 if sweep["grid"] else len(sweep["schedules"]))
        report = (out / "report.md").read_text()
        assert report.startswith(f"# {name} on {TASK}, profile smoke")
        assert f"icadapt reproduce {name} --task {TASK} --profile smoke" in report and "Wall time" in report
        assert re.search(r"the sweeps' cells record ([1-9]\d* s|\d+\.\d (min|h)) of evaluation", report)  # cells run, and timed
        for policy in ("| expert |", "| oracle |", "| explicit |", "| nominal |"):
            assert policy in report
    assert "| A | " in (runs["fig3"][0] / "report.md").read_text()
    claims = {"fig3": 1, "fig4": 2, "fig5": 1, "fig6": 2, "mt10": 0, "timevarying": 0}
    for name, count in claims.items():
        report = (runs[name][0] / "report.md").read_text()
        assert ("## The paper's claims" in report) == bool(count)
        assert report.count("| inconclusive |") == count  # one episode per cell decides nothing
    tv = (runs["timevarying"][0] / "report.md").read_text()
    assert "| 46.7% |" in tv and "| 55.1% |" in tv and "![schedules](sweeps/schedules/schedules.png)" in tv
    assert "| 55.0% |" in (runs["fig3"][0] / "report.md").read_text()


def test_a_partial_reproduction_judges_the_claims_whose_cells_are_all_in(runs, tmp_path):
    out = tmp_path / "fig6"
    shutil.copytree(runs["fig6"][0], out, ignore=shutil.ignore_patterns("checkpoints"))
    table = out / "sweeps" / "additive" / "s0.1" / "cells.csv"
    header, *rows = table.read_text().splitlines(keepends=True)

    def report_without(values: set[float]) -> str:
        table.write_text(header + "".join(r for r in rows if float(r.split(",")[1]) not in values))
        return write_report(ReportConfig(dir=out)).read_text()

    # The claim pools 0 <= |eps| <= 0.5: eps = 1 still to run does not hold it up, eps = 0 does.
    text = report_without({1.0})
    assert "partial: 2 of 3 cells" in text and "on 0 ≤ \\|eps\\| ≤ 0.5: s1 " in text
    text = report_without({0.0, 1.0})
    assert "cells it needs not evaluated (yet): s0.1 on additive (1 cell)" in text


def test_a_reproduction_whose_stages_ran_outside_reproduce_says_its_wall_time_is_not_recorded(runs, tmp_path):
    out = tmp_path / "fig6"
    shutil.copytree(runs["fig6"][0], out, ignore=shutil.ignore_patterns("checkpoints"))
    manifest = json.loads((out / "reproduce.json").read_text())
    (out / "reproduce.json").write_text(json.dumps({**manifest, "stages": {}}))
    text = write_report(ReportConfig(dir=out)).read_text()
    assert "Wall time not recorded (no stage ran through `icadapt reproduce`)" in text


def test_a_rerun_reuses_every_stage(runs, capsys):
    out = runs["fig3"][0]
    files = [out / "demos.hdf5", *out.glob("runs/*/checkpoints/latest"), *out.glob("sweeps/*/*/cells.jsonl")]
    before = mtimes(files)
    capsys.readouterr()
    run_reproduce(smoke("fig3", out))
    assert mtimes(files) == before
    log = capsys.readouterr().out
    assert "collect: reusing" in log and log.count(": reused (10 steps)") == 5 and "3 cells run" not in log
    assert len(json.loads((out / "reproduce.json").read_text())["invocations"]) == 2


def test_an_interrupted_run_redoes_only_what_is_missing(runs, capsys):
    out = runs["fig3"][0]
    # As if killed while training B before its first checkpoint, after the other policies' sweeps ran.
    shutil.rmtree(out / "runs" / "B" / "checkpoints")
    shutil.rmtree(out / "sweeps" / "additive" / "B")
    kept = [p for p in out.glob("sweeps/*/*/cells.jsonl")] + [out / "runs" / "A" / "checkpoints" / "latest"]
    before = mtimes(kept)
    capsys.readouterr()
    run_reproduce(smoke("fig3", out))
    log = capsys.readouterr().out
    assert "train B: trained" in log and log.count(": reused (10 steps)") == 4
    assert "eval additive/B: 3 cells run" in log and log.count("3 cells run") == 1
    assert mtimes(kept) == before
    assert (out / "sweeps" / "additive" / "B" / "cells.jsonl").exists()


def test_a_recipe_edit_that_changes_no_config_or_adds_a_policy_resumes_a_copied_directory(runs, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(runs["fig3"][0], out)
    text = find_recipe("fig3").read_text()
    recipe = tmp_path / "fig3.toml"
    # The reactive policy spelled as a variant of A, and a new description: the same configs run.
    reactive = 'name = "reactive"  # history 0 under the same randomization: what adaptation has to beat\nhistory = 0\n'
    assert reactive in text
    recipe.write_text(text.replace(reactive, 'name = "reactive"\nlike = "A"\nhistory = 0\n')
                      .replace('description = """', 'description = """Edited. ', 1))
    capsys.readouterr()
    run_reproduce(smoke(str(recipe), out))
    log = capsys.readouterr().out
    assert log.count(": reused (10 steps)") == 5 and "3 cells run" not in log
    # Each file names the demonstrations and runs relative to itself: none names the original directory.
    recorded = [*out.glob("runs/*/config.json"), *out.glob("sweeps/*/*/sweep.json")]
    assert len(recorded) > 5 and not any(str(runs["fig3"][0]) in p.read_text() for p in recorded)
    manifest = json.loads((out / "reproduce.json").read_text())
    assert manifest["recipe"]["contents"]["description"].startswith("Edited.") and len(manifest["invocations"]) >= 2

    recipe.write_text(text.replace(reactive, reactive.replace("history = 0", "history = 2")))
    with pytest.raises(ValueError, match=r"resolves to other configs than that run's \(policies.reactive.history: 0 there, 2 now\)"):
        run_reproduce(smoke(str(recipe), out))

    # A policy added to the recipe extends the reproduction: only it is trained and swept.
    recipe.write_text(text.replace(reactive, reactive + '\n[[policies]]\nname = "A2"\nlike = "A"\nhistory = 2\n'))
    capsys.readouterr()
    run_reproduce(smoke(str(recipe), out))
    log = capsys.readouterr().out
    assert "train A2: trained" in log and log.count(": reused (10 steps)") == 5
    assert "eval additive/A2: 3 cells run" in log and log.count("3 cells run") == 1


def test_a_reproduction_is_checked_against_the_configs_it_recorded_wherever_it_was_written(runs, tmp_path, capsys):
    out = tmp_path / "recorded"
    shutil.copytree(runs["fig3"][0], out)
    manifest_path = out / "reproduce.json"
    manifest = json.loads(manifest_path.read_text())
    assert manifest["resolved"]["collect"]["out"] == "DIR/demos.hdf5"
    # As older manifests recorded it: under the absolute directory it was written in, elsewhere.
    legacy = json.loads(json.dumps(manifest["resolved"]).replace('"DIR/', '"/elsewhere/fig3/'))
    manifest_path.write_text(json.dumps({**manifest, "resolved": legacy}))
    capsys.readouterr()
    run_reproduce(smoke("fig3", out))
    assert capsys.readouterr().out.count(": reused (10 steps)") == 5
    # A default that changed since the run, and that the recipe does not pin, is named; the recipe's text
    # is the same, so only the recorded configs can tell.
    manifest = json.loads(manifest_path.read_text())
    manifest["resolved"]["train"]["A"]["lr"] = 3e-4
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"resolves to other configs than that run's \(train.A.lr: 0.0003 there, 0.001 now\)"):
        run_reproduce(smoke("fig3", out))
    # A field added to icadapt since is compared at its default, and a model override as the policy it makes.
    manifest["resolved"]["train"]["A"]["lr"] = 1e-3
    del manifest["resolved"]["train"]["A"]["obs_state"], manifest["resolved"]["policies"]["A"]["state_dims"]
    manifest_path.write_text(json.dumps(manifest))
    capsys.readouterr()
    run_reproduce(smoke("fig3", out))
    assert capsys.readouterr().out.count(": reused (10 steps)") == 5
    recipe = tmp_path / "fig3.toml"
    recipe.write_text(find_recipe("fig3").read_text().replace('[[policies]]\nname = "A"\n',
                                                              '[[policies]]\nname = "A"\nmodel = { sampler = "ddpm" }\n'))
    with pytest.raises(ValueError, match=r"other configs than that run's \(policies.A.sampler: 'ddim' there, 'ddpm' now\)"):
        run_reproduce(smoke(str(recipe), out))


def test_only_runs_the_chosen_entries_and_the_trainings_they_evaluate(runs, tmp_path, capsys):
    out = tmp_path / "only"
    capsys.readouterr()
    run_reproduce(smoke("fig6", out, only=("s5-undivided", "expert")))
    log = capsys.readouterr().out
    assert "1 policies to train, 2 sweeps to run" in log and "train s5: trained" in log
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["s5"]
    assert sorted(p.name for p in (out / "sweeps/additive").iterdir() if p.is_dir()) == ["expert", "s5-undivided"]
    manifest = json.loads((out / "reproduce.json").read_text())
    assert "--only s5-undivided expert" in manifest["command"] and len(manifest["resolved"]["train"]) == 6
    with pytest.raises(ValueError, match=r"no policy or baseline \['s7'\]"):
        run_reproduce(smoke("fig6", out, only=("s7",)))


def test_a_directory_of_another_reproduction_or_none_is_refused(runs, tmp_path):
    out = runs["fig3"][0]
    with pytest.raises(ValueError, match=r"describes another reproduction \(recipe 'fig3' there, 'fig4' now\)"):
        run_reproduce(smoke("fig4", out))
    with pytest.raises(ValueError, match=r"profile 'smoke' there, 'cpu' now"):
        run_reproduce(ReproduceConfig(recipe="fig3", task=TASK, profile="cpu", out=out, workers=0))
    with pytest.raises(ValueError, match=r"task 'metaworld/pick-place-v3' there, 'metaworld/reach-v3' now"):
        run_reproduce(ReproduceConfig(recipe="fig3", task="metaworld/reach-v3", profile="smoke", out=out, workers=0))
    (tmp_path / "notes.txt").write_text("mine")
    for fresh in (False, True):  # --fresh deletes only a reproduce directory
        with pytest.raises(ValueError, match="holds no reproduce.json, so it is not an icadapt reproduce directory"):
            run_reproduce(smoke("fig3", tmp_path, fresh=fresh))
    assert (tmp_path / "notes.txt").exists()


def test_a_difference_names_the_first_changed_or_missing_entry():
    there = {"train": {"A": {"history": 1}}, "sweeps": [{"policy": "A"}, {"policy": "B"}]}
    assert _first_difference(there, there) is None
    assert _first_difference(there, {**there, "train": {"A": {"history": 2}}}) == "train.A.history: 1 there, 2 now"
    assert _first_difference(there, {**there, "sweeps": [{"policy": "B"}]}) == "sweeps[0]: {'policy': 'A'} there, not now"


def test_a_reproduction_killed_while_training_reruns_to_the_same_sweeps(runs, tmp_path):
    out = tmp_path / "fig6"
    argv = [sys.executable, "-m", "icadapt.cli", "reproduce", "fig6", "--task", TASK, "--profile", "smoke",
            "--workers", "0", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(argv, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while not list(out.glob("runs/*/checkpoints/latest")):  # a policy trained, the next not yet swept
            assert proc.poll() is None and time.monotonic() < deadline, "it never reached its training stage"
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL and not (out / "report.md").exists()
    run_reproduce(smoke("fig6", out))
    reference = runs["fig6"][0]
    for cells in reference.glob("sweeps/*/*/cells.jsonl"):
        rerun = out / cells.relative_to(reference)
        episodes = [[(r["seed"], r["success"], r["steps"]) for r in json.loads(line)["records"]]
                    for path in (cells, rerun) for line in path.read_text().splitlines()]
        half = len(episodes) // 2
        assert episodes[:half] == episodes[half:], cells.relative_to(reference)
