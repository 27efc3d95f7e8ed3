"""Every command against a corpus of bad inputs, as a new user's mistakes and a machine's damage make them.

Each case runs one command line through the CLI's entry point on a copy of a small real workspace
(demonstrations, a trained run, a finished sweep, a reproduction), after damaging it as the case says,
and asserts what a user must see: exit status 2, no traceback, one message that names the file, key or
flag at fault, and no file that existed changed or gone. A case the CLI does not handle cleanly fails
here with the command's whole stderr.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import pytest

from icadapt.cli import main
from icadapt.fileio import DirectoryLock

W = "{ws}"  # the case's workspace, substituted into each argument
TASK = "metaworld/pick-place-v3"
DEMOS = f"{W}/demos.hdf5"
RUN = f"{W}/run"
SWEEP = f"{W}/sweeps/run"
CKPT = "run/checkpoints/step_00000002"
GRID = "additive:x:-0.2..0.2:2"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A real workspace: 3 demonstrations, a 2-step run, its 2-cell sweep and a smoke reproduction."""
    ws = tmp_path_factory.mktemp("workspace")
    commands = [
        ["collect", "--task", TASK, "--episodes", "3", "--out", f"{ws}/demos.hdf5", "--no-progress"],
        # Replanning every 8 actions, not 2: its sweep runs each episode to the step limit on a quarter of the chunks.
        ["train", "--data", f"{ws}/demos.hdf5", "--out", f"{ws}/run", "--steps", "2", "--batch-size", "4",
         "--checkpoint-every", "2", "--normalizer-windows", "64", "--n-act", "8", "--no-progress"],
        ["eval", "--policy", f"{ws}/run", "--task", TASK, "--sweep", GRID, "--episodes", "1", "--workers", "0",
         "--out", f"{ws}/sweeps/run", "--no-progress"],
    ]
    for argv in commands:
        assert main(argv) == 0, argv
    return ws


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    names: str  # what the one-line message must mention: the file, key or flag at fault
    damage: Callable[[Path], None] | None = None


def write(rel: str, content: str | bytes) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        path = ws / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return damage


def truncate(rel: str) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        path = ws / rel
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return damage


def flip_byte(rel: str) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        path = ws / rel
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    return damage


def edit_json(rel: str, edit: Callable[[dict], object]) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        path = ws / rel
        path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    return damage


def remove(rel: str) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        path = ws / rel
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    return damage


def set_attr(rel: str, key: str, value: object) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        with h5py.File(ws / rel, "r+") as f:
            f["data"].attrs[key] = value
    return damage


def exported(rel: str) -> Callable[[Path], None]:
    """The demonstrations exported as a LeRobot dataset at ``rel``."""
    def damage(ws: Path) -> None:
        assert main(["export-lerobot", str(ws / "demos.hdf5"), "--out", str(ws / rel)]) == 0
    return damage


def pretrained(rel: str) -> Callable[[Path], None]:
    """The run exported as a pretrained directory at ``rel``."""
    def damage(ws: Path) -> None:
        assert main(["export-pretrained", str(ws / "run"), "--out", str(ws / rel)]) == 0
    return damage


def both(*damages: Callable[[Path], None]) -> Callable[[Path], None]:
    def damage(ws: Path) -> None:
        for d in damages:
            d(ws)
    return damage


def collect(*extra: str) -> tuple[str, ...]:
    return ("collect", "--task", TASK, "--episodes", "2", "--out", f"{W}/new.hdf5", "--no-progress", *extra)


def train(*extra: str, out: str = f"{W}/new-run", data: str = DEMOS) -> tuple[str, ...]:
    return ("train", "--data", data, "--out", out, "--steps", "2", "--batch-size", "4", "--no-progress", *extra)


def resume(*extra: str) -> tuple[str, ...]:
    return train("--resume", *extra, out=RUN)


def evaluate(*extra: str, policy: str = RUN, out: str = f"{W}/new-sweep", sweep: str | None = GRID) -> tuple[str, ...]:
    grid = ("--sweep", sweep) if sweep is not None else ()
    return ("eval", "--policy", policy, "--task", TASK, *grid, "--episodes", "1", "--workers", "0", "--out", out,
            "--no-progress", *extra)


