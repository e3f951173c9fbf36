"""User-facing errors.

Every error a user can cause (a missing file, a malformed calibration, a bad option value, an
unwritable output) is raised as a :class:`CalqError` subclass whose message is one line naming
the thing and what was expected. :func:`calq_common.cli.run_cli` prints that line to stderr and
exits with 2. Pure: importing this module pulls in no CLI or I/O library.
"""

from __future__ import annotations


class CalqError(Exception):
    """Base class of the errors a user can cause; the message is one self-contained line.

    ``exit_code`` is the CLI's exit status for it: 2 (a user error) unless a subclass says
    otherwise.
    """

    exit_code = 2


class CalibrationError(CalqError, ValueError):
    """A calibration file or value is missing, malformed or physically invalid."""

    def __init__(self, message: str, path: object | None = None, key: str | None = None):
        self.path = None if path is None else str(path)
        self.key = key
        where = ""
        if self.path is not None:
            where = f"{self.path}"
            if key:
                where += f" [{key}]"
            where += ": "
        elif key:
            where = f"[{key}]: "
        super().__init__(f"{where}{message}")


class ImageError(CalqError, ValueError):
    """An image is unreadable or does not match what the calibration expects."""


class SourceError(CalqError):
    """A sequence layout (KITTI, EuRoC, folder) is incomplete or inconsistent."""


class ConfigError(CalqError, ValueError):
    """A pipeline or training config is malformed (unknown key, bad value)."""


class ShardError(CalqError):
    """A shard or dataset folder is missing, corrupt or of another schema version."""


class DamagedDataError(ShardError):
    """A file calq wrote no longer holds what it wrote (checksum, HDF5 metadata): exit 1, like
    ``verify`` finding a bad shard."""

    exit_code = 1


class LockError(CalqError):
    """An output folder is in use by another calq process."""


class CheckpointError(CalqError):
    """A file given as a CalQNet checkpoint is not one, or does not fit the data."""
