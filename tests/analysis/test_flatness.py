"""The primary label's flatness on [0, L_hi] (analysis.flatness) and how stats reports it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calq_datagen.analysis.flatness import label_flatness, label_high_of
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.wode import wode_label
from calq_datagen.shards.info import DatasetInfo
from calq_datagen.synthetic.render import default_calibration


def test_counts_ratio_and_the_values_above_the_range():
    values = np.array([0.05, 0.15, 0.15, 0.25, 0.35, 0.45, 0.45, 0.45, 0.7, np.nan, np.inf])
    f = label_flatness("wode", values, 0.5, bins=5)
    assert f.counts == (1, 2, 1, 1, 3) and f.above == 2  # 0.7 and inf; NaN left out
    assert f.ratio == 3.0 and f.to_dict()["flatness"] == 3.0
    assert f.to_dict()["range"] == [0.0, 0.5]
    assert "flatness max/min 3.00; 2 above L_hi" in f.line()
    empty = label_flatness("wode", np.array([0.05]), 0.5, bins=5)
    assert empty.ratio == float("inf") and empty.to_dict()["flatness"] is None
    assert "flatness max/min undefined (4 empty bin(s))" in empty.line()
    assert "inf" not in empty.line()


def test_l_hi_is_the_stored_attribute_else_wode_at_the_box_corner():
    calib = default_calibration()
    info = DatasetInfo(
        calibration_json=calib.to_json(),
        d_thr=(0.05,) * 6,
        delta_thr=1.0,
        range_factor=1.5,
        seed=0,
        rectification=RectificationSpec(),
        pipeline="{}",
        image_shape=(128, 348, 3),
    )
    expected = wode_label(calib, np.full(6, 0.075), np.full(6, 0.05)).wode
    assert label_high_of(info) == pytest.approx(expected)
    assert label_high_of(replace(info, label_high=2.5)) == 2.5
    assert label_high_of(replace(info, labels=("depth_error",))) is None
    assert label_high_of(replace(info, calibration_json="{}")) is None
