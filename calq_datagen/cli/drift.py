"""``calq-datagen drift``: the pairs a drifted rig would show, to watch a verdict happen.

For each raw pair of the stored calibration and one drift ``d`` of the right camera (method
sections 3 and 9): the pair rectified with the stored calibration, as the drifted rig would
deliver it (the rotation exact; the move by parallax from the pair's own SGBM depth), over the
fixed crop valid for ``d``, resized to the raw size. Written::

    OUT/left/<name>.png, OUT/right/<name>.png    the pairs
    OUT/calibration.json                          the rectified rig of those images
    OUT/drift.json                                the drift and its harm labels

so that ``calq-check estimate --calib OUT/calibration.json --rectified --pairs OUT`` (or
``check --pairs OUT``, which reads the folder's calibration.json) judges them. Every file is
written under a temporary name first; the folder is complete or absent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

import click
import numpy as np

from calq_common.errors import ConfigError, ImageError
from calq_common.images import read_image, write_image
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import DISTURBANCE, calibration_options, open_calibration
from calq_datagen.formats import write_json
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.depth import estimate_inverse_depth
from calq_datagen.geometry.drift_sample import drifted_pair


def _read(calib: StereoCalibration, path: Path) -> np.ndarray:
    img = read_image(path)
    if (img.shape[1], img.shape[0]) != calib.image_size:
        w, h = calib.image_size
        raise ImageError(
            f"{path}: expected {w}x{h} (the calibration's size), got {img.shape[1]}x{img.shape[0]}"
        )
    return img


def drift_pairs(
    calib: StereoCalibration, pairs: list[tuple[Path, Path]], d: np.ndarray, out: Path
) -> dict:
    """Write the drifted rig's view of ``pairs`` into ``out`` (module docstring); the record of
    ``drift.json``."""
    from calq_datagen.run.drift import stored_depth_model

    model = stored_depth_model(calib)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-tmp-", dir=out.parent))
    try:
        for side in ("left", "right"):
            (tmp / side).mkdir()
        rectified = None
        for left_path, right_path in pairs:
            left, right = _read(calib, left_path), _read(calib, right_path)
            inv = estimate_inverse_depth(left, right, model)
            sample, rectified = drifted_pair(calib, left, right, d, inv)
            write_image(tmp / "left" / f"{left_path.stem}.png", sample.left)
            write_image(tmp / "right" / f"{left_path.stem}.png", sample.right)
        assert rectified is not None and sample.harm is not None
        note = f"{calib.source}, rectified; the right camera drifted by {list(map(float, d))}"
        rectified = dataclasses.replace(rectified, source=note)
        write_json(tmp / "calibration.json", rectified)
        record = {
            "disturbance": [float(v) for v in d],
            "misalignment_px": sample.harm.misalignment_px,
            "depth_error": sample.harm.depth_error,
            "crop": [int(v) for v in sample.crop],
            "pairs": [str(a) for a, _ in pairs],
            "calibration": calib.source,
        }
        (tmp / "drift.json").write_text(json.dumps(record, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return record


@cli.command(name="drift")
@calibration_options("The stored calibration (any format calq reads).")
@click.option("--left", "lefts", multiple=True, type=click.Path(path_type=Path), help="Raw left.")
@click.option(
    "--right", "rights", multiple=True, type=click.Path(path_type=Path), help="Raw right."
)
@click.option(
    "--disturbance",
    type=DISTURBANCE,
    required=True,
    help="The drift x,y,z,alpha,beta,gamma of the right camera (metres, radians).",
)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder.")
@click.option("--json", "as_json", is_flag=True, help="Print drift.json's object.")
def drift(
    calib_path,
    fmt,
    cameras,
    rectified_calib,
    image_size,
    units,
    lefts,
    rights,
    disturbance,
    out,
    overwrite,
    as_json,
) -> None:
    """Write the pairs a rig whose right camera drifted would show (rectified with the stored
    calibration), their rectified calibration and the drift's labels."""
    if not lefts or len(lefts) != len(rights):
        raise ConfigError("give --left L --right R pairs, as many of each")
    if out.exists() and not overwrite:
        raise ConfigError(f"{out}: exists (pass --overwrite to replace it)")
    calib = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    record = drift_pairs(calib, list(zip(lefts, rights, strict=True)), disturbance, out)
    if as_json:
        click.echo(json.dumps(record))
        return
    click.echo(
        f"wrote {len(lefts)} drifted pairs and calibration.json to {out}: misalignment "
        f"{record['misalignment_px']:.3f} px, depth error "
        f"{100 * record['depth_error']:.2f} %"
    )
