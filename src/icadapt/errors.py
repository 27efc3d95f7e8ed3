"""The errors icadapt raises on purpose, all under one base class.

The command line turns an `IcadaptError` into one line naming the file, key or flag and what was
expected, and exits with status 2; anything else that escapes a command is a bug and keeps its
traceback, as do the built-in errors with which icadapt's Python API refuses a caller's misuse of it
(a `TypeError` for an argument of the wrong kind). Each class also derives from the built-in error a caller would catch without knowing
icadapt (``except ValueError`` still catches a bad spec, ``except FileNotFoundError`` a missing file).
"""

from __future__ import annotations


class IcadaptError(Exception):
    """Base of every error icadapt raises on purpose; its message names what was wrong and where."""


class InputError(IcadaptError, ValueError):
    """A value, spec or file content that is not what icadapt expects."""


class MissingError(IcadaptError, FileNotFoundError):
    """A file or directory the command needs does not exist."""


class ExistsError(IcadaptError, FileExistsError):
    """An output that is already there and would be lost by going on."""


class BusyError(IcadaptError, BlockingIOError):
    """A directory another live icadapt process is writing (`icadapt.fileio.DirectoryLock`)."""


class MissingKeyError(IcadaptError, KeyError):
    """A key a file, batch or dataset should have and does not."""

    def __str__(self) -> str:  # KeyError's own repr-quotes its message
        return str(self.args[0]) if self.args else ""


class StateError(IcadaptError, RuntimeError):
    """A run or file in a state the command cannot go on from (e.g. an expert that never succeeds)."""


class MissingPackageError(IcadaptError, ImportError):
    """An optional package a command needs is not installed; the message names the extra that provides it."""
