"""The one place that turns calq's user errors into a CLI exit: one line on stderr, code 2.

Ctrl-C in any verb is one line too (``<prog>: interrupted``) and exit code 130. What the verb
leaves is its own: every file calq writes reaches its final name atomically, so nothing
half-written is left under one, and the verbs that resume (``generate``, ``fit --resume``,
``odometry``) resume from what was finished. Pool workers leave the signal to the main process
(:mod:`calq_common.workers`), so no worker prints a traceback of its own.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import click

from calq_common.errors import CalqError


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_cli(group: click.Group, args: list[str] | None = None) -> None:
    """Run a click group so that user errors print one line on stderr and exit with code 2."""
    prog = group.name or "calq"
    try:
        rv = group.main(args=args, prog_name=prog, standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.exceptions.Abort as exc:
        interrupted = isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt)
        click.echo(f"{prog}: {'interrupted' if interrupted else 'aborted'}", err=True)
        sys.exit(130)
    except KeyboardInterrupt:  # outside click's own handling: while a verb's context closes
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        ctx = getattr(exc, "ctx", None)
        where = f"{ctx.command_path}: " if ctx is not None else f"{prog}: "
        click.echo(f"{where}error: {_one_line(exc.format_message())}", err=True)
        sys.exit(2)
    except CalqError as exc:
        click.echo(f"{prog}: error: {_one_line(str(exc))}", err=True)
        sys.exit(exc.exit_code)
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
