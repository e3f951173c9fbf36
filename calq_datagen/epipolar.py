"""The classic baseline metric ``e_epi`` (method section 6): SIFT row residuals of a rectified pair.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calq_datagen.images import to_gray

DEFAULT_RATIO = 0.75
MIN_MATCHES = 8
DEFAULT_RANSAC_PX = 1.0


@dataclass(frozen=True)
class RowMatches:
    """SIFT matches between a rectified left and right image.

    Attributes:
        left, right: (N, 2) float64 keypoint positions ``(x, y)`` in pixels.
    """

    left: np.ndarray
    right: np.ndarray

    @property
    def dy(self) -> np.ndarray:
        """(N,) ``y_left - y_right`` in pixels."""
        return self.left[:, 1] - self.right[:, 1]

    def __len__(self) -> int:
        return len(self.left)


def match_sift(
    left: np.ndarray,
    right: np.ndarray,
    ratio: float = DEFAULT_RATIO,
    n_features: int = 0,
    ransac_px: float = DEFAULT_RANSAC_PX,
) -> RowMatches:
    """SIFT keypoints matched left -> right with Lowe's ratio test (and mutual consistency).

    Args:
        left, right: rectified images, (H, W) or (H, W, C) uint8.
        ratio: Lowe ratio threshold.
        n_features: cap on keypoints per image (0: no cap).
        ransac_px: inlier threshold (pixels) of a RANSAC fundamental-matrix fit that removes
            false matches; 0 disables it.
    """
    sift = cv2.SIFT_create(nfeatures=n_features)
    kl, dl = sift.detectAndCompute(to_gray(left), None)
    kr, dr = sift.detectAndCompute(to_gray(right), None)
    empty = RowMatches(np.zeros((0, 2)), np.zeros((0, 2)))
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(dl, dr, k=2)
    back = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(dr, dl, k=1) if m}
    pairs = [
        (m.queryIdx, m.trainIdx)
        for m, *rest in (k for k in knn if len(k) == 2)
        if m.distance < ratio * rest[0].distance and back.get(m.trainIdx) == m.queryIdx
    ]
    if not pairs:
        return empty
    qi, ti = np.array(pairs).T
    pl = np.array([kp.pt for kp in kl], dtype=np.float64)[qi]
    pr = np.array([kp.pt for kp in kr], dtype=np.float64)[ti]
    if ransac_px > 0 and len(pl) >= MIN_MATCHES:
        # Outliers of the two-view geometry (repeated texture) would dominate an RMS; keep the
        # matches consistent with one fundamental matrix. This does not assume rectification,
        # so row offsets caused by a wrong calibration survive and are measured.
        _, inl = cv2.findFundamentalMat(pl, pr, cv2.FM_RANSAC, ransac_px, 0.999, 2000)
        if inl is not None:
            keep = inl.ravel().astype(bool)
            pl, pr = pl[keep], pr[keep]
    return RowMatches(pl, pr)


@dataclass(frozen=True)
class EpipolarError:
    """``e_epi`` in pixels (NaN when too few matches) and the number of matches used."""

    e_epi: float
    matches: int
    median_abs_dy: float


def epipolar_error(
    left: np.ndarray,
    right: np.ndarray,
    ratio: float = DEFAULT_RATIO,
    min_matches: int = MIN_MATCHES,
) -> EpipolarError:
    """``e_epi = sqrt(mean((y_left - y_right)^2))`` over SIFT ratio-test matches, in pixels.

    Fewer than ``min_matches`` matches gives ``e_epi = NaN`` with the count, never an error.
    """
    m = match_sift(left, right, ratio=ratio)
    if len(m) < min_matches:
        return EpipolarError(float("nan"), len(m), float("nan"))
    dy = m.dy
    return EpipolarError(float(np.sqrt(np.mean(dy**2))), len(m), float(np.median(np.abs(dy))))
