"""The synthetic street: exact ground truth (rectification oracle, projections), determinism,
the KITTI-layout writer and the ``synth`` verb."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest
from conftest import KALIBR_CAMCHAIN, KITTI_CALIB

from calq_common.errors import SourceError
from calq_common.images import read_image
from calq_datagen import synthetic as sy
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.epipolar import match_sift
from calq_datagen.sources import open_source
from calq_datagen.sources.kitti import read_timestamps
from calq_datagen.synthetic import sequence
from calq_datagen.synthetic.raycast import camera_rays

SMALL = (348, 128)  # a quarter of the KITTI size in each direction


@pytest.fixture(scope="module")
def full_renderer() -> sy.StereoRenderer:
    return sy.StereoRenderer(sy.default_calibration(), seed=0)


def _rectify(calib, R1, R2, P1, P2):
    m1 = cv2.initUndistortRectifyMap(calib.K_left, calib.D_left, R1, P1, calib.image_size, 5)
    m2 = cv2.initUndistortRectifyMap(calib.K_right, calib.D_right, R2, P2, calib.image_size, 5)
    return m1, m2


def _stereo_rectify(calib):
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        calib.K_left,
        calib.D_left,
        calib.K_right,
        calib.D_right,
        calib.image_size,
        calib.R_right_left,
        calib.T_right_left.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0.0,
    )
    return R1, R2, P1, P2


def test_embedded_rig_is_the_kitti_0926_raw_calibration(shared_data):
    assert sy.default_calibration() == load_calibration(KITTI_CALIB)


def test_pixel_rays_reproject_onto_their_pixels(full_renderer):
    left, right = full_renderer.rays["left"], full_renderer.rays["right"]
    assert left.valid.all()
    # camera 03's radial polynomial folds (r_d peaks at ~0.826) just inside its bottom corners:
    # those few pixels have no ray and stay black
    assert 0 < (~right.valid).sum() < 60
    for rays in (left, right):
        assert rays.max_reprojection_px < 1e-3
        assert rays.dirs.shape == (3, 174 * 64, 64)
        assert np.allclose(np.linalg.norm(rays.dirs, axis=0), 1, atol=1e-6)


def test_rectified_true_pair_has_rows_aligned_to_a_fifth_of_a_pixel(full_renderer):
    """The oracle: rectifying with the true calibration leaves SIFT matches on the same row."""
    calib = full_renderer.calibration
    left, right = full_renderer.render_pair(0)
    assert left.shape == right.shape == (512, 1392, 3) and left.dtype == np.uint8
    m1, m2 = _rectify(calib, *_stereo_rectify(calib))
    rl = cv2.remap(left, *m1, cv2.INTER_LINEAR)
    rr = cv2.remap(right, *m2, cv2.INTER_LINEAR)
    matches = match_sift(rl, rr)
    assert len(matches) >= 500
    assert np.median(np.abs(matches.dy)) <= 0.2
    assert abs(np.mean(matches.dy)) < 0.05
    # everything lies in front of the rig: disparities are positive
    assert np.mean(matches.left[:, 0] - matches.right[:, 0] > -0.5) > 0.99


def test_scene_points_land_on_the_same_rectified_row(full_renderer):
    calib = full_renderer.calibration
    R1, R2, P1, P2 = _stereo_rectify(calib)
    X_w = full_renderer.scene_corners(7)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rows, pix = [], []
    for cam, K, D, R, P in (
        ("left", calib.K_left, calib.D_left, R1, P1),
        ("right", calib.K_right, calib.D_right, R2, P2),
    ):
        M = full_renderer.camera_pose(7, cam)
        X_c = (X_w - M[:3, 3]) @ M[:3, :3]
        uv = cv2.projectPoints(X_c, np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
        # a point is seen when its pixel maps back to its own ray (beyond the polynomial's
        # fold, points outside the view would project into the image)
        back = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D, criteria=crit).reshape(-1, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            seen = np.linalg.norm(back - X_c[:, :2] / X_c[:, 2:], axis=1) < 1e-9
        pix.append((uv, seen))
        rect = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D, R=R, P=P, criteria=crit)
        rows.append((X_c[:, 2], rect.reshape(-1, 2)[:, 1]))
    w, h = calib.image_size
    inside = np.ones(len(X_w), bool)
    for (z, _), (uv, seen) in zip(rows, pix, strict=True):
        inside &= (z > 2.0) & seen & (uv[:, 0] >= 0) & (uv[:, 0] < w)
        inside &= (uv[:, 1] >= 0) & (uv[:, 1] < h)
    assert inside.sum() > 100
    dy = rows[0][1][inside] - rows[1][1][inside]
    assert np.abs(dy).max() < 0.05
    # the right camera sits where the calibration says: x_right = R x_left + T
    M_l, M_r = full_renderer.camera_pose(7, "left"), full_renderer.camera_pose(7, "right")
    T_right_left = np.linalg.inv(M_r) @ M_l
    assert np.allclose(T_right_left[:3, :3], calib.R_right_left, atol=1e-12)
    assert np.allclose(T_right_left[:3, 3], calib.T_right_left, atol=1e-12)


def test_fisheye_rays_reproject(shared_data):
    calib = sy.scale_calibration(load_calibration(KALIBR_CAMCHAIN), (188, 120))
    assert calib.distortion_model == "equidistant"
    rays = camera_rays(calib.K_left, calib.D_left, calib.distortion_model, calib.image_size)
    assert rays.to_image(rays.valid).all() and rays.max_reprojection_px < 1e-3
    img = sy.StereoRenderer(calib, seed=2).render(3, "right")
    assert img.shape == (120, 188, 3) and img.std() > 10


def test_same_seed_gives_identical_images_and_another_seed_differs():
    calib = sy.scale_calibration(sy.default_calibration(), SMALL)
    a = sy.StereoRenderer(calib, seed=5).render_pair(12)
    b = sy.StereoRenderer(calib, seed=5).render_pair(12)
    c = sy.StereoRenderer(calib, seed=6).render_pair(12)
    digest = [hashlib.sha256(np.concatenate(x).tobytes()).hexdigest() for x in (a, b, c)]
    assert digest[0] == digest[1] != digest[2]
    assert a[0].shape == (128, 348, 3) and not np.array_equal(a[0], a[1])


def test_scale_calibration_keeps_pixel_centres():
    calib = sy.default_calibration()
    small = sy.scale_calibration(calib, (696, 256))
    assert small.K_left[0, 0] == pytest.approx(calib.K_left[0, 0] / 2)
    assert small.K_left[0, 2] == pytest.approx((calib.K_left[0, 2] + 0.5) / 2 - 0.5)
    assert np.array_equal(small.D_left, calib.D_left) and small.image_size == (696, 256)
    assert sy.scale_calibration(calib, calib.image_size) is calib


def test_the_drive_is_smooth_gentle_and_never_touches_the_scene():
    from calq_datagen.synthetic import street as st
    from calq_datagen.synthetic.raycast import _box_distance

    poses = sy.left_poses(0, 600)
    assert np.allclose(poses[0], np.eye(4), atol=1e-12)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.min() > 0.5 and steps.max() < 1.1  # 5-11 m/s at 10 Hz
    heading = np.degrees(np.arctan2(poses[:, 0, 2], poses[:, 2, 2]))
    assert 1.0 < np.ptp(heading) < 12.0  # it turns, gently
    assert np.allclose(sy.left_poses(0, 5), poses[:5])  # a longer drive extends a shorter one
    street = st.make_street(0)
    traj = st.make_trajectory(0)
    T_left_right = np.linalg.inv(sy.default_calibration().T_right_left_4x4)
    for i in range(0, 600, 3):
        M = traj.pose(i / 10)
        for C in (M[:3, 3], (M @ T_left_right)[:3, 3]):
            prims = st.prims_near(street, C[0] - 10, C[0] + 10)
            assert _box_distance(prims.take(np.arange(1, len(prims))), C).min() > 0.3


def test_render_sequence_writes_the_kitti_layout_read_back_by_the_kitti_source(tmp_path):
    seq = sy.render_sequence(tmp_path, frames=3, seed=1, image_size=SMALL)
    drive = tmp_path / sy.DATE / sy.DRIVE
    assert seq.drive_dir == drive and seq.seconds > 0
    assert seq.calibration == sy.scale_calibration(sy.default_calibration(), SMALL)
    source = open_source("kitti", tmp_path)
    frames = source.frames()
    assert [f.frame_id for f in frames] == [f"{sy.DRIVE}/{i:010d}" for i in range(3)]
    assert frames[0].calibration == seq.calibration
    assert np.diff([f.timestamp for f in frames]) == pytest.approx([0.1, 0.1], abs=1e-6)
    left, right = frames[2].load()
    assert left.shape == (128, 348, 3)
    renderer = sy.StereoRenderer(seq.calibration, seed=1)
    assert np.array_equal(np.stack([left, right]), np.stack(renderer.render_pair(2)))
    stamps = read_timestamps(drive / "image_03" / "timestamps.txt")
    assert len(stamps) == 3
    poses = sy.read_poses(drive / "poses.txt")
    assert np.allclose(poses, sy.left_poses(1, 3), atol=1e-11)
    marker = json.loads((drive / "synthetic.json").read_text())
    assert marker["seed"] == 1 and marker["frames"] == 3
    assert not list(tmp_path.glob(".*synth*"))


def test_synthetic_source_reuses_a_current_render_and_rerenders_a_different_one(tmp_path):
    source = open_source("synthetic", tmp_path, frames=2, seed=4, image_size=SMALL)
    png = tmp_path / sy.DATE / sy.DRIVE / "image_02" / "data" / "0000000001.png"
    stamp = png.stat().st_mtime_ns
    assert len(source.frames()) == 2
    again = open_source("synthetic", tmp_path, frames=2, seed=4, image_size=SMALL)
    assert len(again.frames()) == 2 and png.stat().st_mtime_ns == stamp
    assert sy.synthetic_status(tmp_path, 2, 5, source.frames()[0].calibration) == "different seed"
    png.unlink()
    status = sy.synthetic_status(tmp_path, 2, 4, source.frames()[0].calibration)
    assert status == "image_02 holds 1 of 2 frames"
    assert len(open_source("synthetic", tmp_path, frames=3, seed=4, image_size=SMALL).frames()) == 3


def test_an_interrupted_render_leaves_nothing_under_the_final_name(tmp_path, monkeypatch):
    calls = []

    def failing(*args):
        calls.append(args)
        raise KeyboardInterrupt

    monkeypatch.setattr(sequence, "_render_chunk", failing)
    with pytest.raises(KeyboardInterrupt):
        sy.render_sequence(tmp_path, frames=2, seed=0, image_size=SMALL)
    assert calls and not (tmp_path / sy.DATE).exists()
    assert list(tmp_path.iterdir()) == []


def test_render_refuses_to_replace_a_folder_that_is_not_a_render(tmp_path):
    (tmp_path / sy.DATE).mkdir()
    with pytest.raises(SourceError, match=r"2011_09_26: exists and is not a synthetic render"):
        sy.render_sequence(tmp_path, frames=1, image_size=SMALL)


def test_synth_verb(tmp_path, capsys, shared_data):
    from calq_datagen.cli import main

    out = tmp_path / "synthetic"
    with pytest.raises(SystemExit) as exit_:
        main(
            ["synth", "--out", str(out), "--frames", "2", "--seed", "3", "--render-size", "232x85"]
        )
    assert exit_.value.code == 0
    assert "rendered 2 pairs (232x85, seed 3)" in capsys.readouterr().out
    img = read_image(out / sy.DATE / sy.DRIVE / "image_03" / "data" / "0000000001.png")
    assert img.shape == (85, 232, 3)
    with pytest.raises(SystemExit) as exit_:
        main(
            ["synth", "--out", str(out), "--frames", "2", "--seed", "3", "--render-size", "232x85"]
        )
    assert exit_.value.code == 0 and "reused" in capsys.readouterr().out
    for bad in (["--render-size", "12xq"], ["--calib", str(KALIBR_CAMCHAIN)], ["--frames", "0"]):
        with pytest.raises(SystemExit) as exit_:
            main(["synth", "--out", str(tmp_path / "x"), *bad])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
    assert not (tmp_path / "x" / sy.DATE).exists()


def test_read_poses_rejects_malformed_lines(tmp_path):
    p = tmp_path / "poses.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n")
    with pytest.raises(SourceError, match=r"poses\.txt: line 2: expected 12 numbers"):
        sy.read_poses(p)
