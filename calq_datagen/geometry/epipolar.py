"""The classic baseline metric ``e_epi`` (method section 6): SIFT row residuals of a rectified pair.

After rectification the epipolar lines are the image rows, so the distance of a match to its
epipolar line is its row difference ``y_left - y_right``, and
``e_epi = sqrt(mean((y_left - y_right)^2))`` in pixels of the images given. Matches come from
SIFT (OpenCV) with Lowe's ratio test and a mutual (left-right) consistency check, each point
correspondence counted once (SIFT may give several orientations at one location); false matches
(repeated texture) are then removed with a RANSAC fit of a fundamental matrix. That fit assumes
nothing about rectification, so the row offsets a wrong calibration causes survive it and are
measured. Too few matches (low texture, blank images) give ``e_epi = NaN`` with the count,
never an error.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ImageError
from calq_common.pixels import to_gray

DEFAULT_RATIO = 0.75
MIN_MATCHES = 8  # the eight-point minimum of the RANSAC fundamental-matrix fit
DEFAULT_RANSAC_PX = 1.0
_RANSAC_CONFIDENCE = 0.999
_RANSAC_ITERATIONS = 2000
_MATCH_BLOCK = 2048  # descriptor rows per distance block: 2048 x M float32 in memory at once


@dataclass(frozen=True, eq=False)
class RowMatches:
    """SIFT matches between a rectified left and right image.

    Attributes:
        left, right: (N, 2) float64 keypoint positions ``(x, y)`` in pixels; row ``k`` of
            ``left`` matches row ``k`` of ``right``.
    """

    left: NDArray[np.float64]
    right: NDArray[np.float64]

    @property
    def dy(self) -> NDArray[np.float64]:
        """(N,) ``y_left - y_right`` in pixels: the distances to the epipolar lines (rows)."""
        return self.left[:, 1] - self.right[:, 1]

    def __len__(self) -> int:
        return len(self.left)


def _empty_matches() -> RowMatches:
    return RowMatches(np.zeros((0, 2)), np.zeros((0, 2)))


def _check_image(name: str, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3)):
        raise ImageError(
            f"{name} image: expected (H, W) or (H, W, 1|3) uint8, got {a.shape} {a.dtype}"
        )
    return to_gray(a)


def _check_ratio(ratio: float) -> None:
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio: expected a number in (0, 1], got {ratio!r}")


def match_sift(
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    ratio: float = DEFAULT_RATIO,
    n_features: int = 0,
    ransac_px: float = DEFAULT_RANSAC_PX,
) -> RowMatches:
    """SIFT keypoints matched left -> right with Lowe's ratio test and a mutual check.

    Args:
        left, right: rectified images, (H, W) or (H, W, 3) RGB uint8 (sizes may differ).
        ratio: Lowe ratio threshold in (0, 1]: keep a match when its descriptor distance is
            below ``ratio`` times that of the second-best candidate.
        n_features: cap on keypoints per image (0: no cap).
        ransac_px: inlier threshold (pixels) of a RANSAC fundamental-matrix fit that removes
            false matches; 0 disables it. It runs only with at least ``MIN_MATCHES`` matches.

    Returns:
        The surviving matches (possibly none); never raises for textureless images.

    Raises:
        ImageError: an input is not an 8-bit (H, W) / (H, W, 3) image.
    """
    _check_ratio(ratio)
    gray_left = _check_image("left", left)
    gray_right = _check_image("right", right)
    sift = cv2.SIFT.create(nfeatures=int(n_features))
    kp_left, desc_left = sift.detectAndCompute(gray_left, None)
    kp_right, desc_right = sift.detectAndCompute(gray_right, None)
    if desc_left is None or desc_right is None or len(kp_left) < 2 or len(kp_right) < 2:
        return _empty_matches()
    d_left, d_right = (np.asarray(desc, dtype=np.float32) for desc in (desc_left, desc_right))
    i_left, i_right = _mutual_ratio_matches(d_left, d_right, ratio)
    if len(i_left) == 0:
        return _empty_matches()
    pts_left = np.array([kp.pt for kp in kp_left], dtype=np.float64)[i_left]
    pts_right = np.array([kp.pt for kp in kp_right], dtype=np.float64)[i_right]
    pts_left, pts_right = _unique_pairs(pts_left, pts_right)
    if ransac_px > 0 and len(pts_left) >= MIN_MATCHES:
        pts_left, pts_right = _ransac_inliers(pts_left, pts_right, ransac_px)
    return RowMatches(pts_left, pts_right)


def _mutual_ratio_matches(
    desc_left: NDArray[np.float32], desc_right: NDArray[np.float32], ratio: float
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Indices (K,), (K,) of descriptor pairs that pass Lowe's ratio test left -> right and are
    each other's nearest neighbour (brute force, L2).

    Args:
        desc_left: (N, 128) and ``desc_right``: (M, 128) SIFT descriptors, M >= 2.

    Squared distances come from one matrix product per block of rows, which serves both
    directions. OpenCV's SIFT descriptors are integers 0..255 stored as float32, so every
    product and sum stays below 2**24 and is exact: the result does not depend on the BLAS
    build or its thread count.
    """
    a = np.ascontiguousarray(desc_left, dtype=np.float32)
    b = np.ascontiguousarray(desc_right, dtype=np.float32)
    norm_b = np.einsum("ij,ij->i", b, b)
    best_right = np.empty(len(a), np.int64)
    ok = np.empty(len(a), bool)
    col_min = np.full(len(b), np.inf, np.float32)
    col_arg = np.zeros(len(b), np.int64)
    ratio2 = np.float32(ratio) ** 2
    for start in range(0, len(a), _MATCH_BLOCK):
        block = a[start : start + _MATCH_BLOCK]
        rows = np.arange(len(block))
        norm_block = np.einsum("ij,ij->i", block, block)
        # Right -> left nearest neighbours within this block, from the transposed product (a
        # row-wise argmin is far faster than a column-wise one); |b_j|^2 is added afterwards.
        d2t = b @ block.T
        d2t *= -2.0
        d2t += norm_block[None, :]
        arg = np.argmin(d2t, axis=1)
        val = d2t[np.arange(len(b)), arg] + norm_b
        better = val < col_min
        col_min[better] = val[better]
        col_arg[better] = arg[better] + start
        d2 = block @ b.T  # in place: d2 = |a|^2 + |b|^2 - 2 a.b, exact (see above)
        d2 *= -2.0
        d2 += norm_block[:, None]
        d2 += norm_b[None, :]
        first = np.argmin(d2, axis=1)  # left -> right: best and second-best distances
        d_first = d2[rows, first]
        d2[rows, first] = np.inf
        d_second = d2.min(axis=1)
        best_right[start : start + len(block)] = first
        ok[start : start + len(block)] = d_first < ratio2 * d_second
    i_left = np.flatnonzero(ok & (col_arg[best_right] == np.arange(len(a))))
    return i_left, best_right[i_left]


