"""Pure operations on image arrays (no file I/O): what geometry and odometry share."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def to_gray(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``(H, W)`` uint8 grayscale of an (H, W), (H, W, 1) or RGB (H, W, 3) uint8 image."""
    if img.ndim == 2:
        return img
    if img.shape[2] == 1:
        return img[:, :, 0]
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
