"""The HDF5 episode store: exact round trips, validating reads, atomic writes, LIBERO files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from icadapt.data import episodes as episodes_module
from icadapt.data.episodes import (
    FORMAT_VERSION,
    Episode,
    EpisodeFileError,
    EpisodeWriter,
    read_episodes,
)

TASK = "metaworld/pick-place-v3"
SETTINGS = {"obs_mode": "pixels", "image_size": [8, 8], "camera": {"name": "corner", "flip": True}}


def _episode(rng: np.random.Generator, steps: int, labels: bool = False, **attrs: Any) -> Episode:
    return Episode(
        actions=rng.normal(size=(steps, 4)).astype(np.float32),
        obs={
            "state": rng.normal(size=(steps, 6)).astype(np.float32),
            "pixels": rng.integers(0, 256, size=(steps, 8, 8, 3), dtype=np.uint8),
        },
        rewards=rng.random(steps).astype(np.float32),
        dones=np.arange(steps) == steps - 1,
        labels=rng.normal(size=(steps, 4)).astype(np.float32) if labels else None,
        attrs=dict(attrs),
    )


def _write(path: Path, episodes: list[Episode], **kwargs: Any) -> Path:
    with EpisodeWriter(path, TASK, SETTINGS, **kwargs) as writer:
        for episode in episodes:
            writer.add(episode)
    return path


def _refused(path: Path, *words: str, **kwargs: Any) -> str:
    """Reading ``path`` fails with a message naming the file and every word."""
    with pytest.raises(EpisodeFileError) as info:
        read_episodes(path, **kwargs)
    message = str(info.value)
    for word in (str(path), *words):
        assert word in message, f"{word!r} not in {message!r}"
    return message


def _typed(attrs: dict[str, Any]) -> dict[str, tuple[type, Any]]:
    return {key: (type(value), value) for key, value in attrs.items()}


# ---------------------------------------------------------------------------
# round trip


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    demo_attrs = {
        "seed": 7,
        "success": True,
        "score": 0.125,
        "name": "123",  # a string that parses as JSON must stay a string
        "null_text": "null",
        "nothing": None,
        "init_state": [0.5, -1.0, 2.0],
        "nested": {"eps": [0.1, -0.2], "kind": "additive"},
    }
    written = [
        _episode(rng, 5, labels=False, **demo_attrs),
        _episode(rng, 9, labels=True, seed=8, success=False),
        _episode(rng, 1, labels=False),
    ]
    file_attrs = {"expert": "scripted", "noise_sigma": 0.3, "seeds": [1, 2, 3]}
    path = _write(tmp_path / "demos.hdf5", written, attrs=file_attrs)

    read = read_episodes(path)

    assert read.path == path
    assert read.task == TASK
    assert read.settings == {"obs_mode": "pixels", "image_size": [8, 8],
                             "camera": {"name": "corner", "flip": True}}
    assert _typed(read.attrs) == _typed(file_attrs)
    assert len(read.episodes) == len(written)
    for got, want in zip(read.episodes, written, strict=True):
        assert len(got) == len(want)
        for name in ("actions", "rewards", "dones"):
            assert getattr(got, name).dtype == getattr(want, name).dtype, name
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        assert list(got.obs) == list(want.obs)
        for key, value in want.obs.items():
            assert got.obs[key].dtype == value.dtype, key
            np.testing.assert_array_equal(got.obs[key], value)
        if want.labels is None:
            assert got.labels is None
        else:
            assert got.labels is not None and got.labels.dtype == np.float32
            np.testing.assert_array_equal(got.labels, want.labels)
        assert _typed(got.attrs) == _typed(want.attrs)


def test_layout_is_robomimic_style(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 4), _episode(rng, 6, labels=True)])
    with h5py.File(path, "r") as handle:
        data = handle["data"]
        assert data.attrs["task"] == TASK
        assert json.loads(data.attrs["settings"]) == SETTINGS
        assert data.attrs["format_version"] == FORMAT_VERSION
        assert data.attrs["num_demos"] == 2
        assert data.attrs["total"] == 10
        assert json.loads(data.attrs["env_args"]) == {"env_name": TASK, "env_kwargs": SETTINGS}
        assert sorted(data) == ["demo_0", "demo_1"]
        assert data["demo_1"].attrs["num_samples"] == 6
        assert sorted(data["demo_1"]) == ["actions", "dones", "labels", "obs", "rewards"]
        assert "labels" not in data["demo_0"]
        assert data["demo_0/dones"].dtype == np.uint8
        assert data["demo_0/obs/pixels"].compression == "gzip"
        assert data["demo_0/obs/state"].compression is None
        assert data["demo_0/actions"].compression is None


def test_demos_come_back_in_numeric_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 2, index=i) for i in range(12)])
    read = read_episodes(path)
    assert [episode.attrs["index"] for episode in read.episodes] == list(range(12))


def test_obs_keys_restrict_what_is_loaded(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 3), _episode(rng, 4)])
    read = read_episodes(path, obs_keys=["state"])
    assert [list(episode.obs) for episode in read.episodes] == [["state"], ["state"]]
    _refused(path, "demo_0", "obs/depth", "requested", obs_keys=["state", "depth"])


# ---------------------------------------------------------------------------
# refusals


@pytest.mark.parametrize("keep", [0.5, 0.98], ids=["half", "tail-cut"])
def test_truncated_file_is_refused(tmp_path: Path, keep: float) -> None:
    rng = np.random.default_rng(4)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 20) for _ in range(3)])
    size = path.stat().st_size
    with path.open("r+b") as handle:
        handle.truncate(int(size * keep))
    _refused(path, "truncated")


def test_non_hdf5_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    path.write_text("not an hdf5 file\n")
    _refused(path, "not an HDF5 file")


@pytest.mark.parametrize("key", ["actions", "labels", "obs/state", "rewards"])
def test_non_finite_values_are_refused(tmp_path: Path, key: str) -> None:
    rng = np.random.default_rng(5)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 4, labels=True) for _ in range(3)])
    with h5py.File(path, "r+") as handle:
        dataset = handle[f"data/demo_1/{key}"]
        values = dataset[()]
        values.reshape(len(values), -1)[2, 0] = np.nan
        dataset[...] = values
    message = _refused(path, "demo_1", key, "non-finite")
    assert "step 2" in message


def _h5_demo(group: h5py.Group, steps: int, action_dim: int = 4) -> None:
    """One valid demo in icadapt's layout, built with h5py alone."""
    group.create_dataset("actions", data=np.zeros((steps, action_dim), np.float32))
    group.create_dataset("obs/state", data=np.zeros((steps, 3), np.float32))
    group.create_dataset("rewards", data=np.zeros(steps, np.float32))
    group.create_dataset("dones", data=np.zeros(steps, np.uint8))
    group.attrs["num_samples"] = steps


