"""calq-datagen verbs (geometry): ``wode``, ``rectify`` and ``threshold``.

Each verb loads, calls the library and saves: :func:`calq_datagen.geometry.wode.wode_label` and
the harm labels of :func:`calq_datagen.geometry.tolerance.labels_for` (method section 10; drift
geometry by default, what a deployed rig would see), :func:`calq_datagen.geometry.rectify.
rectify_pair` with the disturbed calibration (the very path of
:func:`calq_datagen.geometry.sample.make_sample`), and
:func:`calq_datagen.geometry.tolerance.tolerance_thresholds`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
import numpy as np

from calq_common.errors import ImageError
from calq_common.images import read_image, write_image
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import D_THR, DISTURBANCE, SIZE, calibration_options, open_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import DOF_NAMES, apply_disturbance
from calq_datagen.geometry.harm import DEFAULT_DISPARITIES_PX, HarmLabels
from calq_datagen.geometry.rectify import METHODS, RectificationSpec, rectify_pair
from calq_datagen.geometry.tolerance import (
    GEOMETRIES,
    LABEL_TEXT,
    DofBound,
    Tolerance,
    ToleranceThresholds,
    d_thr_yaml,
    labels_for,
    tolerance_thresholds,
)
from calq_datagen.geometry.transforms import DEFAULT_ALPHA
from calq_datagen.geometry.wode import dof_weights, wode_label

F = TypeVar("F", bound=Callable[..., Any])


class DisparitiesType(click.ParamType):
    """Comma-separated positive disparities in pixels, e.g. ``8,16,32,64``."""

    name = "PX,PX,..."

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[float, ...]:
        if isinstance(value, tuple):
            return value
        try:
            parts = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            parts = ()
        if not parts or not all(np.isfinite(v) and v > 0 for v in parts):
            self.fail(f"expected comma-separated positive pixel values, got {value!r}", param, ctx)
        return parts


class PositiveType(click.ParamType):
    """A finite number > 0."""

    name = "float"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = float("nan")
        if not (np.isfinite(v) and v > 0):
            self.fail(f"expected a positive number, got {value!r}", param, ctx)
        return v


DISPARITIES = DisparitiesType()
POSITIVE_NUMBER = PositiveType()
_DISPARITIES_TEXT = ",".join(f"{v:g}" for v in DEFAULT_DISPARITIES_PX)


def harm_options(default_geometry: str = "drift") -> Callable[[F], F]:
    """Decorator adding ``--geometry`` and ``--disparities`` (the harm labels' settings)."""

    def decorate(f: F) -> F:
        f = click.option(
            "--disparities",
            "disparities",
            type=DISPARITIES,
            default=_DISPARITIES_TEXT,
            show_default=True,
            help="Disparities (full-size rectified px) of the harm labels' scene points.",
        )(f)
        return click.option(
            "--geometry",
            type=click.Choice(GEOMETRIES),
            default=default_geometry,
            show_default=True,
            help="Harm labels' geometry: drift (rectified with the stored calibration, the right "
            "camera moved by d: what a deployed rig sees) or paper (rectified with C + d).",
        )(f)

    return decorate


def harm_lines(labels: HarmLabels, geometry: str) -> list[str]:
    """The two harm labels with their units, e.g. ``vertical misalignment: 1.4 px (drift
    geometry)``."""
    where = f"({geometry} geometry)"
    return [
        f"vertical misalignment: {labels.misalignment_px:.3g} px {where}",
        f"depth error: {100.0 * labels.depth_error:.3g} % {where}",
    ]


def _finite(v: float) -> float | None:
    """``v``, or None (JSON null) where it is not finite (an infinite depth error: no positive
    disparity left)."""
    return float(v) if np.isfinite(v) else None


def harm_record(labels: HarmLabels, geometry: str) -> dict[str, Any]:
    """The JSON fields of the harm labels (``depth_error`` a fraction: 0.02 = 2 %; null where
    infinite)."""
    return {
        "misalignment_px": _finite(labels.misalignment_px),
        "depth_error": _finite(labels.depth_error),
        "geometry": geometry,
    }


def _threshold(d_thr: float | tuple[float, ...]) -> float | np.ndarray:
    """A ``--d-thr`` value as :func:`wode_label` takes it: a number, or the (6,) vector."""
    return np.asarray(d_thr, dtype=np.float64) if isinstance(d_thr, tuple) else d_thr


def _floats(a: np.ndarray) -> list[float]:
    return [float(v) for v in a]


def _dof_line(name: str, values: np.ndarray, unit: str) -> str:
    parts = " ".join(f"{n}={v:.6g}" for n, v in zip(DOF_NAMES, values, strict=True))
    return f"{name}: {parts} {unit}"


@cli.command(name="wode")
@calibration_options("Calibration file or folder (KITTI, EuRoC, Kalibr, OpenCV, calq JSON).")
@click.option(
    "--d-thr",
    "d_thr",
    type=D_THR,
    required=True,
    help="Threshold d_thr: one number or x,y,z,alpha,beta,gamma (metres, radians; > 0).",
)
@click.option(
    "--disturbance",
    type=DISTURBANCE,
    default=None,
    help="Disturbance x,y,z,alpha,beta,gamma (metres, radians).",
)
@harm_options()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def wode(
    calib_path: Path,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    d_thr: float | tuple[float, ...],
    disturbance: np.ndarray | None,
    geometry: str,
    disparities: tuple[float, ...],
    as_json: bool,
) -> None:
    """WODE normalisation of a calibration, and the labels of a disturbance: WODE and the harm
    labels (vertical misalignment in px, depth error in %; --geometry, default drift)."""
    calibration = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    d = disturbance if disturbance is not None else np.zeros(6)
    label = wode_label(calibration, d, _threshold(d_thr))
    result: dict[str, Any] = {
        "delta_thr": label.delta_thr,
        "weights_thr": _floats(label.weights_thr),
    }
    harm = None
    if disturbance is not None:
        result.update(delta=label.delta, wode=label.wode, weights=_floats(label.weights))
        harm = labels_for(calibration, d, geometry, disparities_px=disparities)
        result.update(harm_record(harm, geometry))
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(f"delta_thr: {label.delta_thr:.6g}")
    click.echo(_dof_line("weights_thr", label.weights_thr, "rad"))
    if disturbance is not None:
        click.echo(f"delta: {label.delta:.6g}")
        click.echo(f"wode: {label.wode:.6g}")
        click.echo(_dof_line("weights", label.weights, "rad"))
    if harm is not None:
        click.echo("\n".join(harm_lines(harm, geometry)))


def _write_outputs(out: Path, left: np.ndarray, right: np.ndarray, record: dict[str, Any]) -> None:
    """Write left.png, right.png, rectify.json into ``out``: each is written under a temporary
    name first and moved into place, so that no half-written file carries a final name."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".rectify-tmp-", dir=out))
    try:
        write_image(tmp / "left.png", left)
        write_image(tmp / "right.png", right)
        (tmp / "rectify.json").write_text(json.dumps(record, indent=2) + "\n")
        for name in ("left.png", "right.png", "rectify.json"):
            os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read_for(calibration: StereoCalibration, path: Path) -> np.ndarray:
    """Read a raw image; :class:`ImageError` naming the file unless its size is the calib's."""
    img = read_image(path)
    (h, w), (W, H) = img.shape[:2], calibration.image_size
    if (w, h) != (W, H):
        raise ImageError(f"{path}: expected {W}x{H} (the calibration's image size), got {w}x{h}")
    return img


@cli.command(name="rectify")
@calibration_options("Calibration file or folder (KITTI, EuRoC, Kalibr, OpenCV, calq JSON).")
@click.option("--left", "left_path", required=True, type=click.Path(path_type=Path))
@click.option("--right", "right_path", required=True, type=click.Path(path_type=Path))
@click.option(
    "--disturbance",
    type=DISTURBANCE,
    default=None,
    help="Disturbance x,y,z,alpha,beta,gamma (metres, radians); default none.",
)
@click.option(
    "--d-thr", "d_thr", type=D_THR, default=None, help="Also label with d_thr (one or six)."
)
@click.option("--output-size", type=SIZE, default=None, help="Output WxH (default raw size).")
@click.option(
    "--alpha",
    type=click.FloatRange(0.0, 1.0),
    default=DEFAULT_ALPHA,
    show_default=True,
    help="Rectification free scaling (fisheye balance).",
)
@click.option(
    "--remap",
    "method",
    type=click.Choice(METHODS),
    default="fast",
    show_default=True,
    help="Remap path (a pipeline's method:).",
)
@click.option(
    "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output folder."
)
@harm_options()
@click.option("--json", "as_json", is_flag=True, help="Print rectify.json's object.")
def rectify(
    calib_path: Path,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    left_path: Path,
    right_path: Path,
    disturbance: np.ndarray | None,
    d_thr: float | tuple[float, ...] | None,
    output_size: tuple[int, int] | None,
    alpha: float,
    method: str,
    out_dir: Path,
    geometry: str,
    disparities: tuple[float, ...],
    as_json: bool,
) -> None:
    """Rectify a raw pair with the (disturbed) calibration, exactly as a training sample is
    made: writes DIR/left.png, DIR/right.png and DIR/rectify.json (crop, disturbance, delta;
    wode with --d-thr; the harm labels of the disturbance in --geometry, default drift, in
    full-size rectified pixels)."""
    calibration = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    left, right = (_read_for(calibration, p) for p in (left_path, right_path))
    d = disturbance if disturbance is not None else np.zeros(6)
    believed = apply_disturbance(calibration, d)
    pair = rectify_pair(left, right, believed, RectificationSpec(output_size, alpha, method))
    record: dict[str, Any] = {"crop": [int(v) for v in pair.crop], "disturbance": _floats(d)}
    if d_thr is not None:
        label = wode_label(calibration, d, _threshold(d_thr))
        record.update(delta=label.delta, wode=label.wode, delta_thr=label.delta_thr, d_thr=d_thr)
    else:
        record["delta"] = float(np.sum(np.abs(dof_weights(calibration, d) * d)))
    # paper geometry: the grid over this pair's own crop (that of C + d); drift: that of C
    harm = labels_for(calibration, d, geometry, disparities_px=disparities, alpha=alpha)
    record.update(harm_record(harm, geometry))
    record["output_size"] = [int(pair.left.shape[1]), int(pair.left.shape[0])]
    record["method"] = method
    _write_outputs(out_dir, pair.left, pair.right, record)
    if as_json:
        click.echo(json.dumps(record))
    else:
        x, y, w, h = pair.crop
        click.echo(f"crop: x={x} y={y} w={w} h={h}; wrote {out_dir}/left.png, right.png")
        click.echo("\n".join(harm_lines(harm, geometry)))


# -- threshold --------------------------------------------------------------------------------


def _bound_text(b: DofBound) -> str:
    """One DoF's line of ``threshold``: where it reaches the tolerance and which label binds."""
    if b.bound is None or b.binds is None:
        return f"  {b.dof:5s}  not reached within {b.limit:g} {b.unit}"
    other = {
        "misalignment_px": f"vertical misalignment {b.labels.misalignment_px:.3g} px",
        "depth_error": f"depth error {100.0 * b.labels.depth_error:.3g} %",
    }
    binds = other.pop(b.binds)
    sign = "+" if b.sign > 0 else "-"
    return (
        f"  {b.dof:5s}  {b.bound:.4g} {b.unit} (at {sign}{b.bound:.4g}: {binds}, binds; "
        f"{next(iter(other.values()))})"
    )


def threshold_record(t: ToleranceThresholds) -> dict[str, Any]:
    """The JSON object of ``threshold``: settings, one entry per DoF, the d_thr vector."""
    dofs = {}
    for b in t.dofs:
        dofs[b.dof] = {
            "bound": b.bound,
            "sign": b.sign,
            "unit": b.unit,
            "binds": b.binds,
            "limit": b.limit,
            "misalignment_px": _finite(b.labels.misalignment_px),
            "depth_error": _finite(b.labels.depth_error),
        }
    return {
        "geometry": t.geometry,
        "max_misalignment_px": t.tolerance.max_misalignment_px,
        "max_depth_error": t.tolerance.max_depth_error,
        "crop": [int(v) for v in t.crop],
        "disparities_px": list(t.disparities_px),
        "dofs": dofs,
        "d_thr": _floats(t.d_thr),
        "yaml": d_thr_yaml(t),
    }


def threshold_text(t: ToleranceThresholds) -> list[str]:
    """The lines ``threshold`` prints: the tolerance, one line per DoF, the pipeline line."""
    limits = t.tolerance.limits()
    said = [
        f"{LABEL_TEXT[k]} {v:g} px" if k == "misalignment_px" else f"{LABEL_TEXT[k]} {100 * v:g} %"
        for k, v in limits.items()
    ]
    x, y, w, h = t.crop
    disparities = ", ".join(f"{v:g}" for v in t.disparities_px)
    return [
        f"tolerance: {', '.join(said)} ({t.geometry} geometry; grid over the stored "
        f"calibration's crop x={x} y={y} w={w} h={h}, disparities {disparities} px)",
        "each degree of freedom alone reaches it at |d|:",
        *(_bound_text(b) for b in t.dofs),
        "pipeline line (the smallest |d| per DoF):",
        d_thr_yaml(t),
    ]


@cli.command(name="threshold")
@calibration_options("Calibration file or folder (KITTI, EuRoC, Kalibr, OpenCV, calq JSON).")
@click.option(
    "--max-misalignment-px",
    type=POSITIVE_NUMBER,
    default=None,
    help="Tolerated vertical misalignment, full-size rectified pixels (> 0).",
)
@click.option(
    "--max-depth-error",
    type=POSITIVE_NUMBER,
    default=None,
    help="Tolerated relative depth error, a fraction (> 0; 0.02 = 2 %).",
)
@click.option(
    "--alpha",
    type=click.FloatRange(0.0, 1.0),
    default=DEFAULT_ALPHA,
    show_default=True,
    help="Rectification free scaling (fisheye balance).",
)
@harm_options()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def threshold(
    calib_path: Path,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    max_misalignment_px: float | None,
    max_depth_error: float | None,
    alpha: float,
    geometry: str,
    disparities: tuple[float, ...],
    as_json: bool,
) -> None:
    """Per degree of freedom, the disturbance at which it alone first reaches the tolerance
    (the harm labels, --geometry, default drift), and the d_thr vector for a pipeline."""
    if max_misalignment_px is None and max_depth_error is None:
        raise click.UsageError("expected --max-misalignment-px or --max-depth-error (or both)")
    tolerance = Tolerance(max_misalignment_px, max_depth_error)
    calibration = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    result = tolerance_thresholds(calibration, tolerance, geometry, disparities, alpha)
    if as_json:
        click.echo(json.dumps(threshold_record(result), allow_nan=False))
    else:
        click.echo("\n".join(threshold_text(result)))
