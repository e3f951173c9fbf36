"""Harm labels (method section 10) with golden numbers: zero without drift, the analytic
misalignment of a pure alpha and depth error of a pure beta on a pinhole rig, the two geometry
modes agreeing for the same physical relation, and the paper-geometry labels of make_sample."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.harm import (
    HarmLabels,
    RectifiedRig,
    grid_pixels,
    harm_labels,
    harm_labels_at_depths,
)
from calq_datagen.geometry.rectify import RectificationSpec, plan_rectification
from calq_datagen.geometry.sample import (
    FrameContext,
    grid_depths,
    labels_at_threshold,
    make_sample,
    paper_rig,
    paper_threshold_rig,
)
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.synthetic.render import default_calibration

F, CX, CY, B = 700.0, 320.0, 240.0, 0.5
SIZE = (640, 480)
FULL = Crop(0, 0, 640, 480)
DISPARITIES = (8.0, 16.0, 32.0, 64.0)


def _pinhole() -> StereoCalibration:
    """An ideal rig: equal pinhole cameras, D = 0, R = I, T = (-B, 0, 0)."""
    K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=K.copy(),
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([-B, 0.0, 0.0]),
        image_size=SIZE,
    )


def _drift_rig(stored: StereoCalibration, d: np.ndarray) -> RectifiedRig:
    """Drift geometry: rectified with the stored calibration, formed by ``stored + d``."""
    rect = stereo_rectify(stored)
    true = apply_disturbance(stored, d)
    return RectifiedRig(
        rect.R1, rect.R2, rect.P1, rect.P2, true.R_right_left, true.T_right_left.reshape(3)
    )


def _paper_rig(true: StereoCalibration, d: np.ndarray) -> RectifiedRig:
    """Paper geometry: rectified with ``true + d``, formed by ``true``."""
    return paper_rig(true, stereo_rectify(apply_disturbance(true, d)))


def _grid_points(crop: Crop, disparities: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Every (grid pixel, disparity) pair: (n, 2) pixels and (n,) disparities."""
    xy = grid_pixels(crop)
    return np.repeat(xy, len(disparities), axis=0), np.tile(disparities, len(xy))


def _alpha(a: float) -> np.ndarray:
    return np.array([0, 0, 0, a, 0, 0], dtype=np.float64)


def _beta(b: float) -> np.ndarray:
    return np.array([0, 0, 0, 0, b, 0], dtype=np.float64)


@pytest.mark.parametrize("calib", [_pinhole(), default_calibration()], ids=["pinhole", "kitti"])
def test_both_labels_are_zero_without_drift(calib: StereoCalibration) -> None:
    crop = plan_rectification(calib, RectificationSpec((348, 128))).crop
    for rig in (_paper_rig(calib, np.zeros(6)), _drift_rig(calib, np.zeros(6))):
        h = harm_labels(rig, crop, DISPARITIES)
        assert h.misalignment_px == pytest.approx(0.0, abs=1e-6)
        assert h.depth_error == pytest.approx(0.0, abs=1e-9)


def _rotated_y(yn: np.ndarray, a: float) -> np.ndarray:
    """Normalised image y of a point at normalised ``(xn, yn, 1)`` after a rotation by ``a``
    about the camera's x axis: ``Rx(a) (xn, yn, 1) = (xn, yn cos a - sin a, yn sin a + cos a)``
    (a translation along x does not move it, so it holds at every depth)."""
    return (yn * np.cos(a) - np.sin(a)) / (yn * np.sin(a) + np.cos(a))


