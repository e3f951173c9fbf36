"""Re-rectification: conventions (golden numbers), row alignment of real pairs, validity, and
the fast path against the reference path."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_CALIB, KITTI_EXTRACT, KITTI_SYNC

from calq_common.errors import CalibrationError, ConfigError, ImageError
from calq_common.images import read_image
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import (
    apply_disturbance,
    sample_disturbance,
    unit_disturbance,
)
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.maps import (
    exact_sources,
    full_validity_masks,
    grid_maps,
    rectification_maps,
    undistort_rectify_map,
    validity_mask,
)
from calq_datagen.geometry.mask import fast_crop, lattice_validity_mask, reference_crop
from calq_datagen.geometry.rectify import (
    RectificationSpec,
    RectifiedPair,
    RectifyPlan,
    plan_rectification,
    prefilter_size,
    rectify_pair,
    supersample_factor,
)
from calq_datagen.geometry.transforms import DEFAULT_ALPHA, rectifying_rotations, stereo_rectify

pytestmark = pytest.mark.usefixtures("shared_data")

# KITTI 2011_09_26 calib_cam_to_cam.txt, cameras 02 (left) and 03 (right), typed in by hand.
K_02 = [[9.597910e02, 0, 6.960217e02], [0, 9.569251e02, 2.241806e02], [0, 0, 1]]
D_02 = [-3.691481e-01, 1.968681e-01, 1.353473e-03, 5.677587e-04, -6.770705e-02]
R_02 = [
    [9.999758e-01, -5.267463e-03, -4.552439e-03],
    [5.251945e-03, 9.999804e-01, -3.413835e-03],
    [4.570332e-03, 3.389843e-03, 9.999838e-01],
]
T_02 = [5.956621e-02, 2.900141e-04, 2.577209e-03]
K_03 = [[9.037596e02, 0, 6.957519e02], [0, 9.019653e02, 2.242509e02], [0, 0, 1]]
D_03 = [-3.639558e-01, 1.788651e-01, 6.029694e-04, -3.922424e-04, -5.382460e-02]
R_03 = [
    [9.995599e-01, 1.699522e-02, -2.431313e-02],
    [-1.704422e-02, 9.998531e-01, -1.809756e-03],
    [2.427880e-02, 2.223358e-03, 9.997028e-01],
]
T_03 = [-4.731050e-01, 5.551470e-03, -5.250882e-03]


def kitti_raw_by_hand() -> StereoCalibration:
    """The 02/03 raw calibration by the method's formula: R = R_03 R_02^T, T = T_03 - R T_02."""
    R = np.array(R_03) @ np.array(R_02).T
    T = np.array(T_03) - R @ np.array(T_02)
    return StereoCalibration(
        np.array(K_02), np.array(D_02), np.array(K_03), np.array(D_03), R, T, (1392, 512)
    )


def _kitti_pair(i: int = 5) -> tuple[np.ndarray, np.ndarray]:
    name = f"{i:010d}.png"
    return (
        read_image(KITTI_EXTRACT / "image_02" / "data" / name),
        read_image(KITTI_EXTRACT / "image_03" / "data" / name),
    )


def _euroc_pair(k: int = 0) -> tuple[np.ndarray, np.ndarray]:
    name = sorted(p.name for p in (EUROC_V101 / "mav0" / "cam0" / "data").glob("*.png"))[k]
    return (
        read_image(EUROC_V101 / "mav0" / "cam0" / "data" / name),
        read_image(EUROC_V101 / "mav0" / "cam1" / "data" / name),
    )


@pytest.fixture(scope="module")
def kitti() -> StereoCalibration:
    return load_calibration(KITTI_CALIB)


@pytest.fixture(scope="module")
def euroc() -> StereoCalibration:
    return load_calibration(EUROC_V101)


@pytest.fixture(scope="module")
def kalibr() -> StereoCalibration:
    return load_calibration(KALIBR_CAMCHAIN)


def _median_dy(pair: RectifiedPair) -> tuple[float, int]:
    e = epipolar_error(pair.left, pair.right)
    return e.median_abs_dy, e.matches


# -- smoke, shapes, conventions ---------------------------------------------------------------


def test_smoke_and_shapes(kitti):
    rect = stereo_rectify(kitti)
    assert rect.R1.shape == rect.R2.shape == (3, 3)
    assert rect.P1.shape == rect.P2.shape == (3, 4) and rect.Q.shape == (4, 4)
    assert rect.image_size == (1392, 512) and rect.alpha == DEFAULT_ALPHA == 0.0
    left, right = _kitti_pair()
    pair = rectify_pair(left, right, kitti, RectificationSpec((348, 128)))
    assert pair.left.shape == pair.right.shape == (128, 348, 3)
    assert pair.left.dtype == np.uint8
    assert len(pair.crop) == 4 and all(isinstance(v, int) for v in pair.crop)


