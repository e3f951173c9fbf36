"""Click parameter types and option groups shared by calq-datagen's verbs: sizes, vectors,
camera pairs, the calibration options (the last three shared with every calq CLI through
:mod:`calq_common.cli`)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
import numpy as np

from calq_common.cli import CAMERAS, SIZE
from calq_common.cli import calibration_options as common_calibration_options
from calq_common.errors import ConfigError
from calq_datagen.formats import FORMATS, UNITS, CalibrationWarning, load_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import d_thr_vector

__all__ = [
    "CAMERAS",
    "DISTURBANCE",
    "D_THR",
    "SIZE",
    "VectorType",
    "calibration_options",
    "d_thr_text",
    "open_calibration",
    "shards_option",
]

F = TypeVar("F", bound=Callable[..., Any])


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


class DThrType(click.ParamType):
    """The threshold ``d_thr``: one positive number for every DoF (returned as a float) or six,
    ``x,y,z,alpha,beta,gamma`` (a tuple), metres and radians, as a pipeline's ``d_thr:``."""

    name = "D_THR"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> float | tuple[float, ...]:
        if isinstance(value, float | tuple):
            return value
        try:
            parts = [float(v) for v in str(value).split(",")]
            vector = d_thr_vector(parts)  # the generator's own check
        except (ValueError, ConfigError):
            self.fail(
                f"expected a positive number or 6 comma-separated positive numbers, got {value!r}",
                param,
                ctx,
            )
        if len(parts) == 1:
            return float(vector[0])
        return tuple(float(v) for v in vector)


def d_thr_text(d_thr: float | tuple[float, ...]) -> str:
    """``0.05`` or ``0.002,0.003,...``: a ``--d-thr`` value as it is written."""
    if isinstance(d_thr, tuple):
        return ",".join(f"{v:g}" for v in d_thr)
    return f"{d_thr:g}"


DISTURBANCE = VectorType(6, "x,y,z,a,b,g")
D_THR = DThrType()


def calibration_options(calib_help: str | None = None, required: bool = True) -> Callable[[F], F]:
    """:func:`calq_common.cli.calibration_options` with calq's formats and units: ``--calib``
    (parameter ``calib_path``; with ``calib_help``), ``--format --cameras --rectified-calib
    --image-size --units`` (the arguments of :func:`open_calibration`)."""
    return common_calibration_options(lambda: FORMATS, lambda: list(UNITS), calib_help, required)


def shards_option(help: str, required: bool = True) -> Callable[[F], F]:
    """``--shards`` (parameter ``shards``): the dataset a verb reads, a folder (or one shard
    file) that must exist; every calq CLI names a dataset so."""
    return click.option(
        "--shards",
        "shards",
        type=click.Path(path_type=Path, exists=True),
        required=required,
        help=help,
    )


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