@pytest.mark.parametrize("a", [1e-3, 5e-3, 0.05])
def test_misalignment_of_a_pure_alpha_is_analytic(a: float) -> None:
    """Pinhole rig, pure alpha. Drift geometry: the stored rig rectifies with R1 = R2 = I and
    P = K, so a rectified pixel's normalised y moves as :func:`_rotated_y` with angle ``a``.
    Paper geometry: the images are those of the true rig, rectified with ``Rx(a)`` split between
    the cameras; relative to each other the rectified cameras are turned by ``-a`` about x (the
    baseline, along x, is not moved by a rotation about x), in the rectified intrinsics
    ``P1[:, :3]`` of the disturbed calibration. Either way ``dy = f (y'(yn) - yn)``; the RMS over
    the grid must match within 1 %, and to first order it is ``f a (1 + yn^2)``."""
    calib = _pinhole()
    pts, _ = _grid_points(FULL, DISPARITIES)
    yn = (pts[:, 1] - CY) / F
    dy = F * (_rotated_y(yn, a) - yn)
    drift = harm_labels(_drift_rig(calib, _alpha(a)), FULL, DISPARITIES)
    assert drift.misalignment_px == pytest.approx(np.sqrt(np.mean(dy**2)), rel=0.01)
    first_order = np.sqrt(np.mean((F * a * (1 + yn**2)) ** 2))
    assert drift.misalignment_px == pytest.approx(first_order, rel=0.01 + 2 * a)

    rig = _paper_rig(calib, _alpha(a))
    f, cy = rig.P1[1, 1], rig.P1[1, 2]
    yn_p = (pts[:, 1] - cy) / f
    dy_p = f * (_rotated_y(yn_p, -a) - yn_p)
    paper = harm_labels(rig, FULL, DISPARITIES)
    assert paper.misalignment_px == pytest.approx(np.sqrt(np.mean(dy_p**2)), rel=0.01)


@pytest.mark.parametrize("b", [1e-4, -3e-4])
def test_depth_error_of_a_pure_beta_is_f_beta_over_disp(b: float) -> None:
    """Pinhole rig, drift geometry, pure beta. ``Ry(b) X`` adds ``b (Z, 0, -X)`` to first
    order, so a point at normalised ``xn`` loses ``f b (1 + xn^2)`` pixels of disparity and its
    stereo depth ``f B / (disp - f b (1 + xn^2))`` errs by ``f |b| (1 + xn^2) / disp``: at the
    image centre and one disparity exactly ``f |b| / disp``, over the grid the median of it."""
    calib = _pinhole()
    rig = _drift_rig(calib, _beta(b))
    centre = Crop(316, 238, 8, 4)  # the grid stays within 4 px (xn < 0.006) of the centre
    for disp in (16.0, 64.0):
        h = harm_labels(rig, centre, (disp,))
        assert h.depth_error == pytest.approx(F * abs(b) / disp, rel=0.02)
    pts, disp = _grid_points(FULL, DISPARITIES)
    xn = (pts[:, 0] - CX) / F
    expected = np.median(F * abs(b) * (1 + xn**2) / disp)
    assert harm_labels(rig, FULL, DISPARITIES).depth_error == pytest.approx(expected, rel=0.02)


def _inverse(d: np.ndarray) -> np.ndarray:
    """To first order the disturbance that undoes ``d``: ``-d`` (``dR(-d) dR(d) = I + O(d^2)``,
    the translations cancel exactly)."""
    return -np.asarray(d, dtype=np.float64)


@pytest.mark.parametrize("scale", [1e-3, 3e-3])
def test_paper_and_drift_geometry_agree_to_first_order(scale: float) -> None:
    """The same physical relation between stored and true calibration, in both modes.

    A paper-geometry sample with disturbance ``d`` shows the true rig ``C`` rectified with the
    stored ``S = C + d``. A deployed rig shows the same thing when its stored calibration is
    ``C + d`` and it drifted *from that* to ``C``: drift geometry with stored ``C' = C + d`` and
    drift ``d' = -d``, the inverse relation (not ``+d``: with ``+d`` the drift moves the rig
    away from the stored calibration the other way, and the signed image motions flip). Both
    rigs then rectify with ``S``'s ``R1, R2, P1, P2``; their true extrinsics differ only by
    ``dR(-d) dR(d) - I = O(d^2)`` in rotation (the translations are ``T + t - t = T``), so the
    labels, themselves ``O(d)``, agree to first order: their difference shrinks with the square
    of ``d``.
    """
    calib = default_calibration()
    direction = np.array([0.4, -0.7, 0.5, 0.8, -0.6, 0.9])
    gaps = []
    for s in (scale, scale / 4):
        d = s * direction
        paper = _paper_rig(calib, d)
        drift = _drift_rig(apply_disturbance(calib, d), _inverse(d))
        np.testing.assert_allclose(drift.P1, paper.P1)
        crop = plan_rectification(apply_disturbance(calib, d), RectificationSpec((348, 128))).crop
        a, b = harm_labels(paper, crop), harm_labels(drift, crop)
        assert b.misalignment_px == pytest.approx(a.misalignment_px, rel=0.05)
        assert b.depth_error == pytest.approx(a.depth_error, rel=0.05)
        gaps.append(abs(b.misalignment_px - a.misalignment_px) / a.misalignment_px)
    assert gaps[1] < gaps[0] / 2  # the relative gap is O(d): it shrinks with d


