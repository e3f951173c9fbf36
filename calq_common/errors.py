"""User-facing errors and the one place that turns them into a CLI exit.

Every error a user can cause (a missing file, a malformed calibration, a bad option value, an
unwritable output) is raised as a :class:`CalqError` subclass whose message is one line naming
the thing and what was expected. :func:`run_cli` prints that line to stderr and exits with 2.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # click is imported by run_cli alone: the libraries raise these errors
    import click  # without loading a CLI framework


class CalqError(Exception):
    """Base class of the errors a user can cause; the message is one self-contained line."""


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


class CheckpointError(CalqError):
    """A file given as a CalQNet checkpoint is not one, or does not fit the data."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_cli(group: click.Group, args: list[str] | None = None) -> None:
    """Run a click group so that user errors print one line on stderr and exit with code 2."""
    import click

    prog = group.name or "calq"
    try:
        rv = group.main(args=args, prog_name=prog, standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo(f"{prog}: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        ctx = getattr(exc, "ctx", None)
        where = f"{ctx.command_path}: " if ctx is not None else f"{prog}: "
        click.echo(f"{where}error: {_one_line(exc.format_message())}", err=True)
        sys.exit(2)
    except CalqError as exc:
        click.echo(f"{prog}: error: {_one_line(str(exc))}", err=True)
        sys.exit(2)
    except OSError as exc:  # missing or unwritable paths that escaped a more specific check
        name = exc.filename if exc.filename is not None else ""
        click.echo(f"{prog}: error: {exc.strerror or exc}: {name}".rstrip(": "), err=True)
        sys.exit(2)
    sys.exit(rv if isinstance(rv, int) else 0)


def cli_entry(group: click.Group) -> Callable[[], None]:
    """A console-script entry point for ``group``."""

    def main() -> None:
        run_cli(group)

    return main