def probe(*extra: str) -> tuple[str, ...]:
    return ("probe", RUN, "--task", TASK, "--episodes", "1", "--windows", "4", "--steps", "3", "--grid", GRID, *extra)


def reproduce(*extra: str, out: str = f"{W}/repro") -> tuple[str, ...]:
    return ("reproduce", "fig3", "--task", TASK, "--profile", "smoke", "--workers", "0", "--out", out,
            "--no-progress", *extra)


CASES = [
    # collect: counts, specs, names and outputs
    Case("collect-episodes-zero", collect("--episodes", "0"), "--episodes"),
    Case("collect-episodes-negative", collect("--episodes", "-3"), "--episodes"),
    Case("collect-episodes-huge", collect("--episodes", "1000000000"), "--episodes"),
    Case("collect-noise-negative", collect("--noise", "-1"), "--noise"),
    Case("collect-noise-too-high", collect("--noise", "5"), "--noise"),
    Case("collect-task-no-simulator", ("collect", "--task", "pick-place", "--out", f"{W}/x.hdf5"), "pick-place"),
    Case("collect-task-unknown-simulator", ("collect", "--task", "gazebo/arm", "--out", f"{W}/x.hdf5"), "gazebo"),
    Case("collect-task-unknown-env", ("collect", "--task", "metaworld/fly-v3", "--out", f"{W}/x.hdf5"), "fly-v3"),
    Case("collect-task-bad-libero", ("collect", "--task", "libero/libero_90", "--out", f"{W}/x.hdf5"), "libero"),
    Case("collect-obs-mode", collect("--obs-mode", "depth"), "depth"),
    Case("collect-out-exists", ("collect", "--task", TASK, "--episodes", "1", "--out", DEMOS), "demos.hdf5"),
    Case("collect-out-is-directory", ("collect", "--task", TASK, "--episodes", "1", "--out", RUN), "run"),
    Case("collect-out-unwritable", ("collect", "--task", TASK, "--episodes", "1", "--out", "/proc/icadapt.hdf5"),
         "/proc"),
    # train: flags
    Case("train-steps-zero", train("--steps", "0"), "--steps"),
    Case("train-batch-zero", train("--batch-size", "0"), "--batch-size"),
    Case("train-lr-negative", train("--lr", "-0.1"), "--lr"),
    Case("train-lr-nan", train("--lr", "nan"), "--lr"),
    Case("train-preset", train("--preset", "huge"), "--preset"),
    Case("train-obs-encoder", train("--obs-encoder", "vit"), "--obs-encoder"),
    Case("train-dynamics-family", train("--train-dynamics", "magnetic:x:U(0,1)"), "magnetic"),
    Case("train-dynamics-axis", train("--train-dynamics", "additive:q:U(-0.5,0.5)"), "additive:q"),
    Case("train-dynamics-range", train("--train-dynamics", "additive:x:U(0.5,-0.5)"), "U(0.5,-0.5)"),
    Case("train-ema-max", train("--ema-max", "1.5"), "--ema-max"),
    Case("train-num-workers-negative", train("--num-workers", "-1"), "--num-workers"),
    # train: the episode file
    Case("train-data-missing", train(data=f"{W}/absent.hdf5"), "absent.hdf5"),
    Case("train-data-not-hdf5", train(data=f"{W}/junk.hdf5"), "junk.hdf5", write("junk.hdf5", "not an hdf5 file")),
    Case("train-data-truncated", train(data=DEMOS), "demos.hdf5", truncate("demos.hdf5")),
    Case("train-data-corrupted", train(data=DEMOS), "demos.hdf5", flip_byte("demos.hdf5")),
    Case("train-data-a-directory", train(data=RUN), "run"),
    Case("train-data-unknown-task", train(data=DEMOS), "fly-v3", set_attr("demos.hdf5", "task", "metaworld/fly-v3")),
    Case("train-data-no-episodes", train(data=f"{W}/empty.hdf5"), "empty.hdf5",
         lambda ws: h5py.File(ws / "empty.hdf5", "w").close()),
    Case("train-data-wrong-key", train(data=DEMOS), "demos.hdf5", lambda ws: _rename_actions(ws / "demos.hdf5")),
    Case("train-data-lerobot-old", train(data=f"{W}/lr"), "codebase_version", both(
        exported("lr"), edit_json("lr/meta/info.json", lambda i: {**i, "codebase_version": "v2.1"}))),
    Case("train-data-lerobot-truncated", train(data=f"{W}/lr"), "file-000.parquet",
         both(exported("lr"), truncate("lr/data/chunk-000/file-000.parquet"))),
    Case("train-data-lerobot-no-frames", train(data=f"{W}/lr"), "file-000.parquet",
         both(exported("lr"), remove("lr/data/chunk-000/file-000.parquet"))),
    Case("train-data-lerobot-info-list", train(data=f"{W}/lr"), "info.json",
         both(exported("lr"), write("lr/meta/info.json", "[]"))),
    # train: the run directory
    Case("train-out-holds-a-run", train(out=RUN), "--resume"),
    Case("train-resume-nothing", train("--resume", out=f"{W}/empty"), "nothing to resume"),
    Case("train-resume-shorter", resume("--steps", "1"), "--steps"),
    Case("train-resume-other-config", resume("--lr", "0.5"), "lr"),
    Case("train-resume-busy", resume("--steps", "4"), "another icadapt process", lambda ws: _hold_lock(ws / "run")),
    Case("train-resume-config-not-json", resume(), "config.json", write("run/config.json", "{not json")),
    Case("train-resume-config-list", resume(), "config.json", write("run/config.json", "[1, 2]")),
    Case("train-resume-config-train-list", resume(), "config.json", edit_json("run/config.json",
                                                                              lambda c: {**c, "train": []})),
    Case("train-resume-config-version-string", resume(), "format_version", edit_json(
        "run/config.json", lambda c: {**c, "format_version": "1"})),
    Case("train-resume-config-lacks-policy", resume(), "policy", edit_json(
        "run/config.json", lambda c: {k: v for k, v in c.items() if k != "policy"})),
    Case("train-resume-model-corrupted", resume("--steps", "4"), "model.safetensors",
         flip_byte(f"{CKPT}/model.safetensors")),
    Case("train-resume-state-truncated", resume("--steps", "4"), "training_state.pt",
         truncate(f"{CKPT}/training_state.pt")),
    Case("train-resume-meta-not-json", resume("--steps", "4"), "meta.json", write(f"{CKPT}/meta.json", "{")),
    Case("train-resume-meta-names-outside", resume("--steps", "4"), "meta.json",
         edit_json(f"{CKPT}/meta.json", lambda m: {**m, "sha256": {**m["sha256"], "../../../etc/passwd": "0"}})),
    Case("train-resume-latest-outside", resume("--steps", "4"), "latest",
         write("run/checkpoints/latest", "step_00000002/../../../outside")),
    Case("train-resume-latest-missing-target", resume("--steps", "4"), "latest",
         write("run/checkpoints/latest", "step_00000099")),
    Case("train-resume-latest-binary", resume("--steps", "4"), "latest", write("run/checkpoints/latest", b"\xff\xfe")),
    # eval: flags and specs
    Case("eval-grid-huge", evaluate(sweep="additive:x:-1..1:100000000"), "100000000"),
    Case("eval-grid-one-point", evaluate(sweep="additive:x:-1..1:1"), "n = 1"),
    Case("eval-grid-malformed", evaluate(sweep="additive:x:-1..:5"), "additive:x:-1..:5"),
    Case("eval-grid-count-word", evaluate(sweep="additive:x:-1..1:five"), "additive:x:-1..1:five"),
    Case("eval-grid-reversed", evaluate(sweep="additive:x:1..-1:5"), "lo < hi"),
    Case("eval-grid-nan", evaluate(sweep="additive:x:nan..1:5"), "additive:x:nan..1:5"),
    Case("eval-no-grid", evaluate(sweep="additive:x:=0.5"), "additive:x:=0.5"),
    Case("eval-grid-and-schedules", evaluate("--schedules", "gaussian:x:0.3"), "--schedules"),
    Case("eval-neither", evaluate(sweep=None), "--sweep"),
    Case("eval-schedule-malformed", evaluate("--schedules", "gaussian:x:", sweep=None), "gaussian:x:"),
    Case("eval-episodes-zero", evaluate("--episodes", "0"), "episodes"),
    Case("eval-episodes-huge", evaluate("--episodes", "1000000"), "episodes"),
    Case("eval-workers-negative", evaluate("--workers", "-1"), "workers"),
    Case("eval-slots-zero", evaluate("--slots", "0"), "slots"),
    Case("eval-adapter", evaluate("--adapter", "kalman"), "kalman"),
    Case("eval-forgetting", evaluate("--adapter", "explicit", "--forgetting", "0"), "forgetting"),
    Case("eval-executor", evaluate("--executor", "slurm"), "--executor"),
    Case("eval-device-unknown", evaluate("--device", "gpu"), "--device"),
    # No machine has a 100th CUDA device, and one without CUDA has none: refused either way, naming the flag.
    Case("eval-device-absent", evaluate("--device", "cuda:99"), "--device cuda:99"),
    Case("eval-task", ("eval", "--policy", RUN, "--task", "metaworld/fly-v3", "--sweep", GRID, "--out", f"{W}/s"),
         "fly-v3"),
    Case("eval-video-cell", evaluate("--videos", "0.7"), "0.7"),
    # eval: the policy's run directory
    Case("eval-policy-missing", evaluate(policy=f"{W}/absent"), "absent"),
    Case("eval-policy-not-a-run", evaluate(policy=f"{W}/sweeps"), "sweeps"),
    Case("eval-policy-no-checkpoint", evaluate(), "checkpoints", remove("run/checkpoints")),
    Case("eval-policy-config-not-json", evaluate(), "config.json", write("run/config.json", "nope")),
    Case("eval-policy-config-train-list", evaluate(), "config.json",
         edit_json("run/config.json", lambda c: {**c, "train": []})),
    Case("eval-policy-config-dynamics-number", evaluate(), "train_dynamics",
         edit_json("run/config.json", lambda c: {**c, "train": {**c["train"], "train_dynamics": 5}})),
    Case("eval-policy-config-policy-field", evaluate(), "config.json",
         edit_json("run/config.json", lambda c: {**c, "policy": {**c["policy"], "width": "wide"}})),
    Case("eval-policy-ema-corrupted", evaluate(), "ema.safetensors", flip_byte(f"{CKPT}/ema.safetensors")),
    Case("eval-policy-model-truncated", evaluate("--no-progress"), "model.safetensors",
         truncate(f"{CKPT}/model.safetensors")),
    Case("eval-policy-normalizer-missing", evaluate(), "normalizer.safetensors",
         remove(f"{CKPT}/normalizer.safetensors")),
    Case("eval-policy-latest-outside", evaluate(), "latest", write("run/checkpoints/latest", "../../elsewhere")),
    # eval: the output directory
    Case("eval-out-other-sweep", evaluate("--episodes", "2", out=SWEEP), "sweep.json"),
    Case("eval-out-sweep-list", evaluate(out=SWEEP), "sweep.json", write("sweeps/run/sweep.json", "[]")),
    Case("eval-out-sweep-not-json", evaluate(out=SWEEP), "sweep.json", write("sweeps/run/sweep.json", "{")),
    Case("eval-out-cells-torn", evaluate(out=SWEEP), "cells.jsonl", write("sweeps/run/cells.jsonl", '{"cell": ')),
    Case("eval-out-cells-without-sweep", evaluate(out=SWEEP), "cells.jsonl", remove("sweeps/run/sweep.json")),
    Case("eval-out-busy", evaluate(out=SWEEP), "another icadapt process", lambda ws: _hold_lock(ws / "sweeps/run")),
    Case("eval-out-a-file", evaluate(out=DEMOS), "demos.hdf5"),
    # probe
    Case("probe-run-missing", ("probe", f"{W}/absent", "--task", TASK), "absent"),
    Case("probe-device", probe("--device", "tpu"), "--device"),
    Case("probe-grid", probe("--grid", "additive:x:0.5"), "additive:x:0.5"),
    Case("probe-episodes", probe("--episodes", "0"), "--episodes"),
    Case("probe-dynamics-number", probe(), "train_dynamics",
         edit_json("run/config.json", lambda c: {**c, "train": {**c["train"], "train_dynamics": 5}})),
    Case("probe-data-missing", probe("--data", f"{W}/absent.hdf5"), "absent.hdf5"),
    Case("probe-task-options", probe("--task-options", "camera"), "--task-options"),
    # report
    Case("report-missing", ("report", f"{W}/absent"), "absent"),
    Case("report-no-sweeps", ("report", f"{W}/run"), "run"),
    Case("report-sweep-list", ("report", f"{W}/sweeps"), "sweep.json", write("sweeps/run/sweep.json", "[]")),
    Case("report-sweep-lacks-policy", ("report", f"{W}/sweeps"), "policy",
         edit_json("sweeps/run/sweep.json", lambda s: {k: v for k, v in s.items() if k != "policy"})),
    Case("report-cells-columns", ("report", f"{W}/sweeps"), "cells.csv", write("sweeps/run/cells.csv", "a,b\n1,2\n")),
    Case("report-cells-not-numbers", ("report", f"{W}/sweeps"), "cells.csv",
         lambda ws: _replace_in(ws / "sweeps/run/cells.csv", ",1,", ",one,")),
    Case("report-manifest-list", ("report", f"{W}/sweeps"), "reproduce.json", write("sweeps/reproduce.json", "[]")),
    # reproduce
    Case("reproduce-recipe", ("reproduce", "fig99", "--task", TASK, "--out", f"{W}/r"), "fig99"),
    Case("reproduce-profile", reproduce("--profile", "huge"), "huge"),
    Case("reproduce-task", ("reproduce", "fig3", "--task", "metaworld/fly-v3", "--profile", "smoke", "--out",
                            f"{W}/r"), "fly-v3"),
    Case("reproduce-workers", reproduce("--workers", "-1"), "--workers"),
    Case("reproduce-device", reproduce("--device", "cuda:99"), "--device cuda:99"),
    Case("reproduce-out-foreign", reproduce(out=f"{W}/sweeps"), "reproduce.json"),
    Case("reproduce-manifest-list", reproduce(out=f"{W}/sweeps"), "reproduce.json", write("sweeps/reproduce.json", "[]")),
    Case("reproduce-manifest-not-json", reproduce(out=f"{W}/sweeps"), "reproduce.json",
         write("sweeps/reproduce.json", "{")),
    Case("reproduce-manifest-recipe-list", reproduce(out=f"{W}/sweeps"), "recipe",
         write("sweeps/reproduce.json", json.dumps({"recipe": [], "stages": {}, "invocations": []}))),
    # export-lerobot
    Case("export-missing", ("export-lerobot", f"{W}/absent.hdf5", "--out", f"{W}/lr"), "absent.hdf5"),
    Case("export-not-hdf5", ("export-lerobot", f"{W}/junk.hdf5", "--out", f"{W}/lr"), "junk.hdf5",
         write("junk.hdf5", "junk")),
    Case("export-fps", ("export-lerobot", DEMOS, "--out", f"{W}/lr", "--fps", "-5"), "--fps"),
    Case("export-out-exists", ("export-lerobot", DEMOS, "--out", f"{W}/lr"), "--overwrite", exported("lr")),
    Case("export-out-not-a-dataset", ("export-lerobot", DEMOS, "--out", RUN, "--overwrite"), "not a LeRobot dataset"),
    Case("export-out-a-file", ("export-lerobot", DEMOS, "--out", DEMOS), "demos.hdf5"),
    Case("export-out-unwritable", ("export-lerobot", DEMOS, "--out", "/proc/icadapt-lerobot"), "/proc"),
    # export-pretrained, and a pretrained directory or hub id as --policy
    Case("pretrained-run-missing", ("export-pretrained", f"{W}/absent", "--out", f"{W}/pt"), "absent"),
    Case("pretrained-no-checkpoint", ("export-pretrained", RUN, "--out", f"{W}/pt"), "checkpoints",
         remove("run/checkpoints")),
    Case("pretrained-weights", ("export-pretrained", RUN, "--out", f"{W}/pt", "--weights", "best"), "--weights"),
    Case("pretrained-sweep-missing", ("export-pretrained", RUN, "--out", f"{W}/pt", "--sweep", f"{W}/absent"),
         "absent"),
    Case("pretrained-out-exists", ("export-pretrained", RUN, "--out", f"{W}/pt"), "--overwrite", pretrained("pt")),
    Case("pretrained-out-not-pretrained", ("export-pretrained", RUN, "--out", SWEEP, "--overwrite"),
         "not a pretrained icadapt directory"),
    Case("eval-pretrained-format-version", evaluate(policy=f"{W}/pt"), "format_version",
         both(pretrained("pt"), edit_json("pt/config.json", lambda c: {**c, "format_version": 99}))),
    Case("eval-pretrained-unknown-key", evaluate(policy=f"{W}/pt"), "colour",
         both(pretrained("pt"), edit_json("pt/config.json", lambda c: {**c, "colour": "red"}))),
    Case("eval-pretrained-weights-missing", evaluate(policy=f"{W}/pt"), "model.safetensors",
         both(pretrained("pt"), remove("pt/model.safetensors.index.json"))),
    Case("eval-hub-id-offline", evaluate(policy="icadapt-tests/no-such-policy"), "Hugging Face Hub"),
    # demo and import-libero
    Case("demo-profile", ("demo", "--profile", "huge", "--out", f"{W}/demo"), "--profile"),
    Case("import-missing", ("import-libero", f"{W}/absent.hdf5", "--out", f"{W}/x.hdf5"), "absent.hdf5"),
    Case("import-not-hdf5", ("import-libero", f"{W}/junk.hdf5", "--out", f"{W}/x.hdf5"), "junk.hdf5",
         write("junk.hdf5", "junk")),
    Case("import-not-libero", ("import-libero", DEMOS, "--out", f"{W}/x.hdf5"), "demos.hdf5"),
    Case("import-task", ("import-libero", DEMOS, "--task", "libero/none/1", "--out", f"{W}/x.hdf5"), "libero/none/1"),
    Case("import-obs-mode", ("import-libero", DEMOS, "--obs-mode", "depth", "--out", f"{W}/x.hdf5"), "depth"),
]

