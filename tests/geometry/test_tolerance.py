"""Harm labels of a calibration and a disturbance in either geometry, and the disturbance at a
tolerance (``calq_datagen.geometry.tolerance``): golden properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_CALIB

from calq_common.errors import ConfigError
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance, unit_disturbance
from calq_datagen.geometry.harm import grid_pixels
from calq_datagen.geometry.rectify import plan_rectification
from calq_datagen.geometry.tolerance import (
    GEOMETRIES,
    Tolerance,
    d_thr_yaml,
    labels_for,
    own_crop,
    tolerance_thresholds,
)
from calq_datagen.geometry.transforms import stereo_rectify

F = 800.0
SIZE = (640, 480)


def _pinhole() -> StereoCalibration:
    K = np.array([[F, 0.0, 320.0], [0.0, F, 240.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=K.copy(),
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([-0.5, 0.0, 0.0]),
        image_size=SIZE,
        source="pinhole test rig",
    )


@pytest.fixture(scope="module")
def real_calibrations(shared_data) -> dict[str, StereoCalibration]:
    return {
        "kitti": load_calibration(KITTI_CALIB),
        "euroc": load_calibration(EUROC_V101, format="euroc"),
    }


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_both_labels_are_zero_without_a_disturbance(geometry):
    labels = labels_for(_pinhole(), np.zeros(6), geometry)
    assert labels.misalignment_px == pytest.approx(0.0, abs=1e-9)
    assert labels.depth_error == pytest.approx(0.0, abs=1e-12)


def test_default_crop_is_the_rectifying_calibrations_own(real_calibrations):
    calib = real_calibrations["kitti"]
    d = np.array([0.01, -0.005, 0.02, 0.003, -0.002, 0.004])
    paper_crop = plan_rectification(apply_disturbance(calib, d)).crop
    assert own_crop(calib, d, "paper") == paper_crop
    assert labels_for(calib, d, "paper") == labels_for(calib, d, "paper", crop=paper_crop)
    stored = plan_rectification(calib).crop
    assert own_crop(calib, d, "drift") == stored
    assert labels_for(calib, d, "drift") == labels_for(calib, d, "drift", crop=stored)
    assert labels_for(calib, d, "drift") != labels_for(calib, d, "paper")


def _analytic_alpha_rms(alpha: float, crop: Crop, P: np.ndarray) -> float:
    """RMS of the rows moved by a pure alpha of the right camera of the pinhole rig (drift
    geometry): the right ray is the left one rotated by Rx(alpha); the baseline along x does not
    move rows, so dy does not depend on depth."""
    xy = grid_pixels(crop)
    f, cy = P[1, 1], P[1, 2]
    v = (xy[:, 1] - cy) / f
    ca, sa = math.cos(alpha), math.sin(alpha)
    y_r = cy + f * (ca * v - sa) / (sa * v + ca)
    return float(np.sqrt(np.mean((y_r - xy[:, 1]) ** 2)))


def test_pure_alpha_bound_on_a_pinhole_rig():
    calib = _pinhole()
    t = tolerance_thresholds(calib, Tolerance(max_misalignment_px=1.0), "drift")
    alpha = t.dofs[3]
    assert alpha.binds == "misalignment_px" and alpha.unit == "rad"
    assert alpha.bound == pytest.approx(1.0 / F, rel=0.03)  # rows move by about f alpha
    P1 = stereo_rectify(calib, 0.0).P1
    assert _analytic_alpha_rms(alpha.sign * alpha.bound, t.crop, P1) == pytest.approx(1.0, rel=1e-3)
    # the same in the paper geometry, to first order
    paper = tolerance_thresholds(calib, Tolerance(max_misalignment_px=1.0), "paper")
    assert paper.dofs[3].bound == pytest.approx(alpha.bound, rel=0.02)


def _score(calib, d, geometry, crop, tol: Tolerance) -> float:
    return max(tol.ratios(labels_for(calib, d, geometry, crop=crop)).values())


@pytest.mark.parametrize("name", ["kitti", "euroc"])
@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_bound_is_where_the_label_crosses_the_tolerance(real_calibrations, name, geometry):
    calib = real_calibrations[name]
    tol = Tolerance(max_misalignment_px=1.0, max_depth_error=0.02)
    t = tolerance_thresholds(calib, tol, geometry)
    assert t.crop == plan_rectification(calib).crop and t.geometry == geometry
    for i, b in enumerate(t.dofs):
        assert b.bound is not None and b.binds in ("misalignment_px", "depth_error"), b
        d = unit_disturbance(i, b.sign * b.bound)
        at = labels_for(calib, d, geometry, crop=t.crop)
        assert at == b.labels
        limit = {"misalignment_px": 1.0, "depth_error": 0.02}[b.binds]
        assert getattr(at, b.binds) == pytest.approx(limit, rel=1e-3)
        # below the bound, in either sign, no label reaches its tolerance
        for sign in (1, -1):
            assert (
                _score(calib, unit_disturbance(i, sign * 0.999 * b.bound), geometry, t.crop, tol)
                < 1
            )
    assert np.array_equal(t.d_thr, [b.bound for b in t.dofs])


def test_geometries_agree_to_first_order(real_calibrations):
    calib = real_calibrations["kitti"]
    tol = Tolerance(max_misalignment_px=1.0, max_depth_error=0.02)
    drift = tolerance_thresholds(calib, tol, "drift")
    paper = tolerance_thresholds(calib, tol, "paper")
    np.testing.assert_allclose(drift.d_thr, paper.d_thr, rtol=0.03)
    assert [b.binds for b in drift.dofs] == [b.binds for b in paper.dofs]


def test_a_dof_that_never_reaches_the_tolerance():
    t = tolerance_thresholds(_pinhole(), Tolerance(max_misalignment_px=1e6), "drift")
    x = t.dofs[0]  # along the baseline: rows never move
    assert x.bound is None and x.binds is None and x.sign == 0
    assert x.d_thr == x.limit == 1.0
    line = d_thr_yaml(t)
    assert line.startswith("d_thr: [1, ") and "# x" in line and "not reached" in line


def test_yaml_line_rounds_down(real_calibrations):
    t = tolerance_thresholds(real_calibrations["kitti"], Tolerance(max_depth_error=0.02))
    line = d_thr_yaml(t)
    values = [float(v) for v in line.removeprefix("d_thr: [").removesuffix("]").split(",")]
    assert len(values) == 6
    for v, exact in zip(values, t.d_thr, strict=True):
        assert v <= exact and v == pytest.approx(exact, rel=1e-3)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"max_misalignment_px": 0.0}, {"max_depth_error": -0.1}, {"max_depth_error": math.nan}],
)
def test_tolerance_rejects_bad_values(kwargs):
    with pytest.raises(ConfigError):
        Tolerance(**kwargs)


def test_bad_geometry_and_disparities():
    with pytest.raises(ConfigError, match="geometry"):
        labels_for(_pinhole(), np.zeros(6), "sideways")
    with pytest.raises(ConfigError, match="disparities_px"):
        labels_for(_pinhole(), np.zeros(6), "drift", disparities_px=(8.0, 0.0))