def test_loaded_calibration_matches_the_hand_typed_one(kitti):
    by_hand = kitti_raw_by_hand()
    for name in ("K_left", "D_left", "K_right", "D_right", "R_right_left", "T_right_left"):
        np.testing.assert_allclose(getattr(kitti, name), getattr(by_hand, name), atol=1e-12)


def test_golden_stereo_rectify_kitti_02_03():
    rect = stereo_rectify(kitti_raw_by_hand())
    np.testing.assert_allclose(
        rect.R1,
        [
            [9.9994661301e-01, 9.9445155973e-03, -2.8067315031e-03],
            [-9.9426206445e-03, 9.9995033404e-01, 6.8829365199e-04],
            [2.8134368511e-03, -6.6035063948e-04, 9.9999582425e-01],
        ],
        atol=1e-10,
    )
    np.testing.assert_allclose(
        rect.R2,
        [
            [9.9978078624e-01, -1.2363252880e-02, 1.6897616670e-02],
            [1.2374645282e-02, 9.9992326879e-01, -5.6980563766e-04],
            [-1.6889275444e-02, 7.7878274083e-04, 9.9985706272e-01],
        ],
        atol=1e-10,
    )
    np.testing.assert_allclose(
        rect.P1,
        [
            [973.2002938939, 0, 681.8885269165, 0],
            [0, 973.2002938939, 208.8065261841, 0],
            [0, 0, 1, 0],
        ],
        atol=1e-6,
    )
    # CALIB_ZERO_DISPARITY: same principal point; P2[0, 3] = f * Tx, Tx = -baseline
    np.testing.assert_allclose(rect.P2[:, :3], rect.P1[:, :3], atol=1e-9)
    np.testing.assert_allclose(rect.P2[0, 3], -518.4406639299, atol=1e-6)
    assert rect.P2[0, 3] / rect.P2[0, 0] == pytest.approx(-kitti_raw_by_hand().baseline_m, 1e-9)
    # alpha = 0 leaves a sliver of invalid pixels at the left and bottom edges
    assert reference_crop(kitti_raw_by_hand(), rect) == (1, 0, 1389, 511)
    assert fast_crop(kitti_raw_by_hand(), rect) == (1, 0, 1389, 511)


def test_rectified_frames_share_one_baseline_direction(kitti):
    rect = stereo_rectify(kitti)
    # the baseline, seen from the rectified left frame, lies on the x axis: the right camera
    # centre is -R^T T in the left frame
    c_right = -kitti.R_right_left.T @ kitti.T_right_left
    b = rect.R1 @ c_right
    assert abs(b[1]) < 1e-12 and abs(b[2]) < 1e-12 and b[0] > 0
    # both rectified frames are parallel: R2 R R1^T = I
    np.testing.assert_allclose(rect.R2 @ kitti.R_right_left @ rect.R1.T, np.eye(3), atol=1e-12)


def test_rotations_do_not_depend_on_alpha_or_the_model(kitti, kalibr):
    a, b = stereo_rectify(kitti, 0.0), stereo_rectify(kitti, 1.0)
    np.testing.assert_array_equal(a.R1, b.R1)
    np.testing.assert_array_equal(a.R2, b.R2)
    assert not np.allclose(a.P1, b.P1)
    fish = stereo_rectify(kalibr, 0.3)
    pin = stereo_rectify(kalibr.with_extrinsics(kalibr.R_right_left, kalibr.T_right_left), 0.0)
    np.testing.assert_allclose(fish.R1, pin.R1, atol=1e-15)
    R1, R2 = rectifying_rotations(kitti, kitti.R_right_left, kitti.T_right_left)
    np.testing.assert_array_equal(R1, a.R1)
    np.testing.assert_array_equal(R2, a.R2)


@pytest.mark.parametrize("alpha", [-0.1, 1.5, float("nan")])
def test_alpha_out_of_range_is_an_error(kitti, alpha):
    with pytest.raises(ConfigError, match="alpha"):
        stereo_rectify(kitti, alpha)


def test_validity_mask_definition():
    mx = np.array([[-0.01, -0.0005, 0.0, 9.0, 9.0005, 9.01, 5.0, 5.0]], np.float32)
    my = np.array([[0.0, 0.0, 4.0, 4.0, 0.0, 0.0, 4.01, -0.01]], np.float32)
    np.testing.assert_array_equal(
        validity_mask(mx, my, (10, 5)), [[False, True, True, True, True, False, False, False]]
    )