_HELD: list[DirectoryLock] = []


def _hold_lock(directory: Path) -> None:
    """As if another process were writing ``directory``: this process holds its lock until the case ends."""
    lock = DirectoryLock(directory)
    lock.acquire()
    _HELD.append(lock)


def _rename_actions(path: Path) -> None:
    with h5py.File(path, "r+") as f:
        f.move("data/demo_0/actions", "data/demo_0/acts")


def _replace_in(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".icadapt.lock"}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_bad_input_is_one_clear_line_and_loses_nothing(case, workspace, tmp_path, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    for path in ws.rglob("*.json"):  # the run and sweep record their absolute paths: point them at the copy
        path.write_text(path.read_text().replace(str(workspace), str(ws)))
    try:
        if case.damage is not None:
            case.damage(ws)
        before = _digests(ws)
        capsys.readouterr()
        status = main([arg.replace(W, str(ws)) for arg in case.argv])
        err = capsys.readouterr().err
    finally:
        while _HELD:
            _HELD.pop().release()
    assert status == 2, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("icadapt ")]
    assert len(lines) == 1 and ": error: " in lines[0], err
    assert case.names.replace(W, str(ws)) in lines[0], err
    after = _digests(ws)
    changed = [name for name, digest in before.items() if after.get(name) != digest]
    assert not changed, f"changed or removed: {changed}"
    assert not [p for p in ws.rglob("sweep.json") if str(p.relative_to(ws)) not in before], "a refused eval left a sweep.json"
