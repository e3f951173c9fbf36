"""Row matches on a rectified pair: the measurements of the geometric estimator (method section 11).

Two matchers, each returning :class:`~calq_datagen.geometry.epipolar.RowMatches` (left and right
positions, sub-pixel) under a rows prior: a match must lie within ``band_px`` rows of its left
point and have a disparity ``x_l - x_r`` that is not negative.

- ``lk`` (the default): Shi-Tomasi corners on the left image tracked into the right image by
  pyramidal Lucas-Kanade, seeded on the same row and column, kept when the track back from the
  right lands within ``fb_px`` of where it started (forward-backward check). LK's estimate of
  the offset is itself sub-pixel: the patch is aligned by Gauss-Newton to 0.01 px.
- ``sift``: SIFT keypoints of both images matched by descriptor with Lowe's ratio test among the
  candidates the rows prior allows, then refined to sub-pixel by the same LK alignment started
  at the SIFT position (a SIFT keypoint is localised to about 0.1-0.3 px, too coarse for rows).

Which is more accurate per millisecond is measured in BENCHMARKS (``python -m bench.estimator``).
The LK window (11 px) was chosen on KITTI odometry sequence 1's undrifted frames against a
reference of its frames 0-9 (yaw p90 0.033 deg at 11 px, 0.039 at 15, 0.050 at 21, 0.069 at 31);
sequence 2 was not looked at for the choice.
Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ImageError
from calq_common.pixels import to_gray
from calq_datagen.geometry.epipolar import RowMatches

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
MATCHERS = ("lk", "sift")
DEFAULT_MATCHER = "lk"


@dataclass(frozen=True)
class MatchSettings:
    """How matches are found.

    Attributes:
        matcher: ``"lk"`` or ``"sift"``.
        band_px: the rows prior: ``|y_r - y_l| <= band_px`` (pixels of the images given).
        max_features: corners (lk) or SIFT keypoints per image at most.
        fb_px: forward-backward tolerance of the LK tracks, pixels.
        ratio: Lowe's ratio (sift).
        window_px: LK window side, pixels (odd).
        levels: LK pyramid levels above the full image.
        quality: Shi-Tomasi quality level of a corner (lk), relative to the strongest.
        min_distance_px: least distance between two corners (lk), pixels.
    """

    matcher: str = DEFAULT_MATCHER
    band_px: float = 8.0
    max_features: int = 3000
    fb_px: float = 0.3
    ratio: float = 0.8
    window_px: int = 11
    levels: int = 4
    quality: float = 0.005
    min_distance_px: int = 5

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(
                f"matcher: expected one of {', '.join(MATCHERS)}, got {self.matcher!r}"
            )
        if not (self.band_px > 0 and self.max_features > 0 and self.fb_px > 0):
            raise ValueError("band_px, max_features and fb_px: expected positive numbers")


def _gray(name: str, img: NDArray[np.generic]) -> U8:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim not in (2, 3):
        raise ImageError(
            f"{name} image: expected (H, W) or (H, W, 3) uint8, got {a.shape} {a.dtype}"
        )
    return np.ascontiguousarray(to_gray(a))


def _criteria() -> tuple[int, int, float]:
    return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.005)


def _track(
    src: U8, dst: U8, pts: F32, guess: F32, s: MatchSettings
) -> tuple[F32, NDArray[np.bool_]]:
    """LK positions in ``dst`` of ``pts`` in ``src`` started at ``guess``, and which converged."""
    win = (s.window_px, s.window_px)
    out, status, _ = cv2.calcOpticalFlowPyrLK(
        src,
        dst,
        pts.reshape(-1, 1, 2),
        guess.reshape(-1, 1, 2).copy(),
        winSize=win,
        maxLevel=s.levels,
        criteria=_criteria(),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return np.asarray(out, np.float32).reshape(-1, 2), np.asarray(status).ravel().astype(bool)


def exposure_matched(gr: U8, gl: U8) -> U8:
    """``gr`` brought to the mean and standard deviation of ``gl`` (a global gain and offset,
    rounded to uint8): LK assumes a point equally bright in both images, and two cameras of a
    rig expose on their own (EuRoC V1_01: mean grey 133 against 150;
    docs/experiments/lk_gain.md). A flat image is returned as it is."""
    sr = float(gr.std())
    if sr < 1e-6:
        return gr
    r = gr.astype(np.float32)
    out = (r - np.float32(gr.mean())) * np.float32(float(gl.std()) / sr) + np.float32(gl.mean())
    return np.asarray(np.clip(np.rint(out), 0, 255), np.uint8)


def _refined(gl: U8, gr: U8, left: F32, right: F32, s: MatchSettings) -> RowMatches:
    """Tracks ``left -> right`` from ``right``, checked back, filtered by the rows prior (the
    right image's exposure matched to the left's first: :func:`exposure_matched`).

    LK tracks each point on its own (a point's result does not depend on the others), so the
    track back is run only for the forward tracks that converged and pass the rows prior (the
    others are dropped whatever it gives): the same matches for about two thirds of the work
    when a third fail forward."""
    if len(left) == 0:
        return RowMatches(np.zeros((0, 2)), np.zeros((0, 2)))
    gr = exposure_matched(gr, gl)
    fwd, ok_f = _track(gl, gr, left, right, s)
    dy = fwd[:, 1] - left[:, 1]
    disp = left[:, 0] - fwd[:, 0]
    h, w = gr.shape
    inside = (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
    keep = ok_f & (np.abs(dy) <= s.band_px) & (disp >= 0) & inside
    i = np.flatnonzero(keep)
    if len(i):
        back, ok_b = _track(gr, gl, fwd[i], left[i], s)
        fb = np.hypot(*(back - left[i]).T)
        keep[i] = ok_b & (fb < s.fb_px)
    return RowMatches(left[keep].astype(np.float64), fwd[keep].astype(np.float64))


def _corners(gray: U8, s: MatchSettings) -> F32:
    pts = cv2.goodFeaturesToTrack(
        gray,
        maxCorners=s.max_features,
        qualityLevel=s.quality,
        minDistance=s.min_distance_px,
        blockSize=7,
    )
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return np.asarray(pts, np.float32).reshape(-1, 2)


def match_lk(left: U8, right: U8, s: MatchSettings) -> RowMatches:
    gl, gr = _gray("left", left), _gray("right", right)
    pts = _corners(gl, s)
    return _refined(gl, gr, pts, pts.copy(), s)


def _sift_candidates(gl: U8, gr: U8, s: MatchSettings) -> tuple[F32, F32]:
    """SIFT positions ``(left, right)`` that pass the ratio test among rows-prior candidates."""
    sift = cv2.SIFT.create(nfeatures=s.max_features)
    kl, dl = sift.detectAndCompute(gl, None)
    kr, dr = sift.detectAndCompute(gr, None)
    empty = np.zeros((0, 2), np.float32)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return empty, empty
    pl = np.array([k.pt for k in kl], np.float32)
    pr = np.array([k.pt for k in kr], np.float32)
    allowed = (np.abs(pl[:, None, 1] - pr[None, :, 1]) <= s.band_px) & (
        pl[:, None, 0] - pr[None, :, 0] >= 0
    )
    # the ratio test among the allowed candidates: squared L2 distances, masked
    d2 = (
        np.einsum("ij,ij->i", dl, dl)[:, None]
        + np.einsum("ij,ij->i", dr, dr)[None, :]
        - 2.0 * (dl @ dr.T)
    )
    d2 = np.where(allowed, d2, np.inf)
    if d2.shape[1] < 2:
        return empty, empty
    best2 = np.partition(d2, 1, axis=1)[:, :2]
    first = np.argmin(d2, axis=1)
    ok = np.isfinite(best2[:, 0]) & (best2[:, 0] < (s.ratio**2) * best2[:, 1])
    i = np.flatnonzero(ok)
    _, unique = np.unique(np.round(pl[i], 2), axis=0, return_index=True)  # one per location
    i = i[np.sort(unique)]
    return pl[i], pr[first[i]]


def match_sift(left: U8, right: U8, s: MatchSettings) -> RowMatches:
    gl, gr = _gray("left", left), _gray("right", right)
    pl, pr = _sift_candidates(gl, gr, s)
    return _refined(gl, gr, pl, pr, s)


WIDE_BAND_FRACTION = 0.2  # the band of the second matching, a fraction of the image height
EDGE_SHARE = 0.25  # share of the band's matches in its outer half that sends a frame wide
MIN_IN_BAND = 40  # fewer matches in the band send a frame wide (the estimator's minimum)


def match_rows_widening(
    left: U8, right: U8, settings: MatchSettings | None = None
) -> tuple[RowMatches, bool]:
    """:func:`match_rows`, matched again in a band of ``WIDE_BAND_FRACTION`` of the image height
    when the rows prior may have cut the rig's real offsets: fewer than ``MIN_IN_BAND`` matches,
    or more than ``EDGE_SHARE`` of them in the band's outer half (a rig far out of calibration:
    0.05 rad about x moves rows by 50 px at 1392x512 and leaves no match within 8 px). The wide
    matches are kept when there are at least ``MIN_IN_BAND`` and more than in the band.

    Returns:
        The matches and whether they come from the wide band.
    """
    s = settings or MatchSettings()
    found = match_rows(left, right, s)
    dy = np.abs(found.right[:, 1] - found.left[:, 1])
    near_edge = len(dy) > 0 and float(np.mean(dy > s.band_px / 2)) > EDGE_SHARE
    if len(dy) < MIN_IN_BAND or near_edge:
        band = max(s.band_px, WIDE_BAND_FRACTION * np.asarray(left).shape[0])
        wide = match_rows(left, right, dataclasses.replace(s, band_px=band))
        if len(wide) >= MIN_IN_BAND and len(wide) > len(found):
            return wide, True
    return found, False


def match_rows(left: U8, right: U8, settings: MatchSettings | None = None) -> RowMatches:
    """Sub-pixel matches of a rectified pair under the rows prior (module docstring).

    Args:
        left, right: rectified images of one size, (H, W) or (H, W, 3) uint8.
        settings: the matcher and its parameters (default :class:`MatchSettings`).

    Returns:
        The matches, possibly none (blank or textureless images); never raises for content.

    Raises:
        ImageError: an image is not 8-bit, or the two sizes differ.
    """
    s = settings or MatchSettings()
    if np.asarray(left).shape[:2] != np.asarray(right).shape[:2]:
        raise ImageError(
            f"the left image is {np.asarray(left).shape[:2]} and the right "
            f"{np.asarray(right).shape[:2]} (rows x columns): expected one size"
        )
    return match_sift(left, right, s) if s.matcher == "sift" else match_lk(left, right, s)
