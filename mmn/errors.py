"""The kit's exception and warning types.

Every error raised on bad input is an :class:`MMNError` and names the offending file where there is
one, so that ``except mmn.MMNError`` catches everything the kit reports deliberately.
"""

from __future__ import annotations

import os


class MMNError(Exception):
    """Base class of every error the kit raises on purpose."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class MissingFileError(MMNError, FileNotFoundError):
    """A file or folder the kit needs does not exist."""


class DataFormatError(MMNError, ValueError):
    """A file exists but its content is wrong: truncated, bad header, NaN, unsorted timestamps..."""


class OutOfRangeError(MMNError, ValueError):
    """A query (typically a timestamp) lies outside the range the data covers."""


class ConfigError(MMNError, ValueError):
    """An unknown preset, an inconsistent option or a wrong argument."""


class CheckpointError(MMNError):
    """A checkpoint that cannot be loaded into the requested model."""


class DependencyError(MMNError, ImportError):
    """A required package or system library is missing; the message says how to install it."""


class MMNWarning(UserWarning):
    """Something was skipped on purpose (an image without keypoints, an empty submap...)."""
