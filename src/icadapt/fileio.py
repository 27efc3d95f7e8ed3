"""Files icadapt writes and reads back: atomic writes, JSON objects checked on read, one writer per directory.

Durability: every file icadapt writes goes through `atomic_path` (or `write_text_atomic`, which uses
it): the writer writes a temporary file beside the target, which is fsynced and renamed over the target
and, with ``durable=True``, the directory is fsynced so that the rename itself survives a power cut.
Results and run state (cells, configs, checkpoint pointers) need that; a report, plot or video that can
be regenerated from them passes ``durable=False``. A crash at any moment leaves the old file or the new
one, plus at most a hidden ``.NAME.*.tmp`` that `remove_temporaries` clears when the directory is next
opened by its writer. Directories written whole (checkpoints, exports) are renamed into place the same
way (`replace_directory`); an HDF5 episode file is fsynced and renamed by its writer.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any, Callable, Iterator

from icadapt.errors import BusyError, ExistsError, InputError, MissingError

LOCK_FILE = ".icadapt.lock"


def fsync_path(path: Path) -> None:
    """fsync a file or a directory by its path (a directory's fsync makes a rename in it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temporary_path(path: Path, suffix: str = "") -> Path:
    """A hidden sibling of ``path`` that `remove_temporaries` recognises: ``.NAME.<random>.tmp``, then
    ``suffix`` (for a writer that reads the format from the name)."""
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp{suffix}")


def check_directory_out(out: Path, overwrite: bool, replaceable: Callable[[Path], bool], kind: str) -> None:
    """Refuse ``--out`` unless it is free, or ``overwrite`` is set and it holds ``kind`` (``replaceable``
    recognises one): a directory is written whole and renamed onto ``out``, so only its own kind is replaced."""
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ExistsError(f"{out}: exists and is not a directory; choose another --out")
        if not overwrite:
            raise ExistsError(f"{out}: already exists; pass --overwrite to replace it, or choose another --out")
        if not replaceable(out):
            raise ExistsError(f"{out}: exists and is not {kind}; icadapt replaces only such a directory, "
                              "choose another --out")
    out.parent.mkdir(parents=True, exist_ok=True)


def replace_directory(tmp: Path, out: Path) -> None:
    """Rename the finished directory ``tmp`` onto ``out``; an old one there is moved aside first, removed after."""
    old = None
    if out.exists():
        old = temporary_path(out)
        os.rename(out, old)
    os.rename(tmp, out)
    fsync_path(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, durable: bool = True, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` for the block to write; renamed over ``path`` when the block ends,
    deleted if it raises (see the module docstring for ``durable``). The temporary name ends in ``.tmp``,
    or with ``keep_suffix`` in ``.tmp`` and ``path``'s suffix, for a writer that reads the format from it."""
    path = Path(path)
    tmp = temporary_path(path, path.suffix if keep_suffix else "")
    try:
        yield tmp
        fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_path(path.parent)


def write_text_atomic(path: str | Path, text: str, *, durable: bool = True) -> None:
    """Replace ``path`` by ``text`` in one rename (see the module docstring for ``durable``)."""
    with atomic_path(path, durable=durable) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)


def write_json_atomic(path: str | Path, data: Any, *, durable: bool = True) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True), durable=durable)


def read_json(path: str | Path, what: str = "a JSON object") -> dict[str, Any]:
    """The JSON object in ``path``; anything else is an `InputError` that names the file and says ``what``
    it should hold."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MissingError(f"{path}: missing (it should hold {what})") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a file holding {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc}); it should hold {what}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: holds a JSON {type(data).__name__}, expected {what}")
    return data


def relative_path(path: str | Path, start: str | Path) -> str:
    """``path`` as a file in directory ``start`` records it: relative to ``start`` and beginning ``./`` or
    ``../``, so that a directory moved or copied together with what it names still finds it, and so that
    `resolve_path` tells it from a name that is not a path (a hub id). Two places that share no directory
    but the root are unlikely to move together: there the path is absolute."""
    target, base = os.path.abspath(path), os.path.abspath(start)
    common = os.path.commonpath([target, base])
    if common == os.path.dirname(common):  # only the root is its own parent
        return target
    rel = Path(os.path.relpath(target, base)).as_posix()
    return rel if rel in (".", "..") or rel.startswith("../") else f"./{rel}"


def resolve_path(recorded: str, start: str | Path) -> str:
    """A path that a file in directory ``start`` recorded: one `relative_path` wrote, resolved against
    ``start``; anything else (an absolute path, a hub id) as recorded."""
    if recorded in (".", "..") or recorded.startswith(("./", "../")):
        return os.path.normpath(os.path.join(os.path.abspath(start), recorded))
    return recorded


def remove_temporaries(directory: str | Path) -> list[Path]:
    """Delete what an interrupted writer left in ``directory``: ``.*.tmp[.SUFFIX]`` files and ``.tmp_*`` directories.

    Only the directory's writer may call this (it holds the `DirectoryLock`), since another writer's
    temporaries look the same. Returns what was removed.
    """
    removed = []
    for entry in Path(directory).iterdir() if Path(directory).is_dir() else ():
        name = entry.name
        if name.startswith(".tmp_") and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        elif name.startswith(".") and (name.endswith(".tmp") or name.endswith(".tmp" + entry.suffix)) and entry.is_file():
            entry.unlink(missing_ok=True)
        else:
            continue
        removed.append(entry)
    return removed


class DirectoryLock:
    """An exclusive OS lock (``flock``) on ``directory/.icadapt.lock`` for as long as a run writes there.

    A second icadapt process that tries to write the same directory is refused with `BusyError` naming
    the holder's pid. The kernel drops the lock when its holder exits, however it exits, so a lock file
    left by a killed process blocks nothing. The file is removed on release, and a lock taken on a file
    that another process removed meanwhile is retaken on the new one, so two holders never coexist.
    """

    def __init__(self, directory: str | Path, what: str = "run") -> None:
        self.directory = Path(directory)
        self.what = what
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.directory / LOCK_FILE

    def acquire(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
                os.close(fd)
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                raise BusyError(
                    f"{self.directory}: another icadapt process (pid {holder or 'unknown'}) is writing this "
                    f"{self.what}; wait for it to finish, or write to another directory"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    break
            os.close(fd)  # the holder before us removed the file between our open and our lock
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

