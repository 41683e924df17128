"""Exceptions raised for bad user input.

Every error names the file, key or value at fault and what was expected. All of them are
``ValueError`` subclasses so that generic callers can catch them without importing gpa-adapt.
"""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "DataError", "GPAError"]


class GPAError(ValueError):
    """Base class of every gpa-adapt input error."""


class CheckpointError(GPAError):
    """A checkpoint is missing, unreadable, unsafe, or does not fit the network."""


class DataError(GPAError):
    """A sequence, calibration, pose or trajectory file is missing or malformed."""


class ConfigError(GPAError):
    """A recipe or command-line override is invalid (unknown key, wrong type or value)."""