# -- errors -----------------------------------------------------------------------------------


def test_wrong_image_size_is_an_error(kitti):
    left, right = _kitti_pair()
    with pytest.raises(ImageError, match=r"right image: expected 1392x512.*got 1391x512"):
        rectify_pair(left, right[:, :-1], kitti)
    with pytest.raises(ImageError, match="left image"):
        rectify_pair(left.astype(np.float32), right, kitti)


def test_bad_method_and_output_size(kitti):
    left, right = _kitti_pair()
    with pytest.raises(ConfigError, match="method"):
        rectify_pair(left, right, kitti, RectificationSpec(method="slow"))
    with pytest.raises(ConfigError, match="output_size"):
        rectify_pair(left, right, kitti, RectificationSpec((0, 10)))


def test_no_valid_region_is_an_error(euroc):
    # a rectified view that looks far away from the raw image: no pixel maps inside it
    rect = stereo_rectify(euroc)
    P_away = rect.P1.copy()
    P_away[0, 2] = 1e5
    away = dataclasses.replace(rect, P1=P_away)
    with pytest.raises(CalibrationError):
        reference_crop(euroc, away)
    with pytest.raises(CalibrationError):
        fast_crop(euroc, away)


# -- row alignment of real pairs (method section 4) -------------------------------------------


def test_kitti_raw_pairs_are_row_aligned(kitti):
    for i in (5, 8):
        dy, n = _median_dy(rectify_pair(*_kitti_pair(i), kitti))
        assert n > 200 and dy <= 0.5, (i, dy, n)


def test_kitti_sync_frames_with_the_rectified_calibration():
    calib = load_calibration(KITTI_CALIB, rectified=True)
    left = read_image(KITTI_SYNC / "image_02" / "data" / "0000000000.png")
    right = read_image(KITTI_SYNC / "image_03" / "data" / "0000000000.png")
    rect = stereo_rectify(calib)
    np.testing.assert_allclose(rect.R1, np.eye(3), atol=1e-9)  # near identity: already rectified
    np.testing.assert_allclose(rect.R2, np.eye(3), atol=1e-9)
    pair = rectify_pair(left, right, calib)
    dy, n = _median_dy(pair)
    assert n > 200 and dy <= 0.5, (dy, n)
    # the image itself barely changes
    assert pair.crop == (0, 0, 1242, 375)
    assert np.abs(pair.left.astype(float) - left).mean() < 3.0


def test_euroc_pairs_are_row_aligned_radtan_and_equidistant(euroc, kalibr):
    for calib in (euroc, kalibr):
        for k in (0, 3):
            dy, n = _median_dy(rectify_pair(*_euroc_pair(k), calib))
            assert n > 50 and dy <= 0.5, (calib.distortion_model, k, dy, n)


@pytest.mark.parametrize(("name", "d_thr"), [("kitti", 0.05), ("euroc", 0.025)])
def test_rotation_about_x_breaks_alignment_and_baseline_shift_does_not(name, d_thr, request):
    calib = request.getfixturevalue(name)
    left, right = _kitti_pair() if name == "kitti" else _euroc_pair()
    tilted = apply_disturbance(calib, unit_disturbance(3, d_thr))
    dy_rot, _ = _median_dy(rectify_pair(left, right, tilted))
    assert dy_rot >= 5.0, dy_rot
    shifted = apply_disturbance(calib, unit_disturbance(0, d_thr))
    dy_x, n = _median_dy(rectify_pair(left, right, shifted))
    assert n > 50 and dy_x <= 0.75, dy_x


# -- plans ------------------------------------------------------------------------------------


def test_plan_reuse_gives_the_same_result(kitti):
    left, right = _kitti_pair()
    spec = RectificationSpec((696, 256))
    plan = plan_rectification(kitti, spec)
    assert isinstance(plan, RectifyPlan) and plan.matches(kitti, RectificationSpec((696, 256)))
    a = rectify_pair(left, right, kitti, spec, plan=plan)
    b = rectify_pair(left, right, kitti, spec)
    np.testing.assert_array_equal(a.left, b.left)
    assert a.crop == b.crop
    # a plan for other arguments is not misused
    other = rectify_pair(left, right, kitti, RectificationSpec((348, 128)), plan=plan)
    assert other.left.shape == (128, 348, 3)
    assert not plan.matches(kitti, RectificationSpec((348, 128)))
    disturbed = apply_disturbance(kitti, unit_disturbance(3, 0.01))
    assert not plan.matches(disturbed, spec)


