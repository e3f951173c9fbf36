"""StereoCalibration: construction, validation, exact JSON round trip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calq_common.errors import CalibrationError
from calq_datagen.geometry.calibration import StereoCalibration, rotation_angle_rad


def _calib(**kw) -> StereoCalibration:
    base = dict(
        K_left=np.array([[700.0, 0, 320], [0, 710.0, 240], [0, 0, 1]]),
        D_left=np.array([0.1, -0.2, 0.001, 0.002, 0.05]),
        K_right=np.array([[701.0, 0, 321], [0, 709.0, 239], [0, 0, 1]]),
        D_right=np.array([0.11, -0.21, 0.0, 0.001, 0.04]),
        R_right_left=np.eye(3),
        T_right_left=np.array([-0.54, 0.001, 0.002]),
        image_size=(640, 480),
    )
    base.update(kw)
    return StereoCalibration(**base)


def test_smoke_and_derived_values():
    c = _calib()
    assert c.image_size == (640, 480)
    assert c.baseline_m == pytest.approx(np.linalg.norm([-0.54, 0.001, 0.002]))
    assert c.rotation_angle_deg == 0.0
    assert c.T_right_left_4x4.shape == (4, 4)


def test_frozen_arrays_are_read_only():
    c = _calib()
    with pytest.raises(ValueError):
        c.K_left[0, 0] = 1.0
    with pytest.raises(AttributeError):
        c.image_size = (1, 1)  # type: ignore[misc]


def test_json_round_trip_is_exact():
    theta = 0.0123456789
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    c = _calib(R_right_left=R)
    d = StereoCalibration.from_json(c.to_json())
    assert d == c
    assert d.to_json() == c.to_json()
    for name in ("K_left", "D_left", "K_right", "D_right", "R_right_left", "T_right_left"):
        assert np.array_equal(getattr(c, name), getattr(d, name))


def test_small_numeric_error_in_rotation_is_repaired():
    R = np.eye(3) + 1e-6 * np.array([[0, 1, 0], [0, 0, 0], [0, 0, 0]])
    c = _calib(R_right_left=R)
    assert np.abs(c.R_right_left.T @ c.R_right_left - np.eye(3)).max() < 1e-12
    assert np.linalg.det(c.R_right_left) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        ({"R_right_left": np.diag([1.0, 1.0, 1.1])}, "R_right_left"),
        ({"R_right_left": np.diag([1.0, 1.0, -1.0])}, "R_right_left"),
        ({"T_right_left": np.zeros(3)}, "T_right_left"),
        ({"K_left": np.diag([-700.0, 700.0, 1.0])}, "K_left"),
        ({"K_right": np.ones((2, 3))}, "K_right"),
        ({"D_left": np.array([np.nan, 0, 0, 0])}, "D_left"),
        ({"distortion_model": "kannala"}, "distortion_model"),
        ({"image_size": (0, 480)}, "image_size"),
        ({"distortion_model": "equidistant"}, "D_left"),  # 5 coefficients for fisheye
    ],
)
def test_invalid_values_name_the_key(kw, key):
    with pytest.raises(CalibrationError, match=key):
        _calib(**kw)


def test_with_extrinsics_returns_a_new_object():
    c = _calib()
    d = c.with_extrinsics(np.eye(3), np.array([-0.5, 0.0, 0.0]))
    assert d is not c
    assert d.baseline_m == pytest.approx(0.5)
    assert c.baseline_m == pytest.approx(np.linalg.norm([-0.54, 0.001, 0.002]))


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"K_left": [["a", 0, 0], [0, 1, 0], [0, 0, 1]]}, "K_left"),
        ({"image_size": 5}, "image_size"),
    ],
)
def test_from_dict_rejects_malformed_values_with_a_calibration_error(patch, key):
    d = {**_calib().to_dict(), **patch}
    with pytest.raises(CalibrationError, match=key):
        StereoCalibration.from_dict(d, source="x.json")


def test_rotation_angle_is_the_rotation_vector_norm_single_and_stacked():
    rvecs = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], [0.0, 3.0, 0.0]])
    R = np.stack([cv2.Rodrigues(r)[0] for r in rvecs])
    angles = rotation_angle_rad(R)
    assert angles.shape == (4,)
    np.testing.assert_allclose(angles, np.linalg.norm(rvecs, axis=1), rtol=1e-12, atol=0)
    assert float(rotation_angle_rad(R[0])) == angles[0]  # one (3, 3) rotation: a 0-d angle
    assert rotation_angle_rad(np.eye(3)) == 0.0
