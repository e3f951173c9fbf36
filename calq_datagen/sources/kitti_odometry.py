"""KITTI odometry sequences (already rectified) as a frame source.

Two layouts (``root`` holds sequences, or is one sequence folder)::

    root/                                   the official one
        sequences/
            00/
                image_0/000000.png ...      gray left    (image_2/: colour left)
                image_1/000000.png ...      gray right   (image_3/: colour right)
                calib.txt                   P0: .. P3:, Tr:
                times.txt                   seconds, one line per frame
        poses/00.txt                        ground truth, optional

    root/                                   the layout of shared/data/kitti_odometry
        KITTI_sequence_1/
            image_l/000000.png ...
            image_r/000000.png ...
            calib.txt                       two unlabelled rows of 12 numbers
            poses.txt                       ground truth, optional

The calibration is the rectified rig of ``calib.txt``
(:func:`calq_datagen.formats.kitti_odometry.read_kitti_odometry`); a ``calibration`` option
replaces it. Without ``times.txt`` frame ``i`` gets ``i / 10`` seconds (10 Hz).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from calq_common.errors import SourceError
from calq_datagen.formats.kitti_odometry import FILE_NAME, read_kitti_odometry
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.base import Entry, SequenceLayout, SequenceSource, select_names

FOLDERS = {"gray": ("image_0", "image_1"), "colour": ("image_2", "image_3")}
EXCERPT = ("image_l", "image_r")


def _sequence_dirs(root: Path) -> dict[str, Path]:
    """Sequence name -> its folder (one holding ``calib.txt``)."""
    if (root / FILE_NAME).is_file():
        return {root.name: root}
    base = root / "sequences" if (root / "sequences").is_dir() else root
    found = {p.name: p for p in sorted(base.iterdir()) if (p / FILE_NAME).is_file()}
    if not found:
        raise SourceError(
            f"{root}: no KITTI odometry sequence (expected sequences/NN/ or <name>/ folders "
            f"holding {FILE_NAME} and image_0/ + image_1/ or image_l/ + image_r/)"
        )
    return found


def poses_path(sequence_dir: Path) -> Path | None:
    """The ground-truth poses of a sequence folder: ``poses.txt`` beside it, or the official
    ``<root>/poses/NN.txt``; None when there are none."""
    for candidate in (
        sequence_dir / "poses.txt",
        sequence_dir.parent.parent / "poses" / f"{sequence_dir.name}.txt",
    ):
        if candidate.is_file():
            return candidate
    return None


class KittiOdometrySource(SequenceSource):
    """Frames of KITTI odometry sequences (module docstring).

    Args:
        root: the dataset root, its ``sequences/`` folder or one sequence folder.
        sequences: names or globs of the sequences to use (default: all).
        cameras: ``"gray"`` (``image_0``/``image_1``, default) or ``"colour"`` (``image_2``/
            ``image_3``); the excerpt layout has one pair.
        calibration: a calibration to use instead of each sequence's ``calib.txt``.
    """

    kind = "kitti_odometry"

    def __init__(
        self,
        root: str | Path,
        sequences: str | list[str] | None = None,
        cameras: str = "gray",
        calibration: str | Path | StereoCalibration | None = None,
    ):
        super().__init__(root)
        if cameras not in FOLDERS:
            raise SourceError(f"cameras: expected gray or colour, got {cameras!r}")
        self.sequences = sequences
        self.cameras = cameras
        self.calibration = self._calibration_override(calibration)

    def _folders(self, seq: Path) -> tuple[str, str]:
        for pair in (FOLDERS[self.cameras], EXCERPT):
            if all((seq / d).is_dir() for d in pair):
                return pair
        raise SourceError(
            f"{seq}: expected the image folders {' + '.join(FOLDERS[self.cameras])} "
            f"(or {' + '.join(EXCERPT)})"
        )

    def _layouts(self) -> list[SequenceLayout]:
        found = _sequence_dirs(self.root)
        what = "KITTI odometry sequence"
        names = select_names(list(found), self.sequences, what, "sequences", self.root)
        layouts = []
        for name in names:
            seq = found[name]
            left, right = self._folders(seq)
            cams = ("2", "3") if left == "image_2" else ("0", "1")
            calib = self.calibration or read_kitti_odometry(seq / FILE_NAME, cameras=cams)
            notes = () if (seq / "times.txt").is_file() else ("no times.txt: 10 Hz assumed",)
            layouts.append(
                SequenceLayout(name, seq / left, seq / right, calib, (left, right), notes)
            )
        return layouts

    def _timestamp(self, layout: SequenceLayout, key: object, left: Entry, index: int) -> float:
        """``times.txt``'s line of the frame number (the file stem), else ``number / 10`` s."""
        stem = Path(left.name).stem
        number = int(stem) if stem.isdigit() else index
        times = _times(layout.left_dir.parent / "times.txt")
        if times is not None and number < len(times):
            return float(times[number])
        return number / 10.0


@lru_cache(maxsize=16)
def _times(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    try:
        return np.loadtxt(path, ndmin=1)
    except ValueError as exc:
        raise SourceError(f"{path}: expected one time in seconds per line") from exc
