"""Atomic writes, JSON reads that name the file, and the one-writer lock (tested across real processes)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import pytest

from icadapt.errors import BusyError, InputError, MissingError
from icadapt.fileio import (
    LOCK_FILE,
    DirectoryLock,
    atomic_path,
    read_json,
    relative_path,
    remove_temporaries,
    resolve_path,
    write_json_atomic,
)


def test_write_json_atomic_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "config.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"b": [1, 2]}, durable=False)
    assert read_json(path) == {"b": [1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]


@pytest.mark.parametrize("content, expected", [
    (None, MissingError), ("{", InputError), ("[1]", InputError), (b"\xff\xfe", InputError),
])
def test_read_json_names_the_file_and_what_it_should_hold(tmp_path, content, expected):
    path = tmp_path / "sweep.json"
    if content is not None:
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(expected, match=rf"{path}.*a sweep"):
        read_json(path, "a sweep")


def test_remove_temporaries_takes_only_what_a_killed_writer_leaves(tmp_path):
    (tmp_path / ".cells.jsonl.1a2b.tmp").write_text("torn")
    (tmp_path / ".tmp_step_00000010_abcd").mkdir()
    (tmp_path / ".ep0.mp4.1a2b.tmp.mp4").write_text("torn")  # a writer that reads the format from the name
    (tmp_path / "cells.jsonl").write_text("kept")
    (tmp_path / ".hidden").write_text("kept")
    (tmp_path / ".hidden.mp4").write_text("kept")
    removed = remove_temporaries(tmp_path)
    assert sorted(p.name for p in removed) == [".cells.jsonl.1a2b.tmp", ".ep0.mp4.1a2b.tmp.mp4",
                                               ".tmp_step_00000010_abcd"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", ".hidden.mp4", "cells.jsonl"]


def test_an_atomic_path_publishes_whole_or_not_at_all(tmp_path):
    target = tmp_path / "video.mp4"
    with atomic_path(target, keep_suffix=True) as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".tmp.mp4") and not target.exists()
        tmp.write_text("new")
    assert target.read_text() == "new"
    with pytest.raises(RuntimeError), atomic_path(target, durable=False) as tmp:
        tmp.write_text("torn")
        raise RuntimeError("the writer failed")
    assert target.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["video.mp4"]


def _hold(directory, ready, release) -> None:
    with DirectoryLock(directory):
        ready.set()
        release.wait(30)


def _hold_until_killed(directory, ready) -> None:
    DirectoryLock(directory).acquire()
    ready.set()
    signal.pause()


def test_a_second_writer_is_refused_with_the_holders_pid_and_gets_the_lock_once_it_is_released(tmp_path):
    ctx = mp.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(tmp_path, ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(BusyError, match=rf"{tmp_path}: another icadapt process \(pid {holder.pid}\)"):
            DirectoryLock(tmp_path).acquire()
    finally:
        release.set()
        holder.join(30)
    with DirectoryLock(tmp_path):
        assert (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    assert not (tmp_path / LOCK_FILE).exists()


def test_the_lock_of_a_killed_process_blocks_nothing(tmp_path):
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold_until_killed, args=(tmp_path, ready))
    holder.start()
    assert ready.wait(30)
    os.kill(holder.pid, signal.SIGKILL)
    holder.join(30)
    assert (tmp_path / LOCK_FILE).exists()  # left behind, as after a crash
    with DirectoryLock(tmp_path):
        pass


def test_a_path_recorded_relative_to_its_file_resolves_there_and_other_names_are_kept(tmp_path):
    run = tmp_path / "runs" / "a"
    assert relative_path(tmp_path / "demos.hdf5", run) == "../../demos.hdf5"
    assert relative_path(run / "sub" / "x", run) == "./sub/x" and relative_path(run, run) == "."
    assert relative_path("/elsewhere/demos.hdf5", run) == "/elsewhere/demos.hdf5"  # only the root in common
    assert resolve_path("../../demos.hdf5", run) == str(tmp_path / "demos.hdf5")
    assert resolve_path("./sub/x", run) == str(run / "sub" / "x") and resolve_path(".", run) == str(run)
    # A hub id, a built-in source and an absolute path are not relative to the file.
    for name in ("owner/policy", "expert", "/data/demos.hdf5"):
        assert resolve_path(name, run) == name
