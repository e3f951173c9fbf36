"""Disturbances: the threshold vector, sampling, and the convention of applying them."""

from __future__ import annotations

import numpy as np
import pytest

from calq_common.errors import CalqError, ConfigError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import (
    DOF_NAMES,
    apply_disturbance,
    as_disturbance,
    d_thr_vector,
    rotation_xyz,
    sample_disturbance,
    unit_disturbance,
)


def _calib() -> StereoCalibration:
    theta = 0.02
    R = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]])
    return StereoCalibration(
        K_left=np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]]),
        D_left=np.zeros(5),
        K_right=np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]]),
        D_right=np.zeros(5),
        R_right_left=R,
        T_right_left=np.array([-0.5, 0.01, 0.002]),
        image_size=(640, 480),
    )


def _axis(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R if axis != 1 else R.T  # Ry(b) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]


def test_smoke_and_shapes():
    assert DOF_NAMES == ("x", "y", "z", "alpha", "beta", "gamma")
    assert d_thr_vector(0.05).shape == (6,)
    d = sample_disturbance(np.random.default_rng(0), 0.05)
    assert d.shape == (6,) and d.dtype == np.float64
    assert isinstance(apply_disturbance(_calib(), d), StereoCalibration)


def test_d_thr_vector_scalar_and_per_dof():
    np.testing.assert_array_equal(d_thr_vector(0.025), np.full(6, 0.025))
    v = [0.1, 0.2, 0.3, 0.01, 0.02, 0.03]
    np.testing.assert_array_equal(d_thr_vector(v), v)
    np.testing.assert_array_equal(d_thr_vector(np.array([0.05])), np.full(6, 0.05))


@pytest.mark.parametrize("bad", [0.0, -0.05, [0.05] * 5, [0.05, 0.05, 0.05, 0.05, 0.05, 0], "x"])
def test_d_thr_vector_rejects_bad_values(bad):
    with pytest.raises(ConfigError, match="d_thr"):
        d_thr_vector(bad)
    assert issubclass(ConfigError, CalqError)


def test_d_thr_vector_rejects_nan():
    with pytest.raises(ConfigError):
        d_thr_vector(float("nan"))


def test_sample_is_the_documented_draw_and_reproducible():
    thr = np.array([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    d = sample_disturbance(np.random.default_rng(7), thr, range_factor=1.5)
    expected = np.random.default_rng(7).uniform(-1, 1, 6) * 1.5 * thr
    np.testing.assert_array_equal(d, expected)
    np.testing.assert_array_equal(d, sample_disturbance(np.random.default_rng(7), thr))
    assert not np.array_equal(d, sample_disturbance(np.random.default_rng(8), thr))


def test_samples_fill_the_range_and_stay_inside():
    rng = np.random.default_rng(0)
    thr = np.array([0.05, 0.05, 0.05, 0.025, 0.025, 0.025])
    draws = np.array([sample_disturbance(rng, thr, range_factor=1.5) for _ in range(4000)])
    bound = 1.5 * thr
    assert np.all(np.abs(draws) <= bound)
    # uniform on [-b, b]: extremes near the bounds, mean near 0, std b / sqrt(3)
    assert np.all(draws.max(axis=0) > 0.98 * bound) and np.all(draws.min(axis=0) < -0.98 * bound)
    np.testing.assert_allclose(draws.mean(axis=0), 0.0, atol=0.05 * bound.max())
    np.testing.assert_allclose(draws.std(axis=0), bound / np.sqrt(3), rtol=0.05)
    # independent components
    corr = np.corrcoef(draws.T)
    assert np.abs(corr - np.eye(6)).max() < 0.06


@pytest.mark.parametrize("f", [0.0, -1.0, float("inf")])
def test_sample_rejects_bad_range_factor(f):
    with pytest.raises(ConfigError, match="range_factor"):
        sample_disturbance(np.random.default_rng(0), 0.05, range_factor=f)


def test_rotation_xyz_is_rz_ry_rx():
    a, b, g = 0.3, -0.2, 0.1
    np.testing.assert_allclose(
        rotation_xyz(a, b, g), _axis(2, g) @ _axis(1, b) @ _axis(0, a), atol=1e-15
    )
    np.testing.assert_allclose(rotation_xyz(a, 0, 0), _axis(0, a), atol=1e-15)
    # right-handed: Rx(+90 deg) takes y to z
    np.testing.assert_allclose(rotation_xyz(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    # the order matters: Rx @ Ry @ Rz differs
    assert not np.allclose(rotation_xyz(a, b, g), _axis(0, a) @ _axis(1, b) @ _axis(2, g))


def test_apply_disturbance_convention():
    calib = _calib()
    d = np.array([0.01, -0.02, 0.03, 0.004, -0.005, 0.006])
    disturbed = apply_disturbance(calib, d)
    np.testing.assert_allclose(disturbed.T_right_left, calib.T_right_left + d[:3], atol=0)
    dR = _axis(2, d[5]) @ _axis(1, d[4]) @ _axis(0, d[3])
    np.testing.assert_allclose(disturbed.R_right_left, dR @ calib.R_right_left, atol=1e-15)
    # intrinsics untouched, the original unchanged (a new frozen object)
    for name in ("K_left", "D_left", "K_right", "D_right"):
        np.testing.assert_array_equal(getattr(disturbed, name), getattr(calib, name))
    assert disturbed.image_size == calib.image_size
    np.testing.assert_array_equal(calib.T_right_left, [-0.5, 0.01, 0.002])


def test_zero_disturbance_is_the_identity_exactly():
    calib = _calib()
    same = apply_disturbance(calib, np.zeros(6))
    assert same == calib
    np.testing.assert_array_equal(same.R_right_left, calib.R_right_left)


def test_golden_numbers():
    d = np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0])
    R = apply_disturbance(_calib(), d).R_right_left
    # Rx(0.05) @ Ry(0.02) = [[cb, 0, sb], [sa sb, ca, -sa cb], [-ca sb, sa, ca cb]]
    np.testing.assert_allclose(
        R,
        [
            [0.9998000066665778, 0.0, 0.01999866669333308],
            [0.000999516747853971, 0.9987502603949663, -0.04996917377001421],
            [-0.019973673567518554, 0.04997916927067833, 0.9985505170011335],
        ],
        atol=1e-14,
    )


def test_unit_and_as_disturbance():
    np.testing.assert_array_equal(unit_disturbance(3, 0.5), [0, 0, 0, 0.5, 0, 0])
    src = np.arange(6.0)
    d = as_disturbance(src)
    src[0] = 99.0
    assert d[0] == 0.0  # a copy
    for bad in ([1, 2, 3], [0, 0, 0, 0, 0, float("nan")], "abc"):
        with pytest.raises(ConfigError, match="disturbance"):
            as_disturbance(bad)
