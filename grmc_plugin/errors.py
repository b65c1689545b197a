"""Exceptions with messages meant for users: each names the file or argument and the problem."""

from __future__ import annotations

__all__ = ["GrmcError", "DataFormatError", "ConfigError", "EncoderLoadError", "CheckpointError"]


class GrmcError(ValueError):
    """Base class; a ``ValueError`` so generic handlers still catch it."""


class DataFormatError(GrmcError):
    """A data file or folder is missing, truncated or laid out differently than expected."""


class ConfigError(GrmcError):
    """A YAML config or command-line argument is unknown or impossible."""


class EncoderLoadError(GrmcError):
    """An exported encoder cannot be read or does not fit the requested model."""


class CheckpointError(GrmcError):
    """A checkpoint is unreadable, unsafe, or belongs to another run or architecture."""