def test_prefiltered_cache_gives_the_same_images(kitti):
    left, right = _kitti_pair()
    cache: dict = {}
    for d in (np.zeros(6), unit_disturbance(3, 0.02), unit_disturbance(1, -0.03)):
        believed = apply_disturbance(kitti, d)
        plan = plan_rectification(believed, RectificationSpec((696, 256)))
        assert plan.prefilter == 2  # a half-size output takes the prefilter path
        cached = rectify_pair(left, right, believed, plan.spec, plan=plan, prefiltered=cache)
        fresh = rectify_pair(left, right, believed, plan.spec, plan=plan)
        np.testing.assert_array_equal(cached.left, fresh.left)
        np.testing.assert_array_equal(cached.right, fresh.right)
    assert cache[("left", 2)][0] is left and cache[("right", 2)][0] is right
    # another raw pair with the same cache is prefiltered anew, never served the old images
    other_left, other_right = _kitti_pair(9)
    a = rectify_pair(
        other_left, other_right, kitti, RectificationSpec((696, 256)), prefiltered=cache
    )
    b = rectify_pair(other_left, other_right, kitti, RectificationSpec((696, 256)))
    np.testing.assert_array_equal(a.left, b.left)


def test_grayscale_images(euroc):
    left, right = _euroc_pair()
    assert left.ndim == 2
    for method in ("fast", "reference"):
        pair = rectify_pair(left, right, euroc, RectificationSpec((376, 240), method=method))
        assert pair.left.shape == (240, 376)


# -- the fast path against the reference path -------------------------------------------------


def _cases(kitti, euroc, kalibr):
    return [(kitti, 0.05), (euroc, 0.025), (kalibr, 0.025)]


def test_lattice_masks_are_conservative_and_tight(kitti, euroc, kalibr):
    rng = np.random.default_rng(11)
    for calib, d_thr in _cases(kitti, euroc, kalibr):
        for alpha in (0.0, 0.5, 1.0):
            for k in range(3):
                d = np.zeros(6) if k == 0 else sample_disturbance(rng, d_thr)
                believed = apply_disturbance(calib, d)
                rect = stereo_rectify(believed, alpha)
                ml, mr = full_validity_masks(believed, rect)
                fast = lattice_validity_mask(believed, rect)
                reference = ml & mr
                where = (calib.distortion_model, alpha, k)
                assert not np.any(fast & ~reference), where  # never admits an invalid pixel
                assert np.count_nonzero(reference & ~fast) <= 20, where
                single = lattice_validity_mask(believed, rect, sides=("left",))
                assert not np.any(single & ~ml), where


def test_fast_crop_equals_the_reference_crop(kitti, euroc, kalibr):
    rng = np.random.default_rng(12)
    for calib, d_thr in _cases(kitti, euroc, kalibr):
        for alpha in (0.0, 0.25, 0.5):
            for _ in range(3):
                believed = apply_disturbance(calib, sample_disturbance(rng, d_thr))
                rect = stereo_rectify(believed, alpha)
                c_fast, c_ref = fast_crop(believed, rect), reference_crop(believed, rect)
                assert np.abs(np.subtract(c_fast, c_ref)).max() <= 2, (c_fast, c_ref)
                ml, mr = full_validity_masks(believed, rect)
                x, y, w, h = c_fast
                assert (ml & mr)[y : y + h, x : x + w].all()


def test_exact_sources_match_the_maps(kitti, kalibr):
    rng = np.random.default_rng(13)
    for calib in (kitti, kalibr):
        rect = stereo_rectify(calib, 0.5)
        mx, my = undistort_rectify_map(calib, "right", rect.R2, rect.P2, calib.image_size)
        xs = rng.integers(0, calib.width, 500)
        ys = rng.integers(0, calib.height, 500)
        src = exact_sources(calib, "right", rect.R2, rect.P2, xs, ys)
        np.testing.assert_allclose(src[:, 0], mx[ys, xs], atol=2e-4)
        np.testing.assert_allclose(src[:, 1], my[ys, xs], atol=2e-4)


