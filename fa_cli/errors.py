"""Every error fa reports as one line, in one tree.

The CLI catches :class:`FaError` and prints its message (no traceback); an error's
``exit_code`` (2 unless a class says otherwise) is the command's exit status. This module
imports nothing of fa, so that every layer can raise these.
"""

from __future__ import annotations


class FaError(Exception):
    """Base of every error fa reports as one line: bad input or an unusable resource."""


class ConfigError(FaError, ValueError):
    """A configuration value is invalid; the message says which and what is allowed."""


class SpecError(FaError, ValueError):
    """A spec is invalid; the message names the file, phase and key."""


class FilterError(FaError, ValueError):
    """A filter is malformed; the message names it and the option it came from."""


class StoreError(FaError, RuntimeError):
    """The database cannot be used; the message says why and what to do."""


class NoDatabase(StoreError):
    """There is no database yet where one was named (no file, or an empty one)."""


class DatabaseUnavailable(StoreError):
    """The database is there but cannot be used now: unreachable, read-only, full. Exit status 1."""

    exit_code = 1


class DatabaseReplaced(StoreError):
    """The SQLite file a worker opened was deleted or replaced while it ran."""

    exit_code = 1


class WorkerStop(StoreError):
    """A worker gives up: the database stayed unusable; the message says what became of its job."""

    exit_code = 1


class QueueError(FaError, RuntimeError):
    """A queue operation cannot be done; the message says why and what to do."""


class CheckpointError(FaError, RuntimeError):
    """A checkpoint cannot be read; the message names the job and step."""


class CheckpointMissing(CheckpointError):
    """No checkpoint at that step (pruned by a running worker, say)."""


class LegacyCheckpointError(CheckpointError):
    """A format-1 checkpoint (pickles): not read; the message says how to convert it."""


class LaunchError(FaError, RuntimeError):
    """A launch cannot be made; the message says why and what to do (nothing was submitted)."""


class RenderError(FaError, RuntimeError):
    """A video cannot be made; the message says why and what to do. Nothing was written."""


class ExportError(FaError):
    """The export cannot be written; the message says why and what to do."""


class LogsError(FaError, LookupError):
    """No such job or attempt; the message says what exists."""
