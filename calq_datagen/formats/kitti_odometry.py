"""KITTI odometry ``calib.txt``: the rectified rig of a KITTI odometry sequence.

Two layouts of the same numbers (row-major 3x4 rectified projection matrices)::

    P0: fx 0 cx 0 0 fy cy 0 0 0 1 0        the official one (sequences/NN/calib.txt):
    P1: fx 0 cx fx*Tx 0 fy cy 0 0 0 1 0     P0 .. P3 (gray left, gray right, colour left,
    P2: ...                                 colour right) and Tr (velodyne -> camera 0)
    P3: ...
    Tr: ...

    fx 0 cx 0 0 fy cy 0 0 0 1 0            a variant without labels (for example the excerpts
    fx 0 cx fx*Tx 0 fy cy 0 0 0 1 0         in shared/data/kitti_odometry): two or more rows of
                                            12 numbers, the left and the right camera

The images are already rectified, so the stored calibration is the rectified rig: ``K = P0[:,
:3]``, no distortion, ``R = I``, ``T = (P1[0, 3] / fx, 0, 0)`` metres (negative: the right
camera sits at ``+B`` along x). The file holds no image size: it is given, or read from the
first image of ``image_0/`` (``image_l/``) beside the file.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import read_text
from calq_datagen.geometry.calibration import StereoCalibration

FILE_NAME = "calib.txt"
IMAGE_FOLDERS = (("image_0", "image_1"), ("image_l", "image_r"), ("image_2", "image_3"))
_LABEL = re.compile(r"^\s*(P[0-3]|Tr)\s*:(.*)$")
_CAMERAS = {("0", "1"): ("P0", "P1"), ("2", "3"): ("P2", "P3")}


def _numbers(text: str, path: Path, key: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], np.float64)
    except ValueError as exc:
        raise CalibrationError("expected 12 numbers on the line", path, key) from exc
    if values.shape != (12,) or not np.all(np.isfinite(values)):
        raise CalibrationError(f"expected 12 finite numbers, got {len(values)}", path, key)
    return values.reshape(3, 4)


def parse_projections(text: str, path: Path) -> dict[str, np.ndarray]:
    """``{"P0": (3, 4), "P1": ...}`` of either layout (module docstring)."""
    lines = [line for line in text.splitlines() if line.strip()]
    labelled = [_LABEL.match(line) for line in lines]
    if lines and all(m is not None for m in labelled):
        out = {m.group(1): _numbers(m.group(2), path, m.group(1)) for m in labelled if m}
    elif lines and not any(labelled):
        out = {f"P{i}": _numbers(line, path, f"row {i + 1}") for i, line in enumerate(lines[:4])}
    else:
        raise CalibrationError(
            "expected rows 'P0: ...' to 'P3:' (and 'Tr:'), or unlabelled rows of 12 numbers",
            path,
        )
    if "P0" not in out or "P1" not in out:
        raise CalibrationError("expected at least the left and right projections P0, P1", path)
    return out


def looks_like_kitti_odometry(text: str) -> bool:
    """Whether a file's text is a KITTI odometry ``calib.txt`` of either layout."""
    lines = [line for line in text.splitlines() if line.strip()]
    if not 2 <= len(lines) <= 8:
        return False
    if all(_LABEL.match(line) for line in lines):
        return any(line.lstrip().startswith("P1") for line in lines)
    try:
        return all(len([float(v) for v in line.split()]) == 12 for line in lines)
    except ValueError:
        return False


def image_size_beside(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of the first image of the sequence folder holding ``path``."""
    for left, _ in IMAGE_FOLDERS:
        folder = path.parent / left
        if folder.is_dir():
            for image in sorted(folder.iterdir()):
                img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
                if img is not None:
                    return int(img.shape[1]), int(img.shape[0])
    return None


def read_kitti_odometry(
    path: str | Path,
    image_size: tuple[int, int] | None = None,
    cameras: tuple[str, str] | None = None,
) -> StereoCalibration:
    """The rectified rig of a KITTI odometry ``calib.txt`` (module docstring).

    Args:
        path: the file, or the sequence folder holding it.
        image_size: ``(width, height)``; default: read from the images beside the file.
        cameras: ``("0", "1")`` (gray, default) or ``("2", "3")`` (colour, official layout).
    """
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    text = read_text(path, "a KITTI odometry calib.txt")
    P = parse_projections(text, path)
    left_key, right_key = _CAMERAS.get(tuple(cameras or ("0", "1")), (None, None))  # type: ignore[arg-type]
    if left_key is None or right_key not in P or left_key not in P:
        raise CalibrationError("expected cameras 0,1 or 2,3 (present in the file)", path, "cameras")
    P_left, P_right = P[left_key], P[right_key]
    K = P_left[:, :3]
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError("expected positive focal lengths", path, left_key)
    baseline = (P_right[0, 3] - P_left[0, 3]) / K[0, 0]
    if not baseline < 0:
        raise CalibrationError(
            f"expected the right camera at +B along x (P1[0, 3] < P0[0, 3]), got {baseline:.4g} m",
            path,
            right_key,
        )
    size = image_size or image_size_beside(path)
    if size is None:
        raise CalibrationError(
            "no image size: pass --image-size WxH, or keep the sequence's image_0/ (image_l/) "
            "beside the file",
            path,
        )
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=P_right[:, :3],
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([baseline, 0.0, 0.0]),
        image_size=(int(size[0]), int(size[1])),
        distortion_model="radtan",
        source=f"{path} (KITTI odometry, cameras {left_key}/{right_key}, rectified)",
    )