def _unique_pairs(
    pts_left: NDArray[np.float64], pts_right: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each point correspondence (N, 2) + (N, 2) once, in first-seen order.

    SIFT gives one keypoint per dominant orientation, so one image location can yield several
    matches with identical positions; counted once, they neither inflate the match count nor
    weigh more in the RMS, and they do not make the RANSAC fit degenerate.
    """
    key = np.round(np.hstack([pts_left, pts_right]), 3)
    _, first = np.unique(key, axis=0, return_index=True)
    keep = np.sort(first)
    return pts_left[keep], pts_right[keep]


def _ransac_inliers(
    pts_left: NDArray[np.float64], pts_right: NDArray[np.float64], ransac_px: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Matches (N, 2) consistent with one RANSAC fundamental matrix; all of them when the fit
    is degenerate (OpenCV finds no model)."""
    try:
        _, inliers = cv2.findFundamentalMat(
            pts_left,
            pts_right,
            cv2.FM_RANSAC,
            ransac_px,
            _RANSAC_CONFIDENCE,
            _RANSAC_ITERATIONS,
        )
    except cv2.error:
        inliers = None
    if inliers is None or len(inliers) != len(pts_left):
        return pts_left, pts_right
    keep = inliers.ravel().astype(bool)
    return pts_left[keep], pts_right[keep]


@dataclass(frozen=True)
class EpipolarError:
    """The baseline metric of one rectified pair.

    Attributes:
        e_epi: RMS row difference of the matches, pixels of the images given; NaN when fewer
            than ``min_matches`` matches survived.
        matches: number of matches that survived (also when ``e_epi`` is NaN).
        median_abs_dy: median ``|y_left - y_right|``, pixels (a robust companion); NaN with
            ``e_epi``.
    """

    e_epi: float
    matches: int
    median_abs_dy: float


def epipolar_error(
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    ratio: float = DEFAULT_RATIO,
    min_matches: int = MIN_MATCHES,
    n_features: int = 0,
    ransac_px: float = DEFAULT_RANSAC_PX,
) -> EpipolarError:
    """``e_epi = sqrt(mean((y_left - y_right)^2))`` over the SIFT matches of a rectified pair.

    Args:
        left, right: rectified images, (H, W) or (H, W, 3) RGB uint8.
        ratio, n_features, ransac_px: as in :func:`match_sift`.
        min_matches: fewest matches for a value (at least 1); fewer give ``e_epi = NaN`` with
            the count, never an error.
    """
    if int(min_matches) < 1:
        raise ValueError(f"min_matches: expected an integer >= 1, got {min_matches!r}")
    m = match_sift(left, right, ratio=ratio, n_features=n_features, ransac_px=ransac_px)
    if len(m) < min_matches:
        return EpipolarError(float("nan"), len(m), float("nan"))
    dy = m.dy
    return EpipolarError(float(np.sqrt(np.mean(dy**2))), len(m), float(np.median(np.abs(dy))))
