"""The synthetic source: the KITTI source over the embedded synthetic sequence (rendered first
when missing; see :mod:`calq_datagen.synthetic`)."""

from __future__ import annotations

from pathlib import Path

from calq_common.progress import Progress
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.synthetic.sequence import CAMERAS, DATE, DRIVE, MARKER, ensure_synthetic


def synthetic_source(
    root: str | Path,
    frames: int = 100,
    seed: int = 0,
    image_size: tuple[int, int] | None = None,
    calibration: str | Path | StereoCalibration | None = None,
    workers: int = 1,
    progress: Progress | None = None,
):
    """The KITTI source over the synthetic sequence in ``root``, rendered first if needed.

    ``calibration`` may be a calibration file (any supported format) or a StereoCalibration.
    """
    from calq_datagen.formats import load_calibration
    from calq_datagen.sources.kitti import KittiSource

    calib = calibration
    if calib is not None and not isinstance(calib, StereoCalibration):
        calib = load_calibration(calib)
    ensure_synthetic(root, frames, seed, calib, image_size, workers, progress)
    return KittiSource(root, drives=[DRIVE], cameras=CAMERAS)


def rendered_synthetic_source(root: str | Path):
    """The KITTI source over the synthetic sequence already rendered under ``root``, read as
    it is (whatever its frame count), or None when ``root`` holds none. For the verbs that only
    read a source: :func:`synthetic_source` renders again when the rendered sequence differs
    from its recipe (100 frames unless told), which would rewrite the user's folder."""
    from calq_datagen.sources.kitti import KittiSource

    if not (Path(root) / DATE / DRIVE / MARKER).is_file():
        return None
    return KittiSource(root, drives=[DRIVE], cameras=CAMERAS)