def test_grid_maps_from_the_lattice_match_the_direct_maps(kitti, kalibr):
    for calib in (kitti, kalibr):
        believed = apply_disturbance(calib, np.array([0.01, 0.02, -0.01, 0.02, -0.01, 0.015]))
        rect = stereo_rectify(believed)
        size = (calib.width // 2, calib.height // 2)
        P = np.diag([0.5, 0.5, 1.0]) @ rect.P1
        gx, gy = grid_maps(believed, "left", rect.R1, P, size, stride=4)
        mx, my = undistort_rectify_map(believed, "left", rect.R1, P, size)
        assert gx.shape == mx.shape
        assert max(np.abs(gx - mx).max(), np.abs(gy - my).max()) < 0.02


def test_prefilter_size():
    crop = Crop(0, 0, 1390, 511)
    assert prefilter_size(crop, (1392, 512)) == 1
    assert prefilter_size(crop, (696, 256)) == 2  # about half: box prefilter, direct remap
    assert prefilter_size(crop, (464, 171)) == 1  # a third: supersampled grid instead
    assert prefilter_size(crop, (348, 128)) == 1


def test_supersample_factor():
    crop = Crop(0, 0, 1390, 511)
    assert supersample_factor(crop, (1392, 512)) == 1  # upscaling: bilinear, as the reference
    assert supersample_factor(crop, (1390, 511)) == 1  # equal size: no resampling
    assert supersample_factor(crop, (696, 256)) == 2  # shrinking: 2x grid, area-averaged
    assert supersample_factor(crop, (348, 128)) == 2
    assert supersample_factor(crop, (174, 64)) == 4  # strong shrinking: grid ~ crop / 2


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


@pytest.mark.parametrize("which", ["kitti", "euroc", "kalibr"])
def test_fast_images_within_two_grey_levels_of_the_reference(which, request):
    calib = request.getfixturevalue(which)
    d_thr = 0.05 if which == "kitti" else 0.025
    pairs = [_kitti_pair(5), _kitti_pair(9)] if which == "kitti" else [_euroc_pair(1)]
    rng = np.random.default_rng(14)
    W, H = calib.image_size
    worst = 0.0
    for left, right in pairs:
        for k in range(2):
            d = np.zeros(6) if k == 0 else sample_disturbance(rng, d_thr)
            believed = apply_disturbance(calib, d)
            for div in (1, 2, 4):
                out = (W // div, H // div)
                fast = rectify_pair(left, right, believed, RectificationSpec(out, method="fast"))
                ref = rectify_pair(
                    left, right, believed, RectificationSpec(out, method="reference")
                )
                assert np.abs(np.subtract(fast.crop, ref.crop)).max() <= 2
                assert fast.left.shape == ref.left.shape
                mad = max(_mad(fast.left, ref.left), _mad(fast.right, ref.right))
                worst = max(worst, mad)
                assert mad <= 2.0, (which, k, div, mad)
    print(f"{which}: worst fast-vs-reference MAD {worst:.2f} grey levels")


def test_rectification_maps_and_remap_consistency(kitti):
    rect = stereo_rectify(kitti)
    (lx, ly), (rx, ry) = rectification_maps(kitti, rect)
    assert lx.shape == (512, 1392) and lx.dtype == np.float32
    ml, mr = full_validity_masks(kitti, rect)
    np.testing.assert_array_equal(ml, validity_mask(lx, ly, kitti.image_size))
    np.testing.assert_array_equal(mr, validity_mask(rx, ry, kitti.image_size))
    assert 0.99 < ml.mean() <= 1.0  # alpha = 0: (nearly) every rectified pixel is valid
    left, _ = _kitti_pair()
    full = cv2.remap(left, lx, ly, cv2.INTER_LINEAR)
    ref = rectify_pair(left, left, kitti, RectificationSpec(method="reference"))
    x, y, w, h = ref.crop
    expect = cv2.resize(full[y : y + h, x : x + w], (1392, 512), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(ref.left, expect)


def test_an_ideal_rectified_rig_leaves_the_images_unchanged():
    # synthetic ground truth: same intrinsics, no distortion, no rotation, baseline along x
    K = np.array([[400.0, 0, 159.5], [0, 400.0, 59.5], [0, 0, 1]])
    calib = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), [-0.3, 0, 0], (320, 120))
    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.integers(0, 256, (120, 320, 3), dtype=np.uint8), (0, 0), 1.5)
    right = np.roll(left, -7, axis=1)
    for method in ("fast", "reference"):
        pair = rectify_pair(left, right, calib, RectificationSpec(method=method))
        assert pair.crop == (0, 0, 320, 120)
        assert _mad(pair.left, left) < 0.05 and _mad(pair.right, right) < 0.05
        half = rectify_pair(left, right, calib, RectificationSpec((160, 60), method=method))
        expect = cv2.resize(left, (160, 60), interpolation=cv2.INTER_AREA)
        assert _mad(half.left, expect) < 0.6
