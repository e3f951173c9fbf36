"""calq-datagen verbs (geometry): ``wode`` and ``rectify``.

Each verb loads, calls the library and saves: :func:`calq_datagen.geometry.wode.wode_label`, and
:func:`calq_datagen.geometry.rectify.rectify_pair` with the disturbed calibration (the very path of
:func:`calq_datagen.geometry.sample.make_sample`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import click
import numpy as np

from calq_common.errors import ImageError
from calq_common.images import read_image, write_image
from calq_datagen.cli import cli
from calq_datagen.cli.options import DISTURBANCE, SIZE, calibration_options, open_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import DOF_NAMES, apply_disturbance
from calq_datagen.geometry.rectify import METHODS, RectificationSpec, rectify_pair
from calq_datagen.geometry.transforms import DEFAULT_ALPHA
from calq_datagen.geometry.wode import dof_weights, wode_label

_POSITIVE = click.FloatRange(min=0.0, min_open=True)


def _floats(a: np.ndarray) -> list[float]:
    return [float(v) for v in a]


def _dof_line(name: str, values: np.ndarray, unit: str) -> str:
    parts = " ".join(f"{n}={v:.6g}" for n, v in zip(DOF_NAMES, values, strict=True))
    return f"{name}: {parts} {unit}"


@cli.command(name="wode")
@calibration_options("Calibration file or folder (KITTI, EuRoC, Kalibr, OpenCV, calq JSON).")
@click.option("--d-thr", "d_thr", type=_POSITIVE, required=True, help="Threshold d_thr (> 0).")
@click.option(
    "--disturbance",
    type=DISTURBANCE,
    default=None,
    help="Disturbance x,y,z,alpha,beta,gamma (metres, radians).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def wode(
    calib_path: Path,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified: bool,
    image_size: tuple[int, int] | None,
    units: str,
    d_thr: float,
    disturbance: np.ndarray | None,
    as_json: bool,
) -> None:
    """WODE normalisation of a calibration, and the label of a disturbance."""
    calibration = open_calibration(calib_path, fmt, cameras, rectified, image_size, units)
    d = disturbance if disturbance is not None else np.zeros(6)
    label = wode_label(calibration, d, d_thr)
    result: dict[str, Any] = {
        "delta_thr": label.delta_thr,
        "weights_thr": _floats(label.weights_thr),
    }
    if disturbance is not None:
        result.update(delta=label.delta, wode=label.wode, weights=_floats(label.weights))
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(f"delta_thr: {label.delta_thr:.6g}")
    click.echo(_dof_line("weights_thr", label.weights_thr, "rad"))
    if disturbance is not None:
        click.echo(f"delta: {label.delta:.6g}")
        click.echo(f"wode: {label.wode:.6g}")
        click.echo(_dof_line("weights", label.weights, "rad"))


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
@click.option("--d-thr", "d_thr", type=_POSITIVE, default=None, help="Also label with d_thr.")
@click.option("--output-size", type=SIZE, default=None, help="Output WxH (default raw size).")
@click.option(
    "--alpha",
    type=click.FloatRange(0.0, 1.0),
    default=DEFAULT_ALPHA,
    show_default=True,
    help="Rectification free scaling (fisheye balance).",
)
@click.option(
    "--method", type=click.Choice(METHODS), default="fast", show_default=True, help="Remap path."
)
@click.option(
    "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output folder."
)
@click.option("--json", "as_json", is_flag=True, help="Print rectify.json's object.")
def rectify(
    calib_path: Path,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified: bool,
    image_size: tuple[int, int] | None,
    units: str,
    left_path: Path,
    right_path: Path,
    disturbance: np.ndarray | None,
    d_thr: float | None,
    output_size: tuple[int, int] | None,
    alpha: float,
    method: str,
    out_dir: Path,
    as_json: bool,
) -> None:
    """Rectify a raw pair with the (disturbed) calibration, exactly as a training sample is
    made: writes DIR/left.png, DIR/right.png and DIR/rectify.json (crop, disturbance, delta;
    wode with --d-thr)."""
    calibration = open_calibration(calib_path, fmt, cameras, rectified, image_size, units)
    left, right = (_read_for(calibration, p) for p in (left_path, right_path))
    d = disturbance if disturbance is not None else np.zeros(6)
    believed = apply_disturbance(calibration, d)
    pair = rectify_pair(left, right, believed, RectificationSpec(output_size, alpha, method))
    record: dict[str, Any] = {"crop": [int(v) for v in pair.crop], "disturbance": _floats(d)}
    if d_thr is not None:
        label = wode_label(calibration, d, d_thr)
        record.update(delta=label.delta, wode=label.wode, delta_thr=label.delta_thr, d_thr=d_thr)
    else:
        record["delta"] = float(np.sum(np.abs(dof_weights(calibration, d) * d)))
    record["output_size"] = [int(pair.left.shape[1]), int(pair.left.shape[0])]
    record["method"] = method
    _write_outputs(out_dir, pair.left, pair.right, record)
    if as_json:
        click.echo(json.dumps(record))
    else:
        x, y, w, h = pair.crop
        click.echo(f"crop: x={x} y={y} w={w} h={h}; wrote {out_dir}/left.png, right.png")
