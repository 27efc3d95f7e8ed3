"""LeRobot datasets in and out: exact round trips, LeRobot's v3.0 layout, the same training windows."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="the `lerobot` extra (pyarrow) is not installed")
import pyarrow.parquet as pq  # noqa: E402
from PIL import Image  # noqa: E402

from icadapt.cli import main  # noqa: E402
from icadapt.data import lerobot  # noqa: E402
from icadapt.data.episodes import Episode, EpisodeFile, EpisodeFileError, EpisodeWriter, read_episodes  # noqa: E402
from icadapt.data.lerobot import export_lerobot, read_lerobot  # noqa: E402
from icadapt.data.lerobot.stats import _histogram_quantiles  # noqa: E402
from icadapt.data.windows import WindowDataset  # noqa: E402
from icadapt.dynamics import parse_dynamics  # noqa: E402
from icadapt.errors import ExistsError, InputError  # noqa: E402

TASK = "libero/libero_90/60"  # buildable without LIBERO installed: its proprio dims and fps are known
SETTINGS = {"obs_mode": "pixels", "image_size": 8, "wrist_camera": True}
FILE_ATTRS = {"expert": "scripted", "noise_sigma": 0.3, "seeds": [1, 2, 3], "name": "123", "nothing": None}
# LeRobot's own names and dtypes of the five columns every frame has (lerobot.utils.constants.DEFAULT_FEATURES).
LEROBOT_DEFAULTS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}


def _episode(rng: np.random.Generator, steps: int, **attrs: Any) -> Episode:
    return Episode(
        actions=rng.uniform(-1, 1, size=(steps, 7)).astype(np.float32),
        obs={
            "state": rng.normal(size=(steps, 15)).astype(np.float32),
            "pixels": rng.integers(0, 256, size=(steps, 8, 8, 3), dtype=np.uint8),
            "wrist_pixels": rng.integers(0, 256, size=(steps, 6, 4, 3), dtype=np.uint8),
            "proprio": rng.normal(size=(steps, 8)).astype(np.float32),
            "contact": rng.integers(0, 2, size=steps).astype(np.int32),  # one number per step
        },
        rewards=rng.random(steps).astype(np.float32),
        dones=np.arange(steps) == steps - 1,
        labels=rng.uniform(-1, 1, size=(steps, 7)).astype(np.float32),
        attrs=dict(attrs),
        states=rng.normal(size=(steps, 11)),
    )


def _write(path: Path, episodes: list[Episode], task: str = TASK) -> Path:
    with EpisodeWriter(path, task, SETTINGS, attrs=FILE_ATTRS) as writer:
        for episode in episodes:
            writer.add(episode)
    return path


@pytest.fixture()
def demos(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    episodes = [_episode(rng, 5, seed=7, success=True, init_state=[0.5, -1.0], nested={"eps": [0.1], "kind": "a"}),
                _episode(rng, 9, seed=8, success=False, label="null"),
                _episode(rng, 1)]
    return _write(tmp_path / "demos.hdf5", episodes)


def assert_same_episodes(got: EpisodeFile, want: EpisodeFile) -> None:
    """Every array with its dtype, the obs keys in order, attributes with their types, task and settings."""
    assert got.task == want.task
    assert got.settings == want.settings
    assert _typed(got.attrs) == _typed(want.attrs)
    assert len(got.episodes) == len(want.episodes)
    for i, (a, b) in enumerate(zip(got.episodes, want.episodes, strict=True)):
        for name in ("actions", "rewards", "dones", "labels", "states"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), (i, name)
            if y is not None:
                assert x.dtype == y.dtype and x.shape == y.shape, (i, name, x.dtype, y.dtype, x.shape, y.shape)
                np.testing.assert_array_equal(x, y, err_msg=f"episode {i} {name}")
        assert list(a.obs) == list(b.obs), i
        for key, value in b.obs.items():
            assert a.obs[key].dtype == value.dtype and a.obs[key].shape == value.shape, (i, key)
            np.testing.assert_array_equal(a.obs[key], value, err_msg=f"episode {i} obs/{key}")
        assert _typed(a.attrs) == _typed(b.attrs), i


def _typed(attrs: dict[str, Any]) -> dict[str, tuple[type, Any]]:
    return {key: (type(value), value) for key, value in attrs.items()}


# ---------------------------------------------------------------------------
# round trips


def test_export_reads_back_as_the_episode_file(demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "lerobot"
    report = export_lerobot(demos, out)
    assert (report.episodes, report.frames, report.fps) == (3, 15, 20)
    assert report.images == ("observation.images.pixels", "observation.images.wrist_pixels")

    back = read_episodes(out)  # read_episodes dispatches on a dataset directory
    assert back.path == out
    assert_same_episodes(back, read_episodes(demos))


def test_hdf5_to_lerobot_to_hdf5_is_the_same_file(demos: Path, tmp_path: Path) -> None:
    export_lerobot(demos, tmp_path / "lerobot")
    back = read_lerobot(tmp_path / "lerobot")
    again = tmp_path / "again.hdf5"
    with EpisodeWriter(again, back.task, back.settings, attrs=back.attrs) as writer:
        for episode in back.episodes:
            writer.add(episode)
    assert_same_episodes(read_episodes(again), read_episodes(demos))


def test_a_dataset_exports_again_unchanged(demos: Path, tmp_path: Path) -> None:
    export_lerobot(demos, tmp_path / "one")
    export_lerobot(tmp_path / "one", tmp_path / "two")
    assert_same_episodes(read_episodes(tmp_path / "two"), read_episodes(demos))


def test_obs_keys_restrict_what_is_loaded(demos: Path, tmp_path: Path) -> None:
    export_lerobot(demos, tmp_path / "lerobot")
    got = read_episodes(tmp_path / "lerobot", obs_keys=["state"])
    assert [list(e.obs) for e in got.episodes] == [["state"]] * 3
    with pytest.raises(EpisodeFileError, match="obs/depth: was requested"):
        read_episodes(tmp_path / "lerobot", obs_keys=["depth"])


def test_dart_labels_and_no_labels_both_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    plain = [_episode(rng, 4), _episode(rng, 3)]
    for e in plain:
        e.labels = None
        e.states = None
    path = _write(tmp_path / "plain.hdf5", plain)
    export_lerobot(path, tmp_path / "lerobot")
    info = json.loads((tmp_path / "lerobot/meta/info.json").read_text())
    assert lerobot.LABEL not in info["features"] and lerobot.SIM_STATE not in info["features"]
    assert_same_episodes(read_episodes(tmp_path / "lerobot"), read_episodes(path))


# ---------------------------------------------------------------------------
# the same training data


def test_windows_from_the_dataset_are_the_windows_from_the_hdf5(demos: Path, tmp_path: Path) -> None:
    export_lerobot(demos, tmp_path / "lerobot")
    dynamics = parse_dynamics("affine:x+z:k=U(0.5,1.5),b=U(-0.5,0.5)")
    keys = ["state", "pixels"]
    a = WindowDataset(read_episodes(demos), dynamics, 3, 4, keys)
    b = WindowDataset(read_episodes(tmp_path / "lerobot"), dynamics, 3, 4, keys)
    assert len(a) == len(b) == 15
    index = np.arange(len(a))
    theta = dynamics.sample(np.random.default_rng(1), size=len(a))
    wa, wb = a.windows(index, theta), b.windows(index, theta)
    assert sorted(wa) == sorted(wb)
    for key in wa:
        assert wa[key].dtype == wb[key].dtype, key
        assert bool((wa[key] == wb[key]).all()), key
    ra, rb = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(3):
        ba, bb = a.sample_batch(ra, 16), b.sample_batch(rb, 16)
        assert all(bool((ba[k] == bb[k]).all()) for k in ba)


@pytest.mark.slow
def test_training_from_the_dataset_gives_the_weights_training_from_the_hdf5_gives(tmp_path: Path) -> None:
    from icadapt.policy import PolicyConfig
    from icadapt.training import TrainConfig, train

    rng = np.random.default_rng(0)
    episodes = [Episode(actions=rng.uniform(-1, 1, (12, 2)).astype(np.float32),
                        obs={"state": rng.normal(size=(12, 3)).astype(np.float32)},
                        rewards=np.zeros(12, np.float32), dones=np.arange(12) == 11,
                        labels=rng.uniform(-1, 1, (12, 2)).astype(np.float32)) for _ in range(2)]
    hdf5 = tmp_path / "toy.hdf5"
    with EpisodeWriter(hdf5, "toy", {}) as writer:
        for episode in episodes:
            writer.add(episode)
    export_lerobot(hdf5, tmp_path / "toy-lerobot", fps=10)
    tiny = PolicyConfig(history=1, horizon=4, n_act=2, width=32, layers=2, heads=4, dropout=0.1, obs_encoder="state")
    weights = []
    for data in (hdf5, tmp_path / "toy-lerobot"):
        cfg = TrainConfig(data=str(data), out=str(tmp_path / f"run-{data.name}"), steps=3, batch_size=8,
                          warmup_steps=1, checkpoint_every=3, log_every=1, normalizer_windows=64, history=1,
                          history_encoding="actions", compensation="learned", progress=False)
        with pytest.warns(UserWarning, match="not one icadapt can build"):
            run = train(cfg, tiny)
        weights.append((run / "checkpoints/step_00000003/model.safetensors").read_bytes())
    assert weights[0] == weights[1]


# ---------------------------------------------------------------------------
# LeRobot's v3.0 layout, as its reader expects it


def _frames(root: Path) -> Any:
    return pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))])


def test_info_json_has_lerobots_fields(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    info = json.loads((root / "meta/info.json").read_text())
    assert list(info) == ["codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                          "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                          "data_path", "video_path", "features"]
    assert info["codebase_version"] == "v3.0"
    assert (info["robot_type"], info["fps"]) == ("panda", 20)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 15, 1)
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None  # images are image features, there are no videos
    features = info["features"]
    for name, feature in features.items():
        assert set(feature) == {"dtype", "shape", "names"}, name
        assert "/" not in name  # LeRobot refuses feature names with '/'
        assert isinstance(feature["shape"], list) and all(isinstance(s, int) for s in feature["shape"]), name
    assert list(features)[-5:] == list(LEROBOT_DEFAULTS)
    for name, dtype in LEROBOT_DEFAULTS.items():
        assert features[name] == {"dtype": dtype, "shape": [1], "names": None}
    assert features["observation.state"]["dtype"] == "float32" and features["observation.state"]["shape"] == [15]
    assert features["observation.state"]["names"][7:9] == ["proprio_7", "env_8"]  # LIBERO's 8 proprio entries
    assert features["action"] == {"dtype": "float32", "shape": [7],
                                  "names": ["x", "y", "z", "rx", "ry", "rz", "gripper"]}
    assert features["expert_action"]["shape"] == [7]
    assert features["observation.images.pixels"] == {"dtype": "image", "shape": [8, 8, 3],
                                                     "names": ["height", "width", "channels"]}
    assert features["observation.images.wrist_pixels"]["shape"] == [6, 4, 3]
    assert features["observation.proprio"]["shape"] == [8]
    assert features["observation.contact"] == {"dtype": "int32", "shape": [1], "names": None}
    assert features["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    assert features["next.done"] == {"dtype": "bool", "shape": [1], "names": None}
    assert features["sim_state"] == {"dtype": "float64", "shape": [11], "names": None}


def test_frame_parquet_has_a_column_of_lerobots_type_per_feature(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    features = json.loads((root / "meta/info.json").read_text())["features"]
    files = sorted((root / "data").glob("*/*.parquet"))
    assert [p.relative_to(root).as_posix() for p in files] == ["data/chunk-000/file-000.parquet"]
    schema = pq.read_schema(files[0])
    assert schema.names == list(features)
    for name, feature in features.items():
        kind = schema.field(name).type
        if feature["dtype"] == "image":  # datasets.Image's storage
            assert kind == pa.struct([("bytes", pa.binary()), ("path", pa.string())]), name
        elif feature["shape"] == [1]:  # datasets.Value
            assert kind == pa.from_numpy_dtype(np.dtype(feature["dtype"])), name
        else:  # datasets.Sequence(length=D)
            assert kind == pa.list_(pa.from_numpy_dtype(np.dtype(feature["dtype"])), feature["shape"][0]), name
    assert pq.ParquetFile(files[0]).num_row_groups == 3  # one per episode

    frames = _frames(root).to_pydict()
    n = 15
    assert frames["index"] == list(range(n))
    assert frames["episode_index"] == [0] * 5 + [1] * 9 + [2]
    assert frames["frame_index"] == [*range(5), *range(9), 0]
    assert frames["task_index"] == [0] * n
    np.testing.assert_array_equal(np.array(frames["timestamp"], np.float32),
                                  (np.array(frames["frame_index"]) / 20).astype(np.float32))
    source = read_episodes(demos)
    pixels = np.concatenate([e.obs["pixels"] for e in source.episodes])
    for i, cell in enumerate(frames["observation.images.pixels"]):
        with Image.open(io.BytesIO(cell["bytes"])) as image:
            assert image.format == "PNG" and image.mode == "RGB"
            np.testing.assert_array_equal(np.asarray(image), pixels[i])
    np.testing.assert_array_equal(np.array(frames["expert_action"], np.float32),
                                  np.concatenate([e.labels for e in source.episodes]))


def test_episode_index_is_consistent_with_the_frames(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    info = json.loads((root / "meta/info.json").read_text())
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    names = table.schema.names
    assert names[:7] == ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                         "dataset_from_index", "dataset_to_index"]
    assert names[-2:] == ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    for name in ("episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                 "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"):
        assert table.schema.field(name).type == pa.int64(), name
    assert table.schema.field("tasks").type == pa.list_(pa.string())
    stats_columns = [n for n in names if n.startswith("stats/")]
    assert stats_columns == [f"stats/{f}/{s}" for f in info["features"] for s in lerobot.STAT_KEYS]
    frames = _frames(root).to_pydict()
    at = 0
    for row in table.to_pylist():
        e = row["episode_index"]
        assert row["tasks"] == [TASK]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (at, at + row["length"])
        data = root / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        held = pq.read_table(data, columns=["episode_index", "index"]).to_pydict()
        assert [i for i, ep in zip(held["index"], held["episode_index"]) if ep == e] == list(range(at, at + row["length"]))
        assert root / lerobot.EPISODES_PATH.format(chunk_index=row["meta/episodes/chunk_index"],
                                                   file_index=row["meta/episodes/file_index"]) == path
        assert row["stats/action/count"] == [row["length"]]
        np.testing.assert_allclose(row["stats/action/mean"],
                                   np.mean(frames["action"][at:at + row["length"]], axis=0), rtol=1e-6)
        at += row["length"]
    assert at == info["total_frames"]


def test_stats_json_has_lerobots_keys_and_shapes(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    features = json.loads((root / "meta/info.json").read_text())["features"]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert sorted(stats) == sorted(features)
    for name, feature in features.items():
        assert list(stats[name]) == ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"], name
        shape = (feature["shape"][-1], 1, 1) if feature["dtype"] == "image" else tuple(feature["shape"])
        for key, value in stats[name].items():
            assert np.array(value).shape == ((1,) if key == "count" else shape), (name, key)
        assert stats[name]["count"] == [15]
    source = read_episodes(demos)
    actions = np.concatenate([e.actions for e in source.episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(axis=0))
    np.testing.assert_allclose(stats["action"]["q90"], np.quantile(actions, 0.9, axis=0))
    pixels = np.concatenate([e.obs["pixels"] for e in source.episodes]).reshape(-1, 3) / 255.0
    for stat, expected in (("mean", pixels.mean(axis=0)), ("std", pixels.std(axis=0)), ("min", pixels.min(axis=0)),
                           ("q01", np.quantile(pixels, 0.01, axis=0)), ("q50", np.quantile(pixels, 0.5, axis=0))):
        np.testing.assert_allclose(np.array(stats["observation.images.pixels"][stat]).reshape(3), expected,
                                   err_msg=stat)


def test_tasks_parquet_reads_as_lerobots_indexed_frame(demos: Path, tmp_path: Path) -> None:
    export_lerobot(demos, tmp_path / "lerobot")
    table = pq.read_table(tmp_path / "lerobot/meta/tasks.parquet")
    assert table.schema.names == ["task_index", "task"]
    assert table.to_pydict() == {"task_index": [0], "task": [TASK]}
    # LeRobot reads it with pandas and names a task by its index (tasks.iloc[i].name): the task column must
    # come back as the index, which the pandas metadata says.
    assert table.schema.pandas_metadata["index_columns"] == ["task"]


def test_many_episodes_split_over_files_and_chunks(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, n) for n in (3, 4, 2, 5, 1)])
    root = tmp_path / "lerobot"
    export_lerobot(path, root, chunks_size=2, data_files_size_in_mb=1e-6)  # each episode overflows a file
    files = [p.relative_to(root).as_posix() for p in sorted((root / "data").glob("*/*.parquet"))]
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet",
                     "data/chunk-002/file-000.parquet"]
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert json.loads((root / "meta/info.json").read_text())["chunks_size"] == 2
    assert_same_episodes(read_episodes(root), read_episodes(path))


def test_histogram_quantiles_are_numpys() -> None:
    rng = np.random.default_rng(2)
    for values in (rng.integers(0, 256, 1000), rng.integers(3, 9, 7), np.array([200]), np.array([0, 255])):
        counts = np.bincount(values, minlength=256)
        np.testing.assert_allclose(_histogram_quantiles(counts), np.quantile(values, lerobot.QUANTILES))


def test_a_dataset_lerobot_wrote_reads_by_its_column_names(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    (root / "meta/icadapt.json").unlink()  # what a dataset from LeRobot lacks
    got = read_episodes(root)
    want = read_episodes(demos)
    assert got.task == TASK and got.settings == {} and got.attrs == {}
    for a, b in zip(got.episodes, want.episodes, strict=True):
        assert list(a.obs) == ["state", "proprio", "contact", "pixels", "wrist_pixels"]
        for key in b.obs:
            np.testing.assert_array_equal(a.obs[key].reshape(b.obs[key].shape), b.obs[key])
        for name in ("actions", "labels", "rewards", "dones", "states"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.attrs == {}


def test_columns_icadapt_cannot_read_are_skipped_with_a_warning(demos: Path, tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    (root / "meta/icadapt.json").unlink()
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.append_column("observation.note", pa.array(["hello"] * table.num_rows)), path)
    _edit_json(root / "meta/info.json", lambda d: d["features"].update(
        {"observation.note": {"dtype": "string", "shape": [1], "names": None}}))
    with pytest.warns(UserWarning, match=r"not read: observation.note \(of dtype 'string', not numbers\)"):
        got = read_episodes(root)
    assert "note" not in got.episodes[0].obs and "state" in got.episodes[0].obs
    with pytest.raises(InputError, match="observation.note"):
        read_episodes(root, obs_keys=["note"])


# ---------------------------------------------------------------------------
# refusals


def test_an_existing_output_is_kept(demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "lerobot"
    export_lerobot(demos, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ExistsError, match="--overwrite"):
        export_lerobot(demos, out)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ExistsError, match="not a LeRobot dataset"):
        export_lerobot(demos, other, overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    export_lerobot(demos, out, overwrite=True)  # a dataset is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5", "lerobot", "notes"]


def test_a_failed_export_leaves_nothing(demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*args: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("icadapt.data.lerobot.write._write_tasks", fail)
    with pytest.raises(OSError, match="disk full"):
        export_lerobot(demos, tmp_path / "lerobot")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]


def test_what_a_frame_table_cannot_hold_is_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    mixed = [_episode(rng, 3), _episode(rng, 3)]
    mixed[1].labels = None
    with pytest.raises(InputError, match="labels: demo 0 has them and demo 1 has none"):
        export_lerobot(_write(tmp_path / "mixed.hdf5", mixed), tmp_path / "a")
    grid = _episode(rng, 3)
    grid.obs["depth"] = rng.normal(size=(3, 4, 4)).astype(np.float32)
    with pytest.raises(InputError, match="obs/depth"):
        export_lerobot(_write(tmp_path / "grid.hdf5", [grid]), tmp_path / "b")
    with pytest.raises(InputError, match="--fps"):
        export_lerobot(_write(tmp_path / "toy.hdf5", [_episode(rng, 2)], task="toy"), tmp_path / "c")
    assert not [p for p in tmp_path.iterdir() if p.is_dir()]


def _exported(demos: Path, tmp_path: Path) -> Path:
    root = tmp_path / "lerobot"
    export_lerobot(demos, root)
    return root


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _rewrite_episodes(root: Path, column: str, values: list) -> None:
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    pq.write_table(table.set_column(i, column, pa.array(values, pa.int64())), path)


DAMAGES = {
    "old-version": ("meta/info.json", "codebase_version",
                    lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(codebase_version="v2.1"))),
    "info-not-json": ("meta/info.json", "not valid JSON", lambda r: (r / "meta/info.json").write_text("{")),
    "features-list": ("meta/info.json", "features",
                      lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(features=[]))),
    "total-frames": ("meta/episodes", "total_frames",
                     lambda r: _edit_json(r / "meta/info.json", lambda d: d.update(total_frames=99))),
    "data-missing": ("data/chunk-000/file-000.parquet", "is missing",
                     lambda r: (r / "data/chunk-000/file-000.parquet").unlink()),
    "data-truncated": ("data/chunk-000/file-000.parquet", "cannot be read as parquet",
                       lambda r: (r / "data/chunk-000/file-000.parquet").write_bytes(
                           (r / "data/chunk-000/file-000.parquet").read_bytes()[:200])),
    "episodes-missing": ("meta/episodes", "holds no", lambda r: shutil.rmtree(r / "meta/episodes")),
    "episode-ranges": ("meta/episodes", "do not continue",
                       lambda r: _rewrite_episodes(r, "dataset_to_index", [5, 13, 15])),
    "episode-length": ("data/chunk-000/file-000.parquet", "length",
                       lambda r: (_rewrite_episodes(r, "length", [6, 8, 1]),
                                  _rewrite_episodes(r, "dataset_to_index", [6, 14, 15]),
                                  _rewrite_episodes(r, "dataset_from_index", [0, 6, 14]))),
    "newer-icadapt": ("meta/icadapt.json", "newer than this icadapt",
                      lambda r: _edit_json(r / "meta/icadapt.json", lambda d: d.update(format_version=99))),
    "unknown-feature": ("meta/icadapt.json", "observation.depth",
                        lambda r: _edit_json(r / "meta/icadapt.json",
                                             lambda d: d["obs"][0].update(feature="observation.depth"))),
}


@pytest.mark.parametrize("damage", DAMAGES, ids=list(DAMAGES))
def test_a_damaged_dataset_is_refused_naming_the_file(damage: str, demos: Path, tmp_path: Path) -> None:
    root = _exported(demos, tmp_path)
    rel, words, spoil = DAMAGES[damage]
    spoil(root)
    with pytest.raises(InputError) as info:
        read_episodes(root)
    message = str(info.value)
    assert str(root / rel) in message and words in message, message


def test_a_video_feature_is_refused_when_asked_for(demos: Path, tmp_path: Path) -> None:
    root = _exported(demos, tmp_path)
    _edit_json(root / "meta/info.json", lambda d: d["features"]["observation.images.pixels"].update(dtype="video"))
    with pytest.raises(InputError, match="is a video"):
        read_episodes(root, obs_keys=["pixels"])
    with pytest.warns(UserWarning, match="not read: observation.images.pixels"):
        got = read_episodes(root)
    assert "pixels" not in got.episodes[0].obs and "wrist_pixels" in got.episodes[0].obs


def test_a_directory_that_is_no_dataset_is_refused(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFileError, match="neither an HDF5 episode file nor a LeRobot dataset"):
        read_episodes(tmp_path)


# ---------------------------------------------------------------------------
# command line


def test_export_lerobot_command(demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "lerobot"
    assert main(["export-lerobot", str(demos), "--out", str(out), "--fps", "10"]) == 0
    assert "exported 3 episodes, 15 frames at 10 fps" in capsys.readouterr().out
    assert json.loads((out / "meta/info.json").read_text())["fps"] == 10
    assert main(["export-lerobot", str(demos), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["export-lerobot", str(demos), "--out", str(out), "--fps", "-1"]) == 2
    assert "--fps" in capsys.readouterr().err
