"""calq-datagen verbs (calib): ``calib show``."""

from __future__ import annotations

from pathlib import Path

import click

from calq_datagen.cli import cli
from calq_datagen.cli.options import calibration_options, open_calibration
from calq_datagen.geometry.calibration import StereoCalibration


@cli.group(name="calib")
def calib() -> None:
    """Stereo calibrations: read KITTI, EuRoC, Kalibr, OpenCV and calq JSON files."""


def describe(calib: StereoCalibration) -> list[str]:
    """Human-readable summary lines of ``calib``: size, model, focal lengths, baseline, angle."""
    T = calib.T_right_left
    return [
        f"source:           {calib.source}",
        f"image size:       {calib.width}x{calib.height} px",
        f"distortion model: {calib.distortion_model} "
        f"({calib.D_left.size} + {calib.D_right.size} coefficients)",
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
    rectified: bool,
    image_size: tuple[int, int] | None,
    as_json: bool,
) -> None:
    """Print a stereo calibration: PATH is a file or folder; two PATHs are an OpenCV pair
    (intrinsics.yml extrinsics.yml)."""
    if len(paths) > 2:
        raise click.UsageError(f"expected one PATH or two (an OpenCV pair), got {len(paths)}")
    path = paths[0] if len(paths) == 1 else paths
    calibration = open_calibration(path, fmt, cameras, rectified, image_size)
    if as_json:
        click.echo(calibration.to_json(indent=2))
        return
    for line in describe(calibration):
        click.echo(line)
