"""Inverse-depth PNGs: the one encoding of a raw camera's depth on disk, and where a frame's is.

A depth PNG is 16-bit grayscale, one value per raw pixel: ``round(16384 / Z)`` with ``Z`` the
depth along the optical axis in metres, clipped to 1..65535, and 0 where the depth is unknown
(the sky). The step is ``Z^2 / 16384`` metres (1 mm at 4 m, 3 m at 220 m); depths under 0.25 m
saturate. The synthetic renderer writes one per frame and camera (``depth_02/data/<stem>.png``
beside ``image_02/data/<stem>.png``); a pipeline's ``depth_folder`` holds the same encoding.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ImageError
from calq_common.images import quiet_opencv

DEPTH_SCALE = 16384.0
"""A stored value is ``round(DEPTH_SCALE / Z[m])``."""


def encode_inverse_depth(inv_depth: NDArray[np.floating]) -> NDArray[np.uint16]:
    """(H, W) ``1 / Z`` (1/m, 0 = unknown) -> (H, W) uint16 PNG values (module docstring)."""
    inv = np.asarray(inv_depth, dtype=np.float64)
    known = np.isfinite(inv) & (inv > 0)
    values = np.clip(np.rint(np.where(known, inv, 0.0) * DEPTH_SCALE), 1, 65535)
    return np.where(known, values, 0).astype(np.uint16)


def decode_inverse_depth(values: NDArray[np.generic]) -> NDArray[np.float32]:
    """(H, W) uint16 PNG values -> (H, W) float32 ``1 / Z`` in 1/m (0 = unknown)."""
    return (np.asarray(values, dtype=np.float32) / np.float32(DEPTH_SCALE)).astype(np.float32)


def quantize_inverse_depth(inv_depth: NDArray[np.floating]) -> NDArray[np.float32]:
    """``inv_depth`` through the PNG encoding, so that a depth computed on the fly and one read
    back from its PNG agree exactly."""
    return decode_inverse_depth(encode_inverse_depth(inv_depth))


def write_inverse_depth(path: str | Path, inv_depth: NDArray[np.floating]) -> None:
    """Write (H, W) ``1 / Z`` as a 16-bit PNG (parent folders must exist)."""
    p = Path(path)
    ok, buf = cv2.imencode(".png", encode_inverse_depth(inv_depth))
    if not ok:
        raise ImageError(f"{p}: could not encode the depth image")
    buf.tofile(p)


def read_inverse_depth(path: str | Path) -> NDArray[np.float32]:
    """(H, W) float32 ``1 / Z`` (1/m, 0 = unknown) from a 16-bit depth PNG.

    Raises:
        ImageError: naming the file when it is missing, unreadable or not 16-bit grayscale.
    """
    p = Path(path)
    if not p.is_file():
        raise ImageError(f"{p}: depth image not found")
    data = np.fromfile(p, dtype=np.uint8)
    with quiet_opencv():
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        what = "unreadable" if img is None else f"{img.dtype} {img.shape}"
        raise ImageError(f"{p}: expected a 16-bit grayscale depth PNG, got {what}")
    return decode_inverse_depth(img)


def depth_path_for(image_path: str | Path) -> Path:
    """The depth PNG of a KITTI-layout image: ``.../image_NN/data/X.png`` ->
    ``.../depth_NN/data/X.png`` (the stem kept, the suffix ``.png``)."""
    p = Path(image_path)
    camera_dir = p.parent.parent
    if not camera_dir.name.startswith("image_"):
        raise ImageError(f"{p}: not in an image_NN/data folder, so it has no depth file")
    depth_dir = camera_dir.with_name("depth_" + camera_dir.name[len("image_") :])
    return depth_dir / p.parent.name / (p.stem + ".png")


def read_frame_inverse_depth(image_path: str | Path) -> NDArray[np.float32]:
    """(H, W) float32 ``1 / Z`` of the camera that took ``image_path`` (its depth PNG)."""
    return read_inverse_depth(depth_path_for(image_path))
