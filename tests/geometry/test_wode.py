"""WODE (method section 5): the formula, its invariants and golden numbers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_CALIB

from calq_common.errors import ConfigError
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import (
    apply_disturbance,
    d_thr_vector,
    sample_disturbance,
    unit_disturbance,
)
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.geometry.wode import WodeLabel, dof_weights, wode_label, wode_threshold

pytestmark = pytest.mark.usefixtures("shared_data")


@pytest.fixture(scope="module")
def kitti() -> StereoCalibration:
    return load_calibration(KITTI_CALIB)


@pytest.fixture(scope="module", params=["kitti", "euroc", "kalibr"])
def rig(request) -> tuple[StereoCalibration, float]:
    path, d_thr = {
        "kitti": (KITTI_CALIB, 0.05),
        "euroc": (EUROC_V101, 0.025),
        "kalibr": (KALIBR_CAMCHAIN, 0.025),
    }[request.param]
    return load_calibration(path), d_thr


def _weight_by_definition(calib: StereoCalibration, i: int, di: float) -> float:
    """w_i(d_i) spelled out with full calibrations and cv2.Rodrigues, as in the method."""
    true = stereo_rectify(calib)
    dist = stereo_rectify(apply_disturbance(calib, unit_disturbance(i, di)))
    r1 = cv2.Rodrigues(np.linalg.inv(dist.R1) @ true.R1)[0]
    r2 = cv2.Rodrigues(np.linalg.inv(dist.R2) @ true.R2)[0]
    return float(np.linalg.norm(r1) + np.linalg.norm(r2))


def test_smoke_and_shapes(kitti):
    label = wode_label(kitti, np.array([0.01, 0, 0, 0, 0.01, 0]), 0.05)
    assert isinstance(label, WodeLabel)
    assert label.weights.shape == label.weights_thr.shape == (6,)
    assert isinstance(label.delta, float) and isinstance(label.wode, float)


def test_zero_disturbance_gives_exactly_zero(rig):
    calib, d_thr = rig
    label = wode_label(calib, np.zeros(6), d_thr)
    assert label.delta == 0.0 and label.wode == 0.0
    np.testing.assert_array_equal(label.weights, np.zeros(6))
    assert label.delta_thr > 0


def test_weights_follow_the_definition(kitti):
    d = np.array([0.02, -0.03, 0.04, -0.01, 0.025, -0.035])
    w = dof_weights(kitti, d)
    expected = [_weight_by_definition(kitti, i, d[i]) for i in range(6)]
    np.testing.assert_allclose(w, expected, rtol=1e-6, atol=1e-12)
    label = wode_label(kitti, d, 0.05)
    assert label.delta == pytest.approx(np.sum(np.abs(w * d)), rel=1e-12)
    assert label.wode == pytest.approx(label.delta / label.delta_thr, rel=1e-12)


def test_threshold_is_every_dof_at_plus_d_thr(rig):
    calib, d_thr = rig
    label = wode_label(calib, d_thr_vector(d_thr), d_thr)
    assert label.wode == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_array_equal(label.weights, label.weights_thr)
    delta_thr, weights_thr = wode_threshold(calib, d_thr)
    assert delta_thr == label.delta_thr
    np.testing.assert_array_equal(weights_thr, label.weights_thr)


def test_per_dof_threshold_vector(kitti):
    thr = np.array([0.1, 0.05, 0.05, 0.02, 0.02, 0.03])
    delta_thr, weights_thr = wode_threshold(kitti, thr)
    np.testing.assert_allclose(weights_thr, dof_weights(kitti, thr))
    assert delta_thr == pytest.approx(float(np.sum(np.abs(weights_thr * thr))))
    assert wode_threshold(kitti, 0.05)[0] == wode_threshold(kitti, np.full(6, 0.05))[0]
    with pytest.raises(ConfigError):
        wode_label(kitti, np.zeros(6), 0.0)


def test_single_dof_wode_grows_with_the_disturbance(rig):
    calib, d_thr = rig
    steps = np.linspace(0.0, 1.5 * d_thr, 13)
    for i in range(6):
        for sign in (1.0, -1.0):
            values = [wode_label(calib, unit_disturbance(i, sign * s), d_thr).wode for s in steps]
            assert values[0] == 0.0
            assert np.all(np.diff(values) > 0), (i, sign, values)


def test_baseline_direction_weighs_least(rig):
    calib, d_thr = rig
    _, weights_thr = wode_threshold(calib, d_thr)
    assert int(np.argmin(weights_thr)) == 0, weights_thr  # x: along the baseline
    assert weights_thr[0] < 0.5 * weights_thr[1:].min()
    # across the baseline (y, z) alike; the three rotations alike
    assert weights_thr[1] == pytest.approx(weights_thr[2], rel=0.05)
    np.testing.assert_allclose(weights_thr[3:], weights_thr[3], rtol=0.05)


def test_label_does_not_depend_on_intrinsics_or_alpha(kitti):
    d = np.array([0.01, -0.02, 0.03, -0.01, 0.02, -0.03])
    other = StereoCalibration(
        K_left=np.array([[500.0, 0, 300], [0, 500.0, 200], [0, 0, 1]]),
        D_left=np.zeros(5),
        K_right=np.array([[510.0, 0, 310], [0, 505.0, 205], [0, 0, 1]]),
        D_right=np.zeros(5),
        R_right_left=kitti.R_right_left,
        T_right_left=kitti.T_right_left,
        image_size=(640, 400),
    )
    a, b = wode_label(kitti, d, 0.05), wode_label(other, d, 0.05)
    np.testing.assert_allclose(b.weights, a.weights, atol=1e-12)
    assert b.wode == pytest.approx(a.wode, rel=1e-9)


def test_equidistant_and_radtan_agree_on_the_rotations():
    fish = load_calibration(KALIBR_CAMCHAIN)
    pin = StereoCalibration(
        fish.K_left,
        np.zeros(5),
        fish.K_right,
        np.zeros(5),
        fish.R_right_left,
        fish.T_right_left,
        fish.image_size,
    )
    d = np.array([0.01, 0.005, -0.01, 0.01, -0.02, 0.015])
    np.testing.assert_allclose(
        wode_label(fish, d, 0.025).weights, wode_label(pin, d, 0.025).weights, atol=1e-12
    )


def test_golden_kitti_02_03(kitti):
    label = wode_label(kitti, np.zeros(6), 0.05)
    np.testing.assert_allclose(
        label.weights_thr,
        [0.0043373275, 0.1869397639, 0.1874374908, 0.050010951, 0.050429781, 0.0504521032],
        rtol=1e-8,
    )
    assert label.delta_thr == pytest.approx(0.026480370873567118, rel=1e-9)
    d = np.array([0.01, -0.02, 0.03, -0.01, 0.02, -0.03])
    label = wode_label(kitti, d, 0.05)
    np.testing.assert_allclose(
        label.weights,
        [0.0008011003, 0.0750810283, 0.1126021654, 0.0100021904, 0.020171932, 0.0302711797],
        rtol=1e-7,
    )
    assert label.delta == pytest.approx(0.0062992924703514225, rel=1e-9)
    assert label.wode == pytest.approx(0.23788535668280303, rel=1e-9)


def test_sampled_labels_reach_about_two(kitti):
    # each term grows about quadratically, so with |d_i| <= 1.5 d_thr the label stays below
    # about 1.5^2 and reaches well past 1
    rng = np.random.default_rng(0)
    wodes = [wode_label(kitti, sample_disturbance(rng, 0.05), 0.05).wode for _ in range(300)]
    assert min(wodes) > 0.0
    assert 1.2 < max(wodes) < 2.3
