"""The library's exceptions and warnings: one base class, :class:`AcciturnError`.

Every error the library raises for a problem of the user's input (a release, a file, a filter,
a configuration, an output folder) is an :class:`AcciturnError`, and each subclass also derives
from the builtin exception it stands for (``ReleaseError`` is a ``RuntimeError``,
``SelectionError`` and ``ConfigError`` are ``ValueError``\\ s), so ``except ValueError`` code keeps
working. The ``acciturn`` command line catches :class:`AcciturnError` once and prints its message
as one line (``--debug`` shows the traceback).

This module imports nothing, so every layer of the package can use it.
"""

from __future__ import annotations

from typing import Optional


class AcciturnError(Exception):
    """Base class of the library's errors. ``cli_message`` (when set) is the same advice in
    command-line syntax, printed by ``acciturn`` instead of the Python wording."""

    cli_message: Optional[str] = None


class ReleaseError(AcciturnError, RuntimeError):
    """A release (or a file in it) is missing, corrupt, or cannot serve the request."""


class NotCalibratedError(ReleaseError):
    """A filter on calibration errors was asked of a release that is not calibrated."""


class SelectionError(AcciturnError, ValueError):
    """A filter names values the release does not have (a split, category or video id)."""


class ConfigError(AcciturnError, ValueError):
    """A training configuration, an override or a config name that cannot be used."""


class CheckpointError(AcciturnError, ValueError):
    """A file given as a checkpoint that is not one written by ``acciturn train``."""


class RunMismatchError(AcciturnError, ValueError):
    """A training run folder that belongs to another release, stage or configuration."""


class EvalError(AcciturnError, ValueError):
    """A benchmark, its data or the evaluation settings cannot be used."""


class MissingDataError(AcciturnError, FileNotFoundError):
    """A file or folder the request needs does not exist (e.g. benchmark data)."""


class OfflineError(AcciturnError, FileNotFoundError):
    """Something must be downloaded while downloads are switched off (``ACCITURN_OFFLINE=1``)."""


class AcciturnWarning(UserWarning):
    """Base class of the library's warnings (e.g. a filter that selected no sample)."""


class EmptySelectionWarning(AcciturnWarning):
    """A filter selected no sample of a release that has samples."""
