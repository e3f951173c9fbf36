"""make_sample: the stages in order, on a real KITTI pair."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import KITTI_CALIB, KITTI_EXTRACT

from calq_common.errors import ImageError
from calq_common.images import read_image
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.disturbance import apply_disturbance, sample_disturbance
from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair
from calq_datagen.geometry.sample import Sample, make_sample
from calq_datagen.geometry.wode import wode_label

pytestmark = pytest.mark.usefixtures("shared_data")


@pytest.fixture(scope="module")
def kitti():
    calib = load_calibration(KITTI_CALIB)
    left = read_image(KITTI_EXTRACT / "image_02" / "data" / "0000000007.png")
    right = read_image(KITTI_EXTRACT / "image_03" / "data" / "0000000007.png")
    return calib, left, right


def test_smoke_shapes_and_stages(kitti):
    calib, left, right = kitti
    d = sample_disturbance(np.random.default_rng(4), 0.05)
    s = make_sample(left, right, calib, d, 0.05, RectificationSpec((348, 128)))
    assert isinstance(s, Sample)
    assert s.left.shape == s.right.shape == (128, 348, 3) and s.left.dtype == np.uint8
    # the stages: rectify with the disturbed (believed) calibration, label with the true one
    pair = rectify_pair(left, right, apply_disturbance(calib, d), RectificationSpec((348, 128)))
    np.testing.assert_array_equal(s.left, pair.left)
    np.testing.assert_array_equal(s.right, pair.right)
    assert s.crop == pair.crop
    label = wode_label(calib, d, 0.05)
    assert s.label.wode == label.wode and s.label.delta == label.delta
    np.testing.assert_array_equal(s.label.weights, label.weights)


def test_disturbance_is_a_frozen_copy(kitti):
    calib, left, right = kitti
    d = np.array([0.01, 0.0, 0.0, 0.0, 0.01, 0.0])
    s = make_sample(left, right, calib, d, 0.05, RectificationSpec((174, 64)))
    d[0] = 5.0
    assert s.disturbance[0] == 0.01
    with pytest.raises(ValueError):
        s.disturbance[1] = 1.0


def test_methods_share_labels_and_nearly_the_images(kitti):
    calib, left, right = kitti
    d = np.array([0.03, -0.02, 0.04, 0.02, -0.03, 0.05])
    fast = make_sample(left, right, calib, d, 0.05, RectificationSpec((696, 256), method="fast"))
    ref = make_sample(
        left, right, calib, d, 0.05, RectificationSpec((696, 256), method="reference")
    )
    assert fast.label.wode == ref.label.wode
    np.testing.assert_array_equal(fast.label.weights, ref.label.weights)
    assert np.abs(np.subtract(fast.crop, ref.crop)).max() <= 2
    assert np.abs(fast.left.astype(float) - ref.left).mean() <= 2.0


def test_disturbance_changes_the_images_not_the_true_calibration(kitti):
    calib, left, right = kitti
    a = make_sample(left, right, calib, np.zeros(6), 0.05, RectificationSpec((348, 128)))
    b = make_sample(
        left, right, calib, np.array([0, 0, 0, 0.05, 0, 0]), 0.05, RectificationSpec((348, 128))
    )
    assert a.label.wode == 0.0 and b.label.wode > 0.0
    assert np.abs(a.right.astype(float) - b.right).mean() > 5.0
    assert calib == load_calibration(KITTI_CALIB)


def test_wrong_size_is_an_image_error(kitti):
    calib, left, right = kitti
    with pytest.raises(ImageError, match="1392x512"):
        make_sample(left[:-2], right, calib, np.zeros(6), 0.05)
