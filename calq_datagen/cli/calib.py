"""calq-datagen verbs (calib): ``calib show``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import click

from calq_datagen.cli.group import cli
from calq_datagen.cli.options import calibration_options, open_calibration
from calq_datagen.formats import list_cameras
from calq_datagen.geometry.calibration import StereoCalibration


@cli.group(name="calib")
def calib() -> None:
    """Stereo calibrations: read KITTI, EuRoC, Kalibr, OpenCV and calq JSON files."""


def _distortion(calib: StereoCalibration) -> str:
    """The distortion line: the model and counts, or none when every coefficient is zero."""
    if not (calib.D_left.any() or calib.D_right.any()):
        rectified = "rectified" in calib.source
        return "none (rectified)" if rectified else "none (all coefficients zero)"
    return f"{calib.distortion_model} ({calib.D_left.size} + {calib.D_right.size} coefficients)"


def describe(calib: StereoCalibration, cameras: Sequence[str] = ()) -> list[str]:
    """Human-readable summary lines of ``calib``: the source (pair, transform used, unit), the
    rig's ``cameras`` when given, size, model, focal lengths, baseline, angle."""
    T = calib.T_right_left
    rig = [f"cameras:          {', '.join(cameras)}"] if cameras else []
    return [
        f"source:           {calib.source}",
        *rig,
        f"image size:       {calib.width}x{calib.height} px",
        f"distortion model: {_distortion(calib)}",
        f"focal lengths:    left fx={calib.K_left[0, 0]:.3f} fy={calib.K_left[1, 1]:.3f}, "
        f"right fx={calib.K_right[0, 0]:.3f} fy={calib.K_right[1, 1]:.3f} px",
        f"baseline:         {calib.baseline_m:.4f} m",
        f"T_right_left:     [{T[0]:.4f}, {T[1]:.4f}, {T[2]:.4f}] m",
        f"rotation angle:   {calib.rotation_angle_deg:.4f} deg",
    ]


@calib.command(name="show")
@click.argument(
    "paths", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="PATH [PATH2]"
)
@calibration_options()
@click.option("--json", "as_json", is_flag=True, help="Print the whole calibration as JSON.")
def show(
    paths: tuple[Path, ...],
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    as_json: bool,
) -> None:
    """Print a stereo calibration: PATH is a file or folder; two PATHs are an OpenCV pair
    (intrinsics.yml extrinsics.yml)."""
    if len(paths) > 2:
        raise click.UsageError(f"expected one PATH or two (an OpenCV pair), got {len(paths)}")
    path = paths[0] if len(paths) == 1 else paths
    calibration = open_calibration(path, fmt, cameras, rectified_calib, image_size, units)
    if as_json:
        click.echo(calibration.to_json(indent=2))
        return
    for line in describe(calibration, list_cameras(path, fmt)):
        click.echo(line)