def test_grid_depths_look_up_the_raw_pixel_through_the_lens() -> None:
    """An inverse depth that varies with the raw pixel, seen through KITTI's distortion and a
    disturbed rectification: grid_depths finds each grid ray's raw pixel as cv2.projectPoints
    does and converts the depth along the raw axis into the rectified frame; sky is NaN; the
    exact labels over a constant depth equal the fixed-disparity labels at its disparity."""
    calib = default_calibration()
    d = np.array([0.01, -0.02, 0.0, 0.01, 0.0, -0.005])
    plan = plan_rectification(apply_disturbance(calib, d), RectificationSpec((348, 128)))
    rect, crop = plan.rectification, plan.crop
    W, H = calib.image_size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    inv = ((1.0 + u / W + 0.5 * v / H) / 12.0).astype(np.float32)
    xy = grid_pixels(crop)
    rays = np.linalg.solve(rect.P1[:, :3], np.column_stack([xy, np.ones(len(xy))]).T)
    dirs = (rect.R1.T @ rays).T
    uv, _ = cv2.projectPoints(dirs, np.zeros(3), np.zeros(3), calib.K_left, calib.D_left)
    iu, iv = np.rint(uv.reshape(-1, 2)).astype(int).T
    expected = 1.0 / (inv[iv, iu].astype(np.float64) * dirs[:, 2])
    np.testing.assert_allclose(grid_depths(calib, rect, crop, inv), expected, rtol=1e-9)
    inv[:, : W // 2] = 0.0  # the sky on the left half: those grid points have no depth
    depths = grid_depths(calib, rect, crop, inv)
    assert np.isnan(depths[iu < W // 2]).all() and np.isfinite(depths[iu >= W // 2]).all()
    rig = paper_rig(calib, rect)
    disp = -rig.P2[0, 3] / 12.0
    exact = harm_labels_at_depths(rig, crop, np.full(len(xy), 12.0))
    fixed = harm_labels(rig, crop, (disp,))
    assert exact.misalignment_px == pytest.approx(fixed.misalignment_px, rel=1e-12)
    assert exact.depth_error == pytest.approx(fixed.depth_error, rel=1e-12)


def test_make_sample_labels_and_thresholds() -> None:
    """make_sample carries the rectification it used and, when asked, the harm labels of the
    paper rig; thresholds are the labels at d = +d_thr in every DoF, wode 1.0."""
    calib = default_calibration()
    spec = RectificationSpec((174, 64))
    W, H = calib.image_size
    left = np.zeros((H, W, 3), np.uint8)
    d = np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.005])
    plain = make_sample(left, left, calib, d, 0.05, spec)
    assert plain.harm is None and plain.harm_exact is None
    inv = np.full((H, W), 1.0 / 20.0, dtype=np.float32)
    s = make_sample(left, left, calib, d, 0.05, spec, FrameContext({}, DISPARITIES, inv))
    want = stereo_rectify(apply_disturbance(calib, d))
    for key in ("R1", "R2", "P1", "P2"):
        np.testing.assert_array_equal(getattr(s.rectification, key), getattr(want, key))
    assert s.crop == plain.crop
    assert s.harm == harm_labels(paper_rig(calib, want), s.crop, DISPARITIES)
    assert isinstance(s.harm_exact, HarmLabels) and s.harm_exact.misalignment_px > 0
    rig, crop = paper_threshold_rig(calib, 0.05, spec)
    t = labels_at_threshold(rig, crop, ("wode", "misalignment_px", "depth_error", "e_epi"))
    assert set(t) == {"wode", "misalignment_px", "depth_error"} and t["wode"] == 1.0
    h = harm_labels(_paper_rig(calib, np.full(6, 0.05)), crop)
    assert (t["misalignment_px"], t["depth_error"]) == (h.misalignment_px, h.depth_error)
    assert labels_at_threshold(rig, crop, ("wode",)) == {"wode": 1.0}
