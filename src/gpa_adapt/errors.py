"""Exceptions raised for bad user input, failed writes and interrupted runs.

Every error names the file, key or value at fault and what was expected. The input errors are
``ValueError`` subclasses so that generic callers can catch them without importing gpa-adapt;
:class:`Interrupted` (a signal) is no error of the input and no ``GPAError``.
"""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "DataError", "GPAError", "Interrupted", "OutputError"]


class GPAError(ValueError):
    """Base class of every gpa-adapt input error."""


class CheckpointError(GPAError):
    """A checkpoint is missing, unreadable, unsafe, or does not fit the network."""


class DataError(GPAError):
    """A sequence, calibration, pose or trajectory file is missing or malformed."""


class ConfigError(GPAError):
    """A recipe or command-line override is invalid (unknown key, wrong type or value)."""


class OutputError(GPAError):
    """A file could not be written (no space left, a quota or file-size limit, no permission).

    Raised by :mod:`gpa_adapt.files` after it removed its temporary file: what the user had before is
    unchanged. Not bad input but the environment, so the command line exits with status 1 for it.
    """


class Interrupted(BaseException):
    """A command stopped on a signal (SIGTERM): what it wrote is complete, what it was writing is gone.

    A ``BaseException`` like ``KeyboardInterrupt``, so that ``except Exception`` does not swallow it.
    ``signum`` is the signal; a ``fit`` stopped at a step boundary also gives ``checkpoint``, the file
    ``fit --resume`` continues from, and ``step``, the global step reached.
    """

    def __init__(
        self, message: str, *, signum: int, checkpoint: str | None = None, step: int | None = None
    ) -> None:
        super().__init__(message)
        self.signum = signum
        self.checkpoint = checkpoint
        self.step = step
