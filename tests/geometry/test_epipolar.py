"""e_epi: SIFT row residuals of rectified pairs (synthetic ground truth and the real pairs)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT

from calq_common.errors import ImageError
from calq_datagen.geometry.epipolar import (
    MIN_MATCHES,
    EpipolarError,
    RowMatches,
    _ransac_inliers,
    epipolar_error,
    match_sift,
)

W, H = 480, 320


def _texture(seed: int = 0, w: int = W, h: int = H) -> np.ndarray:
    """A (h, w) uint8 scene SIFT likes: smoothed noise plus random filled discs."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(60):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, centre, int(rng.integers(3, 12)), int(rng.integers(0, 256)), -1)
    return img


def _warp(img: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``img`` warped by the affine ``A`` (2, 3): a pixel at ``p`` moves to ``A @ [p, 1]``."""
    return cv2.warpAffine(img, A, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)


def test_smoke_and_shapes():
    left = _texture()
    right = _warp(left, np.array([[1.0, 0, -12.0], [0, 1.0, 0]]))  # pure disparity of 12 px
    m = match_sift(left, right)
    assert isinstance(m, RowMatches)
    assert m.left.shape == m.right.shape == (len(m), 2)
    assert m.dy.shape == (len(m),)
    e = epipolar_error(left, right)
    assert isinstance(e, EpipolarError)
    assert e.matches == len(m) > 100
    assert e.e_epi < 0.1  # rows agree: a perfect rectification


@pytest.mark.parametrize("shift_px", [0.0, 1.5, 4.0])
def test_row_shift_is_measured(shift_px: float):
    left = _texture(1)
    right = _warp(left, np.array([[1.0, 0, -20.0], [0, 1.0, -shift_px]]))
    e = epipolar_error(left, right)
    # Every right point sits shift_px rows above its left point: dy = +shift_px for all.
    assert e.e_epi == pytest.approx(shift_px, abs=0.08)
    assert e.median_abs_dy == pytest.approx(shift_px, abs=0.08)


def test_rotation_residuals_follow_the_transform():
    left = _texture(2)
    theta = math.radians(1.5)
    centre = (W / 2, H / 2)
    A = cv2.getRotationMatrix2D(centre, math.degrees(theta), 1.0)
    right = _warp(left, A)
    m = match_sift(left, right)
    assert len(m) > 100
    expected = m.left @ A[:, :2].T + A[:, 2]
    # The matches are the transform's correspondences (sub-pixel), not false pairs.
    assert np.percentile(np.linalg.norm(m.right - expected, axis=1), 95) < 0.5
    e = epipolar_error(left, right)
    expected_dy = m.left[:, 1] - expected[:, 1]
    assert e.e_epi == pytest.approx(float(np.sqrt(np.mean(expected_dy**2))), rel=0.03)
    assert e.e_epi > 2.0


def test_rgb_and_gray_agree():
    gray = _texture(3)
    rgb = np.repeat(gray[:, :, None], 3, axis=2)
    right = _warp(gray, np.array([[1.0, 0, -8.0], [0, 1.0, -2.0]]))
    a = epipolar_error(gray, right)
    b = epipolar_error(rgb, np.repeat(right[:, :, None], 3, axis=2))
    assert a == b


def test_deterministic():
    left = _texture(4)
    right = _warp(left, np.array([[1.0, 0, -8.0], [0, 1.0, -1.0]]))
    assert epipolar_error(left, right) == epipolar_error(left, right)


@pytest.mark.parametrize("which", ["both", "left", "right"])
def test_blank_images_give_nan_with_count(which: str):
    textured = _texture(5)
    blank = np.full((H, W), 128, np.uint8)
    left = blank if which in ("both", "left") else textured
    right = blank if which in ("both", "right") else textured
    e = epipolar_error(left, right)
    assert math.isnan(e.e_epi) and math.isnan(e.median_abs_dy)
    assert e.matches == 0
    assert len(match_sift(left, right)) == 0


def test_too_few_matches_reports_the_count():
    # Three distinct isolated shapes: a handful of keypoints, fewer than the eight a value needs.
    img = np.zeros((H, W), np.uint8)
    cv2.circle(img, (80, 90), 6, 255, -1)
    cv2.rectangle(img, (220, 180), (250, 196), 180, -1)
    cv2.ellipse(img, (400, 120), (14, 6), 30, 0, 360, 120, -1)
    right = _warp(img, np.array([[1.0, 0, -10.0], [0, 1.0, 0]]))
    m = match_sift(img, right)
    e = epipolar_error(img, right)
    assert 0 < e.matches == len(m) < MIN_MATCHES
    assert math.isnan(e.e_epi)
    # With a lower bar the same matches give a value (and the rows agree).
    e1 = epipolar_error(img, right, min_matches=1)
    assert e1.matches == e.matches and e1.e_epi < 0.2


def test_min_matches_above_the_count_gives_nan():
    left = _texture(6)
    right = _warp(left, np.array([[1.0, 0, -8.0], [0, 1.0, 0]]))
    e = epipolar_error(left, right, min_matches=100_000)
    assert math.isnan(e.e_epi) and e.matches == len(match_sift(left, right)) > 0


def test_ransac_removes_gross_outliers():
    rng = np.random.default_rng(0)
    n, n_bad = 200, 20
    X = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-2, 2, n), rng.uniform(5, 40, n)])
    f, cx, cy, baseline = 700.0, 320.0, 240.0, 0.5

    def project(P: np.ndarray) -> np.ndarray:
        return np.column_stack([f * P[:, 0] / P[:, 2] + cx, f * P[:, 1] / P[:, 2] + cy])

    # A slightly non-rectified but consistent geometry: right camera tilted by 0.01 rad.
    R = cv2.Rodrigues(np.array([0.01, 0.0, 0.0]))[0]
    pl = project(X)
    pr = project(X @ R.T + np.array([-baseline, 0.0, 0.0]))
    pr[:n_bad] += rng.uniform(20, 60, (n_bad, 2)) * rng.choice([-1, 1], (n_bad, 2))
    kl, kr = _ransac_inliers(pl, pr, 1.0)
    kept = {tuple(p) for p in kl}
    assert not any(tuple(p) in kept for p in pl[:n_bad])
    assert len(kl) >= n - n_bad - 5 and len(kl) == len(kr)
    # The tilt's row offsets (about f * 0.01 = 7 px) survive: RANSAC does not assume rectification.
    dy = kl[:, 1] - kr[:, 1]
    assert np.median(np.abs(dy)) > 5.0


def test_bad_inputs_raise():
    left = _texture(7)
    with pytest.raises(ImageError, match="left image"):
        epipolar_error(left.astype(np.float32), left)
    with pytest.raises(ImageError, match="right image"):
        epipolar_error(left, np.zeros((H, W, 4), np.uint8))
    with pytest.raises(ValueError, match="ratio"):
        match_sift(left, left, ratio=1.5)
    with pytest.raises(ValueError, match="min_matches"):
        epipolar_error(left, left, min_matches=0)


# -- real pairs, rectified with their true calibration ---------------------------------------


def _rectified(calib_path, left_path, right_path, output_size=None):
    from calq_common.images import read_image
    from calq_datagen.formats import load_calibration
    from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair

    calib = load_calibration(calib_path)
    pair = rectify_pair(
        read_image(left_path), read_image(right_path), calib, RectificationSpec(output_size)
    )
    return pair.left, pair.right


def test_kitti_true_calibration_is_sub_half_pixel(shared_data):
    frame = "0000000005.png"
    left, right = _rectified(
        KITTI_CALIB,
        KITTI_EXTRACT / "image_02" / "data" / frame,
        KITTI_EXTRACT / "image_03" / "data" / frame,
    )
    assert left.shape[:2] == (512, 1392)
    e = epipolar_error(left, right)
    assert e.e_epi <= 0.5
    assert e.median_abs_dy < 0.3
    # Golden (OpenCV 5.1 SIFT): 0.332 px RMS over 821 matches; frames 6-9 give 0.33-0.37.
    assert e.e_epi == pytest.approx(0.332, abs=0.03)
    assert e.matches == pytest.approx(821, rel=0.1)


def test_euroc_true_calibration_is_sub_half_pixel(shared_data):
    cam = EUROC_V101 / "mav0"
    ts = "1403715274312143104.png"
    left, right = _rectified(EUROC_V101, cam / "cam0" / "data" / ts, cam / "cam1" / "data" / ts)
    assert left.shape[:2] == (480, 752)
    e = epipolar_error(left, right)
    assert e.e_epi <= 0.5
    assert e.median_abs_dy < 0.3
    # Golden (OpenCV 5.1 SIFT): 0.258 px RMS over 319 matches; the other five pairs 0.24-0.39.
    assert e.e_epi == pytest.approx(0.258, abs=0.03)
    assert e.matches == pytest.approx(319, rel=0.1)
