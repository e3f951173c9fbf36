"""Reading and writing images, with errors that name the file."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from calq_common.errors import ImageError


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own stderr logging (e.g. on a corrupt PNG): calq reports errors itself."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(level)


def read_image(path: str | Path) -> np.ndarray:
    """Read an 8-bit image as ``(H, W, 3)`` RGB or ``(H, W)`` grayscale uint8.

    Raises :class:`ImageError` naming the file when it is missing or not a decodable image.
    """
    p = Path(path)
    if not p.is_file():
        raise ImageError(f"{p}: image not found")
    data = np.fromfile(p, dtype=np.uint8)
    with quiet_opencv():
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{p}: not a readable image (corrupt or unsupported format)")
    if img.dtype != np.uint8:
        raise ImageError(f"{p}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        img = np.ascontiguousarray(img[:, :, ::-1]) if img.shape[2] == 3 else img[:, :, 0]
    return img


def write_image(path: str | Path, img: np.ndarray) -> None:
    """Write ``img`` (RGB ``(H, W, 3)`` or grayscale ``(H, W)`` / ``(H, W, 1)``) as PNG or JPEG."""
    p = Path(path)
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3:
        a = a[:, :, ::-1]
    ok, buf = cv2.imencode(p.suffix or ".png", np.ascontiguousarray(a))
    if not ok:
        raise ImageError(f"{p}: could not encode image")
    buf.tofile(p)
