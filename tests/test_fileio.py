"""Atomic writes, JSON reads that name the file, and the one-writer lock (tested across real processes)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import pytest

from icadapt.errors import BusyError, InputError, MissingError
from icadapt.fileio import LOCK_FILE, DirectoryLock, read_json, remove_temporaries, write_json_atomic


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
    (tmp_path / "cells.jsonl").write_text("kept")
    (tmp_path / ".hidden").write_text("kept")
    removed = remove_temporaries(tmp_path)
    assert sorted(p.name for p in removed) == [".cells.jsonl.1a2b.tmp", ".tmp_step_00000010_abcd"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "cells.jsonl"]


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
