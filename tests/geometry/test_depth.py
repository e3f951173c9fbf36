"""SGBM inverse depth of the raw right camera against the synthetic renderer's exact depth."""

from __future__ import annotations

import numpy as np

from calq_datagen.geometry.depth import estimate_inverse_depth, fill_holes
from calq_datagen.run.drift import stored_depth_model
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration


def test_fill_holes_takes_the_smaller_neighbour():
    d = np.array([[np.nan, 4.0, np.nan, np.nan, 9.0, np.nan]] * 5, dtype=np.float32)
    out = fill_holes(d)
    assert np.all(np.isfinite(out)) and out[2, 2] == 4.0


def test_sgbm_depth_is_close_to_the_exact_depth_on_the_synthetic_frame():
    calib = scale_calibration(
        default_calibration(), (696, 256)
    )  # at 348x128 SGBM's half-size match is too coarse
    r = StereoRenderer(calib, 0)
    left, right = r.render_pair(10)
    exact = r.inverse_depth(10, "right")
    est = estimate_inverse_depth(left, right, stored_depth_model(calib))
    assert est.shape == exact.shape and est.dtype == np.float32
    fB = 0.54 * calib.K_right[0, 0]
    ok = exact > 1.0 / 60.0  # surfaces nearer than 60 m (farther: under 2 px of disparity)
    err_px = np.abs(est[ok] - exact[ok]) * fB  # disparity error, pixels
    assert np.median(err_px) < 1.0  # measured 0.79 px
    assert np.median(np.abs(est[ok] / exact[ok] - 1.0)) < 0.08  # measured 0.049
