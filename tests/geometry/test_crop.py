"""The pair validity crop: exact against brute force, never an invalid pixel, fast."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calq_common.errors import CalibrationError, ImageError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import (
    Crop,
    aspect_width,
    crop_and_resize,
    largest_common_rect,
    largest_valid_rectangle,
    resize_interpolation,
)
from calq_datagen.geometry.disturbance import apply_disturbance, sample_disturbance
from calq_datagen.geometry.maps import full_validity_masks
from calq_datagen.geometry.transforms import stereo_rectify


def _brute_height(valid: np.ndarray, width_of) -> int:
    """Largest h with some h x width_of(h) window all valid, by direct slicing."""
    H, W = valid.shape
    for h in range(H, 0, -1):
        w = width_of(h)
        if w > W:
            continue
        for y in range(H - h + 1):
            rows = valid[y : y + h]
            for x in range(W - w + 1):
                if rows[:, x : x + w].all():
                    return h
    return 0


def _check_against_brute_force(masks: list[np.ndarray], aspect: float) -> None:
    valid = np.logical_and.reduce([m != 0 for m in masks])
    exact = _brute_height(valid, lambda h: aspect_width(h, aspect))
    loose = _brute_height(valid, lambda h: max(1, int(np.floor(h * aspect))))
    if exact == 0:
        with pytest.raises(CalibrationError):
            largest_valid_rectangle(masks, aspect)
        return
    c = largest_valid_rectangle(masks, aspect)
    assert valid[c.y : c.y + c.h, c.x : c.x + c.w].all(), "an invalid pixel inside the crop"
    assert c.w == aspect_width(c.h, aspect)
    assert c.h == exact
    assert loose - 1 <= c.h <= loose  # within 1 px of the optimum of the exact aspect ratio


def _rectification_mask(rng: np.random.Generator, size: tuple[int, int]) -> list[np.ndarray]:
    """Both validity masks of a small distorted rig rectified with a random disturbance."""
    w, h = size
    f = 0.9 * w
    K = np.array(
        [[f, 0, w / 2 + rng.uniform(-2, 2)], [0, f, h / 2 + rng.uniform(-2, 2)], [0, 0, 1]]
    )
    D = np.array([rng.uniform(-0.4, 0.1), rng.uniform(0.0, 0.2), 0.0, 0.0, 0.0])
    calib = StereoCalibration(K, D, K, D, np.eye(3), np.array([-0.5, 0.0, 0.0]), (w, h))
    calib = apply_disturbance(calib, sample_disturbance(rng, 0.05))
    rect = stereo_rectify(calib, alpha=float(rng.uniform(0.0, 1.0)))
    return list(full_validity_masks(calib, rect))


def _blob(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A random convex polygon, sometimes with a second one or a hole (uint8, 1 = valid)."""
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(1, 3)):
        pts = np.column_stack([rng.uniform(-0.2, 1.2, 8) * w, rng.uniform(-0.2, 1.2, 8) * h])
        hull = cv2.convexHull(pts.astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    if rng.random() < 0.5:
        mask[rng.integers(0, h), rng.integers(0, w)] = 0
    return mask


def test_smoke_full_mask_gives_the_whole_image():
    c = largest_valid_rectangle(np.ones((48, 130), bool))
    assert c == Crop(0, 0, 130, 48) and isinstance(c, tuple)
    assert c.slices() == (slice(0, 48), slice(0, 130))


def test_one_invalid_corner_pixel_is_excluded():
    m = np.ones((40, 100), bool)
    m[0, 0] = False
    c = largest_valid_rectangle(m)
    assert not (c.x == 0 and c.y == 0)
    assert c.h == 39 and c.w == round(39 * 100 / 40)


def test_intersection_of_masks_and_the_pair_helper():
    a = np.ones((30, 80), bool)
    b = np.ones((30, 80), bool)
    a[:, :10] = False
    b[:, 70:] = False
    c = largest_common_rect(a, b, (80, 30))
    assert c.x >= 10 and c.x + c.w <= 70
    assert c == largest_valid_rectangle([a, b], aspect=80 / 30)


def test_empty_or_too_thin_masks_raise():
    with pytest.raises(CalibrationError):
        largest_valid_rectangle(np.zeros((20, 50), bool))
    thin = np.zeros((20, 50), bool)
    thin[:, 10] = True  # one column: no 1-px-high rectangle of width round(2.5) = 2 fits
    with pytest.raises(CalibrationError):
        largest_valid_rectangle(thin)


def test_equal_to_brute_force_on_rectification_masks():
    rng = np.random.default_rng(1)
    for _ in range(12):
        size = (int(rng.integers(40, 64)), int(rng.integers(16, 28)))
        masks = _rectification_mask(rng, size)
        _check_against_brute_force(masks, size[0] / size[1])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    w=st.integers(8, 40),
    h=st.integers(6, 24),
    aspect=st.sampled_from([None, 1.0, 2.72, 0.5]),
)
def test_equal_to_brute_force_on_random_blobs(seed, w, h, aspect):
    rng = np.random.default_rng(seed)
    masks = [_blob(rng, (w, h)) for _ in range(int(rng.integers(1, 3)))]
    _check_against_brute_force(masks, w / h if aspect is None else aspect)


