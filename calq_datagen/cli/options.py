"""Click parameter types and option groups shared by the verbs: sizes, vectors, camera pairs,
the calibration options."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
import numpy as np

from calq_datagen.formats import FORMATS, UNITS, CalibrationWarning, load_calibration
from calq_datagen.geometry.calibration import StereoCalibration

F = TypeVar("F", bound=Callable[..., Any])


class SizeType(click.ParamType):
    """``WxH`` in pixels, e.g. ``696x256``; returns ``(width, height)``."""

    name = "WxH"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[int, int]:
        if isinstance(value, tuple):
            return value
        try:
            w, h = (int(v) for v in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        if w <= 0 or h <= 0:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        return (w, h)


class VectorType(click.ParamType):
    """Comma-separated floats of a fixed length (``n``), e.g. a 6-DoF disturbance."""

    def __init__(self, n: int, what: str) -> None:
        self.n = n
        self.name = what

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> np.ndarray:
        if isinstance(value, np.ndarray):
            return value
        try:
            parts = [float(v) for v in str(value).split(",")]
        except ValueError:
            parts = []
        if len(parts) != self.n or not np.all(np.isfinite(parts)):
            self.fail(f"expected {self.n} comma-separated numbers, got {value!r}", param, ctx)
        return np.asarray(parts, dtype=np.float64)


class CameraPairType(click.ParamType):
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


SIZE = SizeType()
DISTURBANCE = VectorType(6, "x,y,z,a,b,g")
CAMERAS = CameraPairType()


def calibration_options(calib_help: str | None = None) -> Callable[[F], F]:
    """Decorator adding ``--format --cameras --rectified --image-size --units`` (the arguments
    of :func:`open_calibration`), and ``--calib`` (parameter ``calib_path``) with
    ``calib_help``."""

    def decorate(f: F) -> F:
        f = click.option(
            "--units",
            type=click.Choice(list(UNITS)),
            default="m",
            show_default=True,
            help="Length unit of the file's translations (OpenCV: the board's square size).",
        )(f)
        f = click.option(
            "--image-size",
            type=SIZE,
            default=None,
            help="Image size WxH for calibration files that do not record it (OpenCV).",
        )(f)
        f = click.option(
            "--rectified", is_flag=True, help="KITTI: the calibration of rectified images."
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
            type=click.Choice(["auto", *FORMATS]),
            default="auto",
            show_default=True,
            help="Calibration format; auto detects it from the folder, file name or content.",
        )(f)
        if calib_help is not None:
            f = click.option(
                "--calib",
                "calib_path",
                required=True,
                type=click.Path(path_type=Path),
                help=calib_help,
            )(f)
        return f

    return decorate


def open_calibration(
    path: Path | tuple[Path, ...],
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified: bool,
    image_size: tuple[int, int] | None,
    units: str = "m",
) -> StereoCalibration:
    """``load_calibration`` with the values of :func:`calibration_options`; its warnings
    (implausible baseline, inconsistent chain) are printed as one line each on stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        calib = load_calibration(
            path,
            format=fmt,
            cameras=cameras,
            rectified=rectified,
            image_size=image_size,
            units=units,
        )
    for w in caught:
        if issubclass(w.category, CalibrationWarning):
            click.echo(f"warning: {' '.join(str(w.message).split())}", err=True)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return calib
