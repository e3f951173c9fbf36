"""A still scene: consecutive frames that repeat one view, whose errors are not independent.

A parked rig sees the same scene frame after frame; the network's error on such frames is one
error seen again, so the sigma of their median does not shrink like ``1 / sqrt(n)``. A frame is
a **repeat** when its downsampled grey rectified left image differs from the first frame of
the current run of repeats by less than :data:`STILL_GREY_LEVELS` on average (mean absolute
difference, 0..255 grey levels). Comparing with the run's first frame, not the previous one,
lets a slow pan count again once it has moved far enough.

Measured with the rectified left images downsampled to :data:`THUMB_WIDTH` pixels wide:
EuRoC V1_01_easy's 40 consecutive frames of a parked MAV (``euroc_stream``: about 1.3 grey
levels apart at full size) differ by 0.13 to 0.97 between neighbours and by at most 1.33 from
the first; KITTI drive 0048 (driving, 10 Hz) differs by 15.6 to 23.1 between neighbours.
"""

from __future__ import annotations

import cv2
import numpy as np

STILL_GREY_LEVELS = 2.0  # mean absolute grey difference below which a frame repeats the view
THUMB_WIDTH = 64  # pixels of the downsampled image the difference is taken on


def thumbnail(image: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    """A grey image (H, W[, C]) uint8 downsampled to ``width`` (area average, the aspect
    kept; never enlarged), float32 grey levels."""
    a = np.asarray(image)
    grey = a.astype(np.float32) if a.ndim == 2 else a.astype(np.float32).mean(axis=2)
    h, w = grey.shape
    if w <= width:
        return grey
    size = (width, max(1, round(h * width / w)))
    out: np.ndarray = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    return out


def grey_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two thumbnails of one size, grey levels."""
    return float(np.mean(np.abs(a - b)))


class StillScene:
    """Tells each frame of a stream whether it shows a new view (:meth:`is_new_view`)."""

    def __init__(self, threshold: float = STILL_GREY_LEVELS, width: int = THUMB_WIDTH) -> None:
        self.threshold = float(threshold)
        self.width = int(width)
        self._anchor: np.ndarray | None = None

    def is_new_view(self, left: np.ndarray) -> bool:
        """Whether the rectified left image ``left`` is a new view: the first one, one of
        another size, or one at least :attr:`threshold` grey levels from the first frame of the
        current run of repeats (it then starts a new run)."""
        thumb = thumbnail(left, self.width)
        anchor = self._anchor
        if (
            anchor is not None
            and anchor.shape == thumb.shape
            and grey_difference(anchor, thumb) < self.threshold
        ):
            return False
        self._anchor = thumb
        return True