def test_position_is_central_among_the_feasible_corners():
    m = np.zeros((20, 100), bool)
    m[5:15, :] = True  # a band: the best 10-high rectangle can slide along x
    c = largest_valid_rectangle(m, aspect=2.0)
    assert (c.y, c.h, c.w) == (5, 10, 20)
    assert c.x == 40  # feasible x in [0, 80]: the middle


def test_time_at_kitti_size():
    rng = np.random.default_rng(3)
    K = np.array([[960.0, 0, 696], [0, 957.0, 224], [0, 0, 1]])
    D = np.array([-0.37, 0.2, 0.001, 0.0005, -0.07])
    calib = StereoCalibration(K, D, K, D, np.eye(3), np.array([-0.54, 0, 0]), (1392, 512))
    calib = apply_disturbance(calib, sample_disturbance(rng, 0.05))
    masks = list(full_validity_masks(calib, stereo_rectify(calib, alpha=0.5)))
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        c = largest_valid_rectangle(masks)
        times.append(time.perf_counter() - t0)
    valid = masks[0] & masks[1]
    assert valid[c.y : c.y + c.h, c.x : c.x + c.w].all()
    assert 0.5 * 512 < c.h < 512
    ms = 1e3 * float(np.median(times))
    print(f"largest_valid_rectangle at 1392x512 (alpha 0.5 masks): {ms:.2f} ms")
    assert ms < 40.0  # a few ms on an idle core; generous for a shared machine


def test_crop_and_resize_shapes_and_interpolation():
    img = np.arange(40 * 100 * 3, dtype=np.uint8).reshape(40, 100, 3)
    c = Crop(10, 5, 50, 20)
    same = crop_and_resize(img, c, (50, 20))
    np.testing.assert_array_equal(same, img[5:25, 10:60])
    assert same.flags.c_contiguous
    assert crop_and_resize(img, c, (25, 10)).shape == (10, 25, 3)
    assert crop_and_resize(img, c, (100, 40)).shape == (40, 100, 3)
    gray = np.zeros((40, 100), np.uint8)
    assert crop_and_resize(gray, c, (25, 10)).shape == (10, 25)
    assert resize_interpolation((50, 20), (25, 10)) == cv2.INTER_AREA
    assert resize_interpolation((50, 20), (100, 40)) == cv2.INTER_LINEAR
    # area averaging when shrinking: a one-pixel checkerboard becomes flat grey
    board = ((np.indices((20, 50)).sum(axis=0) % 2) * 200).astype(np.uint8)
    small = crop_and_resize(board, Crop(0, 0, 50, 20), (25, 10))
    assert np.all(small == 100)


def test_crop_outside_the_image_is_an_error():
    with pytest.raises(ImageError, match="crop"):
        crop_and_resize(np.zeros((10, 10), np.uint8), Crop(5, 5, 10, 10), (4, 4))