def _h5_file(path: Path, lengths: tuple[int, ...] = (3, 5)) -> h5py.File:
    """An open, valid icadapt file built with h5py alone, for a test to break before closing."""
    handle = h5py.File(path, "w")
    data = handle.create_group("data")
    data.attrs.update(
        task=TASK, settings=json.dumps(SETTINGS), format_version=FORMAT_VERSION,
        num_demos=len(lengths), total=sum(lengths),
        env_args=json.dumps({"env_name": TASK, "env_kwargs": SETTINGS}),
    )
    for index, steps in enumerate(lengths):
        _h5_demo(data.create_group(f"demo_{index}"), steps)
    return handle


def _with_dataset(path: Path, demo: str, key: str, data: np.ndarray) -> Path:
    """A valid file whose ``demo``'s dataset ``key`` is replaced by (or added as) ``data``."""
    with _h5_file(path) as handle:
        group = handle[f"data/{demo}"]
        if key in group:
            del group[key]
        group.create_dataset(key, data=data)
    return path


def test_hand_built_file_reads(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    _h5_file(path).close()
    read = read_episodes(path)
    assert [len(episode) for episode in read.episodes] == [3, 5]


@pytest.mark.parametrize("key", ["actions", "obs", "rewards", "dones"])
def test_missing_key_is_refused(tmp_path: Path, key: str) -> None:
    path = tmp_path / "hand.hdf5"
    with _h5_file(path) as handle:
        del handle[f"data/demo_1/{key}"]
    _refused(path, "demo_1", key, "missing")


def test_missing_data_group_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    with h5py.File(path, "w") as handle:
        handle.create_dataset("actions", data=np.zeros((3, 4), np.float32))
    _refused(path, "data", "missing")


@pytest.mark.parametrize(
    ("key", "replacement"),
    [
        ("rewards", np.zeros(4, np.float32)),
        ("dones", np.zeros(6, np.uint8)),
        ("obs/state", np.zeros((4, 3), np.float32)),
        ("labels", np.zeros((4, 4), np.float32)),
    ],
)
def test_mismatched_lengths_are_refused(tmp_path: Path, key: str, replacement: np.ndarray) -> None:
    path = _with_dataset(tmp_path / "hand.hdf5", "demo_1", key, replacement)
    _refused(path, "demo_1", key, f"has {len(replacement)} steps but actions has 5")


def test_num_samples_mismatch_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    with _h5_file(path) as handle:
        handle["data/demo_1"].attrs["num_samples"] = 4
    _refused(path, "demo_1", "num_samples", "says 4")


def test_num_demos_mismatch_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    with _h5_file(path) as handle:
        handle["data"].attrs["num_demos"] = 3
    _refused(path, "data", "num_demos", "says 3")


@pytest.mark.parametrize(
    ("key", "replacement", "words"),
    [
        ("actions", np.zeros((5, 4), np.int64), ("int64", "floating point")),
        ("actions", np.zeros(5, np.float32), ("1-d", "expected 2-d")),
        ("dones", np.zeros(5, np.float32), ("float32", "bool or integer")),
        ("dones", np.full(5, 2, np.uint8), ("0/1",)),
        ("labels", np.zeros((5,), np.int32), ("int32",)),
        ("obs/state", np.array([b"a"] * 5), ("numeric",)),
    ],
)
def test_wrong_dtypes_and_shapes_are_refused(
    tmp_path: Path, key: str, replacement: np.ndarray, words: tuple[str, ...]
) -> None:
    path = _with_dataset(tmp_path / "hand.hdf5", "demo_1", key, replacement)
    _refused(path, "demo_1", key, *words)


def test_action_dims_differing_between_demos_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    with _h5_file(path) as handle:
        del handle["data/demo_1"]
        _h5_demo(handle["data"].create_group("demo_1"), 5, action_dim=7)
    _refused(path, "demo_1", "actions", "7 dims", "demo_0 has 4")


def test_newer_format_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "hand.hdf5"
    with _h5_file(path) as handle:
        handle["data"].attrs["format_version"] = FORMAT_VERSION + 1
    _refused(path, "format_version", "newer")


def test_missing_file_is_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="absent.hdf5"):
        read_episodes(tmp_path / "absent.hdf5")


