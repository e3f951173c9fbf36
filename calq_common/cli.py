"""The one place that turns calq's user errors into a CLI exit: one line on stderr, code 2.

Ctrl-C in any verb is one line too (``<prog>: interrupted``) and exit code 130. What the verb
leaves is its own: every file calq writes reaches its final name atomically, so nothing
half-written is left under one, and the verbs that resume (``generate``, ``fit --resume``,
``odometry``) resume from what was finished. Pool workers leave the signal to the main process
(:mod:`calq_common.workers`), so no worker prints a traceback of its own.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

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


def json_ready(value: Any) -> Any:
    """``value`` for ``--json``: numpy scalars and arrays as numbers and lists, tuples as lists,
    mapping keys as strings, NaN and infinities as None (JSON null)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if hasattr(value, "tolist"):
        return json_ready(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -- the options every CLI shares ------------------------------------------------------------

F = TypeVar("F", bound=Callable[..., Any])


class SizeType(click.ParamType):  # type: ignore[type-arg]  # generic from click 8.2
    """``WxH`` in pixels, e.g. ``696x256``; returns ``(width, height)``."""

    name = "WxH"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[int, int]:
        if isinstance(value, tuple):
            return (int(value[0]), int(value[1]))
        try:
            w, h = (int(v) for v in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        if w <= 0 or h <= 0:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        return (w, h)


class CameraPairType(click.ParamType):  # type: ignore[type-arg]
    """Two camera numbers or Kalibr names, e.g. ``02,03`` or ``cam1,cam2``; returns
    ``("02", "03")`` (numbers zero-padded) or ``("cam1", "cam2")``."""

    name = "A,B"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[str, ...]:
        if isinstance(value, tuple):
            return value
        parts = [p.strip() for p in str(value).split(",")]
        ok = all(p.isdigit() or (p.startswith("cam") and p[3:].isdigit()) for p in parts)
        if len(parts) != 2 or not ok:
            self.fail(
                f"expected two camera numbers like 02,03 or names like cam0,cam2, got {value!r}",
                param,
                ctx,
            )
        return tuple(p.zfill(2) if p.isdigit() else p for p in parts)


class LazyChoice(click.Choice):  # type: ignore[type-arg]
    """A :class:`click.Choice` whose choices are read from ``load`` when first needed, so that
    a CLI can offer a library's vocabulary without importing the library at start-up (for
    ``calq-check``: before it limits numpy's BLAS threads)."""

    def __init__(self, load: Callable[[], Sequence[str]]) -> None:
        self._load = load
        self._choices: tuple[Any, ...] | None = None
        self.case_sensitive = True

    @property
    def choices(self) -> tuple[Any, ...]:
        if self._choices is None:
            self._choices = tuple(self._load())
        return self._choices

    @choices.setter
    def choices(self, value: Sequence[Any]) -> None:
        self._choices = tuple(value)


SIZE = SizeType()
CAMERAS = CameraPairType()

CALIBRATION_PARAMS = ("calib_path", "fmt", "cameras", "rectified_calib", "image_size", "units")
"""The parameters :func:`calibration_options` adds, in the order of :func:`load_calibration`'s
arguments (``calq_datagen.formats``)."""


def calibration_options(
    formats: Callable[[], Sequence[str]],
    units: Callable[[], Sequence[str]],
    calib_help: str | None = None,
    required: bool = True,
) -> Callable[[F], F]:
    """Decorator adding the calibration options every verb that reads a calibration has:
    ``--calib`` (parameter ``calib_path``, with ``calib_help``; left out when None), ``--format``
    (``fmt``, one of ``auto`` and ``formats()``), ``--cameras``, ``--rectified-calib``,
    ``--image-size`` and ``--units`` (one of ``units()``). The vocabularies are read when first
    needed (:class:`LazyChoice`)."""

    def decorate(f: F) -> F:
        f = click.option(
            "--units",
            type=LazyChoice(units),
            default="m",
            show_default=True,
            help="Length unit of the calibration file's translations (OpenCV: the board's "
            "square size).",
        )(f)
        f = click.option(
            "--image-size",
            type=SIZE,
            default=None,
            help="Image size WxH for calibration files that do not record it (OpenCV).",
        )(f)
        f = click.option(
            "--rectified-calib",
            is_flag=True,
            help="KITTI: read the calibration of the rectified (sync) images (P_rect).",
        )(f)
        f = click.option(
            "--cameras",
            type=CAMERAS,
            default=None,
            help="Camera pair: KITTI numbers (default 02,03) or Kalibr names (default cam0,cam1).",
        )(f)
        f = click.option(
            "--format",
            "fmt",
            type=LazyChoice(lambda: ["auto", *formats()]),
            default="auto",
            show_default=True,
            help="Calibration format; auto detects it from the folder, file name or content.",
        )(f)
        if calib_help is not None:
            f = click.option(
                "--calib",
                "calib_path",
                required=required,
                type=click.Path(path_type=Path),
                help=calib_help,
            )(f)
        return f

    return decorate
