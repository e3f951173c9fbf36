"""Drift geometry (method section 9): the drift sample's left image, the fixed crop, the oracle
(a warped sample against the direct render of the drifted rig) and SIFT against the label."""

from __future__ import annotations

import numpy as np
import pytest

from calq_datagen.geometry.depth import estimate_inverse_depth
from calq_datagen.geometry.drift import drift_motion, drift_sources, range_corners, rectified_rays
from calq_datagen.geometry.drift_sample import make_drift_sample, plan_drift
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.maps import rectification_maps
from calq_datagen.geometry.rectify import RectificationSpec, plan_rectification
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.run.drift import stored_depth_model
from calq_datagen.synthetic.depthmap import quantize_inverse_depth
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

SIZE = (348, 128)
FRAME = 10
PURE_ALPHA = np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0])
MIXED = np.array([0.06, -0.05, 0.04, 0.03, -0.06, 0.05])


@pytest.fixture(scope="module")
def scene():
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, 0)
    left, right = renderer.render_pair(FRAME)
    inv = quantize_inverse_depth(renderer.inverse_depth(FRAME, "right"))
    dplan = plan_drift(calib, RectificationSpec(SIZE, 0.0, "fast"), 0.05, 1.5)
    return calib, renderer, left, right, inv, dplan


def test_left_image_is_the_undisturbed_rectification(scene):
    calib, _, left, right, inv, dplan = scene
    s = make_drift_sample(dplan, left, right, MIXED, inv)
    stored = plan_rectification(calib, RectificationSpec(SIZE, 0.0, "fast"), crop=dplan.crop)
    assert np.array_equal(s.left, stored.apply(left, right).left)
    other = make_drift_sample(dplan, left, right, -MIXED, inv)
    assert np.array_equal(other.left, s.left)  # the left image never moves with the drift
    assert s.crop == dplan.crop
    assert np.array_equal(s.rectification.P1, stereo_rectify(calib, 0.0).P1)
    # zero drift: the right image is the stored rectification's own right image
    zero = make_drift_sample(dplan, left, right, np.zeros(6), inv)
    diff = np.abs(zero.right.astype(float) - stored.apply(left, right).right)
    assert diff.mean() < 0.3
    assert zero.harm.misalignment_px < 1e-9 and zero.label.wode == 0.0


def test_fixed_crop_has_no_invalid_pixel_at_the_range_corners(scene):
    calib, _, _, _, _, dplan = scene
    rect = dplan.rectification
    c = dplan.crop
    W, H = calib.image_size
    assert c.w >= 0.5 * W and abs(c.w / c.h - W / H) < 0.05
    jj, ii = np.mgrid[c.y : c.y + c.h, c.x : c.x + c.w]
    xy = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64)
    maps_left, _ = rectification_maps(calib, rect)  # exact full-resolution maps
    ml = np.stack([m[c.slices()] for m in maps_left], -1).reshape(-1, 2)
    assert ml.min() >= 0 and ml[:, 0].max() <= W - 1 and ml[:, 1].max() <= H - 1
    rays = rectified_rays(rect.R2, rect.P2, xy)
    corners = range_corners(0.05, 1.5)
    assert len(corners) == 64
    for d in corners:
        motion = drift_motion(calib, d)
        for w in (0.0, dplan.drifts.max_inverse_depth):
            src = drift_sources(calib, motion, rays, w)
            assert np.isfinite(src).all()
            assert src.min() >= 0 and src[:, 0].max() <= W - 1 and src[:, 1].max() <= H - 1
    # and the samples themselves show no border (black) pixel
    for d in corners[::9]:
        s = make_drift_sample(dplan, *scene[2:4], d, scene[4])
        assert (s.right.max(axis=-1) > 0).mean() > 0.999


def _oracle(scene, d, inv):
    _, renderer, left, right, _, dplan = scene
    truth = dplan.plan.apply(left, renderer.drifted(d).render(FRAME, "right")).right
    s = make_drift_sample(dplan, left, right, d, inv)
    diff = np.abs(s.right.astype(float) - truth)
    undrifted = np.abs(dplan.plan.apply(left, right).right.astype(float) - truth).mean()
    return diff.mean(), (diff <= 2).mean(), undrifted


@pytest.mark.parametrize(
    ("d", "depth", "max_mad", "min_within"),
    [
        # measured at 348x128 (report): 1.80 / 0.867, 2.58 / 0.797, 2.77 / 0.780
        (PURE_ALPHA, "exact", 2.0, 0.85),
        (MIXED, "exact", 2.8, 0.78),
        (MIXED, "sgbm", 3.0, 0.76),
    ],
)
def test_warped_sample_matches_the_render_of_the_drifted_rig(scene, d, depth, max_mad, min_within):
    calib, _, left, right, inv, _ = scene
    if depth == "sgbm":
        inv = estimate_inverse_depth(left, right, stored_depth_model(calib))
    mad, within, undrifted = _oracle(scene, d, inv)
    assert mad < max_mad and within > min_within
    assert undrifted > 8 * mad  # the drift itself is what the warp reproduces


@pytest.mark.parametrize(("d", "tolerance"), [(PURE_ALPHA, 0.05), (MIXED, 0.3)])
def test_sift_vertical_offsets_match_misalignment_px(scene, d, tolerance):
    """Measured 12.11 vs 12.20 px (pure alpha: dy is a rotation, depth-free, so only matching
    noise separates them) and 11.64 vs 15.06 px (mixed): the label's points sit at disparities
    8..64 px, nearer than most of this scene, so its translation parallax is larger."""
    _, _, left, right, inv, dplan = scene
    s = make_drift_sample(dplan, left, right, d, inv)
    e = epipolar_error(s.left, s.right)
    assert e.matches >= 20
    measured = e.e_epi * s.crop.h / s.left.shape[0]  # output -> full-size rectified pixels
    label = s.harm.misalignment_px
    assert label > 5.0
    assert abs(measured - label) < tolerance * label, (measured, label)