# ---------------------------------------------------------------------------
# writer validation


def test_writer_refuses_bad_episodes_and_keeps_going(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    path = tmp_path / "demos.hdf5"
    with EpisodeWriter(path, TASK, SETTINGS) as writer:
        writer.add(_episode(rng, 3))
        nan = _episode(rng, 3)
        nan.actions[1, 2] = np.inf
        with pytest.raises(ValueError, match=r"demo_1.*actions.*non-finite"):
            writer.add(nan)
        short = _episode(rng, 3)
        short.obs["state"] = short.obs["state"][:2]
        with pytest.raises(ValueError, match=r"demo_1.*obs/state.*2 steps"):
            writer.add(short)
        other_keys = _episode(rng, 3)
        del other_keys.obs["pixels"]
        with pytest.raises(ValueError, match=r"demo_1.*obs.*differ from demo_0"):
            writer.add(other_keys)
        wide = _episode(rng, 3)
        wide.actions = np.zeros((3, 5), np.float32)
        with pytest.raises(ValueError, match=r"demo_1.*actions.*5 dims"):
            writer.add(wide)
        with pytest.raises(ValueError, match=r"num_samples.*reserved"):
            writer.add(_episode(rng, 3, num_samples=3))
        with pytest.raises(ValueError, match=r"'when'.*JSON"):
            writer.add(_episode(rng, 3, when=object()))
        writer.add(_episode(rng, 4))
    assert [len(episode) for episode in read_episodes(path).episodes] == [3, 4]


# ---------------------------------------------------------------------------
# atomicity


def test_exception_inside_writer_leaves_nothing(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    with pytest.raises(RuntimeError, match="collection failed"):
        with EpisodeWriter(tmp_path / "demos.hdf5", TASK, SETTINGS) as writer:
            writer.add(_episode(rng, 5))
            assert len(list(tmp_path.iterdir())) == 1  # the temporary file, while writing
            raise RuntimeError("collection failed")
    assert list(tmp_path.iterdir()) == []


def test_sigkill_mid_write_leaves_no_final_file(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    child = textwrap.dedent(
        """
        import sys
        import numpy as np
        from icadapt.data.episodes import Episode, EpisodeWriter

        rng = np.random.default_rng(0)
        with EpisodeWriter(sys.argv[1], "t", {}) as writer:
            for index in range(10**9):
                steps = 40
                writer.add(Episode(
                    actions=np.zeros((steps, 4), np.float32),
                    obs={"pixels": rng.integers(0, 256, (steps, 32, 32, 3), dtype=np.uint8)},
                    rewards=np.zeros(steps, np.float32),
                    dones=np.zeros(steps, bool),
                ))
                if index == 2:
                    print("writing", flush=True)
        """
    )
    src = Path(episodes_module.__file__).resolve().parents[3]
    pythonpath = os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-c", child, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert process.stdout is not None
        assert process.stdout.readline().strip() == "writing"
        process.send_signal(signal.SIGKILL)
        assert process.wait(timeout=10) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert not path.exists()
    leftovers = [p.name for p in tmp_path.iterdir()]
    # Evidence the child really was mid-write: its temporary file is all that remains.
    assert len(leftovers) == 1 and leftovers[0].startswith(".demos.hdf5.")
    assert leftovers[0].endswith(".tmp")


def test_existing_file_without_overwrite_fails_before_any_work(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    path.write_bytes(b"earlier collection")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        EpisodeWriter(path, TASK, SETTINGS)
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]
    assert path.read_bytes() == b"earlier collection"


def test_overwrite_replaces_only_on_close(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    path = _write(tmp_path / "demos.hdf5", [_episode(rng, 2)])
    with EpisodeWriter(path, TASK, SETTINGS, overwrite=True) as writer:
        writer.add(_episode(rng, 6))
        writer.add(_episode(rng, 7))
        assert [len(e) for e in read_episodes(path).episodes] == [2]
    assert [len(e) for e in read_episodes(path).episodes] == [6, 7]
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]


def test_missing_directory_fails_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        EpisodeWriter(missing / "demos.hdf5", TASK, SETTINGS)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(FileNotFoundError, match=str(blocker)):
        EpisodeWriter(blocker / "demos.hdf5", TASK, SETTINGS)


def test_read_only_directory_fails_naming_it(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    if os.access(locked, os.W_OK):
        pytest.skip("running as root: permission bits do not stop writes")
    with pytest.raises(PermissionError, match=f"directory {locked} is not writable"):
        EpisodeWriter(locked / "demos.hdf5", TASK, SETTINGS)


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_directory_refusing_files_fails_naming_it() -> None:
    # sysfs refuses new files even to root, which permission bits cannot show.
    with pytest.raises(PermissionError, match="directory /sys/kernel"):
        EpisodeWriter("/sys/kernel/demos.hdf5", TASK, SETTINGS)


# ---------------------------------------------------------------------------
# LIBERO's own files


def _libero_file(path: Path, header: dict[str, Any], lengths: tuple[int, ...] = (4, 6)) -> None:
    """A file as LIBERO's scripts/create_dataset.py writes it (h5py only, no icadapt attrs)."""
    rng = np.random.default_rng(9)
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        data.attrs.update(header)
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = len(lengths)
        data.attrs["total"] = sum(lengths)
        for index, steps in enumerate(lengths):
            demo = data.create_group(f"demo_{index}")
            obs = demo.create_group("obs")
            pixels = rng.integers(0, 256, (steps, 8, 8, 3), dtype=np.uint8)
            obs.create_dataset("agentview_rgb", data=pixels)
            obs.create_dataset("joint_states", data=rng.normal(size=(steps, 7)))
            obs.create_dataset("gripper_states", data=rng.normal(size=(steps, 2)))
            demo.create_dataset("actions", data=rng.uniform(-1, 1, size=(steps, 7)))
            demo.create_dataset("states", data=rng.normal(size=(steps, 20)))
            demo.create_dataset("robot_states", data=rng.normal(size=(steps, 9)))
            rewards = np.zeros(steps, np.uint8)
            rewards[-1] = 1
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=rewards.copy())
            demo.attrs["num_samples"] = steps
            demo.attrs["model_file"] = "<mujoco model='x'/>"
            demo.attrs["init_state"] = np.arange(3, dtype=np.float64)


PROBLEM_INFO = {
    "problem_name": "libero_living_room_tabletop_manipulation",
    "domain_name": "robosuite",
    "language_instruction": "pick up the black bowl on the left and put it in the tray",
}
ENV_KWARGS = {"control_freq": 20, "camera_heights": 128, "camera_names": ["agentview"]}
ENV_ARGS = {"type": 1, "env_name": "Libero_Living_Room_Tabletop_Manipulation",
            "problem_name": PROBLEM_INFO["problem_name"], "env_kwargs": ENV_KWARGS}


def test_libero_file_reads(tmp_path: Path) -> None:
    path = tmp_path / "LIVING_ROOM_SCENE4_demo.hdf5"
    _libero_file(path, {
        "env_name": "Libero_Living_Room_Tabletop_Manipulation",
        "problem_info": json.dumps(PROBLEM_INFO),
        "env_args": json.dumps(ENV_ARGS),
        "bddl_file_name": "libero_90/LIVING_ROOM_SCENE4.bddl",
    })
    read = read_episodes(path)
    assert read.task == "Libero_Living_Room_Tabletop_Manipulation"
    assert read.settings == ENV_KWARGS
    assert read.attrs["problem_info"] == PROBLEM_INFO
    assert read.attrs["bddl_file_name"] == "libero_90/LIVING_ROOM_SCENE4.bddl"
    assert [len(episode) for episode in read.episodes] == [4, 6]
    with h5py.File(path, "r") as handle:
        for index, episode in enumerate(read.episodes):
            demo = handle[f"data/demo_{index}"]
            assert episode.actions.dtype == np.float32
            np.testing.assert_array_equal(episode.actions, demo["actions"][()].astype(np.float32))
            assert episode.dones.dtype == np.bool_ and episode.dones[-1] and not episode.dones[0]
            assert episode.rewards.dtype == np.float32 and episode.rewards[-1] == 1.0
            assert episode.labels is None
            assert sorted(episode.obs) == ["agentview_rgb", "gripper_states", "joint_states"]
            assert episode.obs["agentview_rgb"].dtype == np.uint8
            np.testing.assert_array_equal(episode.obs["joint_states"], demo["obs/joint_states"][()])
            assert episode.attrs == {
                "model_file": "<mujoco model='x'/>",
                "init_state": [0.0, 1.0, 2.0],
            }


@pytest.mark.parametrize(
    ("header", "task"),
    [
        ({"problem_info": json.dumps(PROBLEM_INFO)}, PROBLEM_INFO["problem_name"]),
        ({"env_args": json.dumps(ENV_ARGS)}, ENV_ARGS["env_name"]),
        ({}, ""),
    ],
    ids=["problem_info", "env_args", "nothing"],
)
def test_libero_task_falls_back(tmp_path: Path, header: dict[str, Any], task: str) -> None:
    path = tmp_path / "libero.hdf5"
    _libero_file(path, header)
    read = read_episodes(path)
    assert read.task == task
    assert read.settings == (ENV_KWARGS if "env_args" in header else {})


def test_libero_file_is_still_validated(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    _libero_file(path, {"env_name": "x"})
    with h5py.File(path, "r+") as handle:
        handle["data/demo_1/actions"][0, 3] = np.nan
    _refused(path, "demo_1", "actions", "non-finite")


def test_simulator_states_round_trip_and_are_checked(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    episode = _episode(rng, 6)
    episode.states = rng.normal(size=(6, 11))
    path = _write(tmp_path / "states.hdf5", [episode])
    back = read_episodes(path).episodes[0]
    np.testing.assert_array_equal(back.states, episode.states)
    assert back.states.dtype == np.float64
    assert read_episodes(_write(tmp_path / "none.hdf5", [_episode(rng, 3)])).episodes[0].states is None
    bad = _episode(rng, 6)
    bad.states = rng.normal(size=(5, 11))
    with pytest.raises(ValueError, match="states"):
        _write(tmp_path / "bad.hdf5", [bad])
