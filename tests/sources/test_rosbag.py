"""The ROS bag source on bags written here with rosbags' own writers from the real frames:
EuRoC V1_01_easy as ROS 1 mono8 Image, KITTI drive 0048 as ROS 2 CompressedImage png (sqlite3
and MCAP), CameraInfo computed from the shared calibrations; pixels, pairs and datasets are
compared with the folder sources, and the error cases give one clear line.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import EUROC_ROOT, KALIBR_CAMCHAIN, KITTI_CALIB, KITTI_EXTRACT, KITTI_ROOT

from calq_common.errors import CalibrationError, ImageError, SourceError
from calq_common.images import read_image
from calq_datagen.bags.messages import decode_image
from calq_datagen.formats import load_calibration
from calq_datagen.run.config import from_dict, load_config
from calq_datagen.run.frames import open_frames
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.sources import EurocSource, KittiSource, open_source
from calq_datagen.sources.kitti import read_timestamps

rosbags = pytest.importorskip("rosbags")
from bag_support import BagWriter  # noqa: E402

pytestmark = pytest.mark.usefixtures("shared_data")
MAV0 = EUROC_ROOT / "V1_01_easy" / "mav0"


# -- writing bags ------------------------------------------------------------------------------


def euroc_stamps(cam: str) -> list[int]:
    return sorted(int(p.stem) for p in (MAV0 / cam / "data").glob("*.png"))


def euroc_bag(
    path: Path, infos: tuple[dict, dict] | None = None, skip=(), encoding="mono8"
) -> Path:
    """V1_01_easy's pairs as ROS 1 mono8 Image on /cam0/image_raw and /cam1/image_raw."""
    w = BagWriter(path)
    for cam in ("cam0", "cam1"):
        for i, t in enumerate(euroc_stamps(cam)):
            if (cam, i) not in skip:
                w.image(
                    f"/{cam}/image_raw", t, read_image(MAV0 / cam / "data" / f"{t}.png"), encoding
                )
            if infos is not None and i == 0:
                w.camera_info(f"/{cam}/camera_info", t, infos[cam == "cam1"])
    w.close()
    return path


def kitti_bag(path: Path, storage: str) -> Path:
    """Drive 0048's raw pairs as ROS 2 CompressedImage png (the files' own bytes), stamped with
    each camera's timestamps.txt (the cameras are not synced: stamps differ by ~0.1 ms)."""
    w = BagWriter(path, storage)
    for cam in ("02", "03"):
        stamps = read_timestamps(KITTI_EXTRACT / f"image_{cam}" / "timestamps.txt")
        for p in sorted((KITTI_EXTRACT / f"image_{cam}" / "data").glob("*.png")):
            t = round(stamps[int(p.stem)] * 1e9)
            w.compressed(
                f"/kitti/camera_color_{'left' if cam == '02' else 'right'}/image_raw",
                t,
                p.read_bytes(),
            )
    w.close()
    return path


def rectified_infos(calib) -> tuple[dict, dict]:
    """What camera_calibration publishes for ``calib``: K, D, R, P of cv2.stereoRectify."""
    zero = np.zeros(5)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        calib.K_left,
        zero,
        calib.K_right,
        zero,
        calib.image_size,
        calib.R_right_left,
        calib.T_right_left.reshape(3, 1),
        alpha=0,
    )
    model = "equidistant" if calib.distortion_model == "equidistant" else "plumb_bob"
    return tuple(
        {
            "width": calib.width,
            "height": calib.height,
            "model": model,
            "D": D,
            "K": K.reshape(9),
            "R": R.reshape(9),
            "P": P.reshape(12),
        }
        for K, D, R, P in (
            (calib.K_left, calib.D_left, R1, P1),
            (calib.K_right, calib.D_right, R2, P2),
        )
    )  # type: ignore[return-value]


def calq_datagen_cli() -> Path:
    cli = Path(sys.executable).parent / "calq-datagen"
    if not cli.is_file():
        pytest.skip(f"console script not installed at {cli}")
    return cli


# -- pairs and pixels --------------------------------------------------------------------------


def test_euroc_ros1_bag_gives_the_euroc_frames(tmp_path):
    bag = euroc_bag(tmp_path / "V1_01_easy.bag")
    src = open_source("rosbag", bag, calibration=MAV0)
    ref = EurocSource(EUROC_ROOT, sequences=["V1_01_easy"]).frames()
    frames = src.frames()
    assert [f.frame_id for f in frames] == [f.frame_id for f in ref]
    assert [f.timestamp for f in frames] == [f.timestamp for f in ref]
    assert frames[0].calibration == ref[0].calibration
    for f, g in zip(frames, ref, strict=True):
        for a, b in zip(f.load(), g.load(), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    (line,) = src.report.lines()[1:]
    assert (
        "6 pairs" in line and "topics detected: left /cam0/image_raw, right /cam1/image_raw" in line
    )
    assert "tolerance 125 ms (1/4 of the 500 ms frame period)" in line


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_kitti_ros2_compressed_bag_gives_the_kitti_frames(tmp_path, storage):
    kitti_bag(tmp_path / f"drive_{storage}", storage)
    frames = open_source("rosbag", tmp_path, calibration=KITTI_CALIB).frames()
    ref = KittiSource(KITTI_ROOT, drives=["0048"]).frames()
    assert len(frames) == len(ref) == 5
    for f, g in zip(frames, ref, strict=True):
        assert f.frame_id == f"drive_{storage}/{round(g.timestamp * 1e9)}"
        assert f.timestamp == pytest.approx(g.timestamp, abs=1e-6)
        for a, b in zip(f.load(), g.load(), strict=True):
            assert a.shape == (512, 1392, 3) and np.array_equal(a, b)


def test_frames_load_in_another_process(tmp_path):
    """A pickled frame loads in a fresh interpreter (the generator's workers do that)."""
    import pickle

    frame = open_source("rosbag", euroc_bag(tmp_path / "s.bag"), calibration=MAV0).frames()[3]
    (tmp_path / "f.pkl").write_bytes(pickle.dumps(frame))
    code = (
        "import pickle, sys, numpy as np; f = pickle.load(open(sys.argv[1], 'rb')); "
        "l, r = f.load(); np.save(sys.argv[2], np.stack([l, r]))"
    )
    subprocess.run(
        [sys.executable, "-c", code, tmp_path / "f.pkl", tmp_path / "lr.npy"], check=True
    )
    assert np.array_equal(np.load(tmp_path / "lr.npy"), np.stack(frame.load()))


def test_every_keeps_every_nth_pair(tmp_path):
    src = open_source("rosbag", euroc_bag(tmp_path / "s.bag"), calibration=MAV0, every=2)
    stamps = euroc_stamps("cam0")
    assert [f.frame_id for f in src.frames()] == [f"s/{t}" for t in stamps[::2]]
    assert "every 2th pair: 3 of 6 kept" in src.report.lines()[1]


# -- datasets ----------------------------------------------------------------------------------


def shard_contents(root: Path) -> dict[str, np.ndarray]:
    """Every dataset of every shard (images and labels), by shard and dataset name."""
    out: dict[str, np.ndarray] = {}
    for shard in sorted(root.rglob("*.h5")):
        with h5py.File(shard, "r") as f:
            f.visititems(
                lambda name, obj, s=shard: (
                    out.__setitem__(f"{s.relative_to(root)}:{name}", obj[()])
                    if isinstance(obj, h5py.Dataset)
                    else None
                )
            )
    return out


def assert_same_shards(a: Path, b: Path) -> None:
    x, y = shard_contents(a), shard_contents(b)
    assert sorted(x) == sorted(y) and any(k.endswith(":wode") for k in x)
    for key in x:
        assert x[key].dtype == y[key].dtype and np.array_equal(x[key], y[key]), key


SMALL = {
    "output_size": [64, 40],
    "samples_per_frame": 2,
    "seen_samples_per_frame": 1,
    "samples_per_shard": 5,
}


def test_dataset_from_bag_is_the_dataset_from_the_folder(tmp_path):
    (tmp_path / "bags").mkdir()
    euroc_bag(tmp_path / "bags" / "V1_01_easy.bag")
    ref = load_config("euroc_v101", data_root=EUROC_ROOT, overrides=SMALL)
    data = ref.to_dict()
    data["source"] = {
        "kind": "rosbag",
        "root": str(tmp_path / "bags"),
        "bags": ["V1_01_easy"],
        "calibration": str(MAV0),
    }
    bag_cfg = from_dict(data)
    generate(ref, tmp_path / "folder")
    generate(bag_cfg, tmp_path / "bag", RunOptions(workers=2))
    assert_same_shards(tmp_path / "folder", tmp_path / "bag")


def test_kitti_dataset_from_mcap_bag_is_the_one_from_the_files(tmp_path):
    """The same frames (ids aside) from the MCAP bag and from the PNG files: equal shards."""
    kitti_bag(tmp_path / "drive", "mcap")
    data = {
        "name": "k",
        "d_thr": 0.05,
        **SMALL,
        "source": {
            "kind": "rosbag",
            "root": str(tmp_path / "drive"),
            "calibration": str(KITTI_CALIB),
        },
    }
    cfg = from_dict(data)
    bag_frames = open_frames(cfg).frames
    files = [
        dataclasses.replace(g, frame_id=f.frame_id, sequence=f.sequence)
        for f, g in zip(bag_frames, KittiSource(KITTI_ROOT, drives=["0048"]).frames(), strict=True)
    ]
    generate(cfg, tmp_path / "bag")
    generate(cfg, tmp_path / "files", frames=files)
    assert_same_shards(tmp_path / "bag", tmp_path / "files")


# -- calibration from CameraInfo ---------------------------------------------------------------


@pytest.mark.parametrize("calib_path", [MAV0, KALIBR_CAMCHAIN], ids=["radtan", "equidistant"])
def test_camera_info_gives_back_the_calibration(tmp_path, calib_path):
    calib = load_calibration(calib_path)
    bag = euroc_bag(tmp_path / "c.bag", infos=rectified_infos(calib))
    got = open_source("rosbag", bag).frames()[0].calibration
    assert got.source == f"ROS bag {bag}: CameraInfo /cam0/camera_info, /cam1/camera_info"
    assert got.distortion_model == calib.distortion_model
    for key in ("K_left", "K_right", "D_left", "D_right"):
        assert np.array_equal(getattr(got, key), getattr(calib, key)), key
    np.testing.assert_allclose(got.R_right_left, calib.R_right_left, atol=1e-12)
    np.testing.assert_allclose(got.T_right_left, calib.T_right_left, atol=1e-12)
    assert load_calibration(bag) == got


def test_calib_show_names_the_bag_and_topics(tmp_path, repo_root):
    bag = euroc_bag(tmp_path / "c.bag", infos=rectified_infos(load_calibration(MAV0)))
    cli = calq_datagen_cli()
    out = subprocess.run([cli, "calib", "show", bag], capture_output=True, text=True, check=True)
    assert (
        f"source:           ROS bag {bag}: CameraInfo /cam0/camera_info, /cam1/camera_info"
        in out.stdout
    )
    assert "baseline:         0.1101 m" in out.stdout


def test_all_zero_camera_info_is_refused(tmp_path):
    zero = {
        "width": 752,
        "height": 480,
        "model": "",
        "D": [],
        "K": np.zeros(9),
        "R": np.zeros(9),
        "P": np.zeros(12),
    }
    bag = euroc_bag(tmp_path / "z.bag", infos=(zero, zero))
    with pytest.raises(
        CalibrationError, match=r"z.bag:/cam0/camera_info \[K\]: CameraInfo is all zeros"
    ):
        open_source("rosbag", bag).frames()
    cli = calq_datagen_cli()
    run = subprocess.run([cli, "calib", "show", bag], capture_output=True, text=True)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and "all zeros" in run.stderr


def test_no_camera_info_asks_for_a_calibration_file(tmp_path):
    with pytest.raises(
        SourceError, match=r"no sensor_msgs/CameraInfo pair .*give a calibration file"
    ):
        open_source("rosbag", euroc_bag(tmp_path / "s.bag")).frames()


# -- errors ------------------------------------------------------------------------------------


def test_no_such_topic(tmp_path):
    bag = euroc_bag(tmp_path / "s.bag")
    with pytest.raises(
        SourceError,
        match=r"left_topic: no topic /cam2/image_raw \(image topics: /cam0/image_raw, /cam1/imag",
    ):
        open_source(
            "rosbag",
            bag,
            left_topic="/cam2/image_raw",
            right_topic="/cam1/image_raw",
            calibration=MAV0,
        ).frames()


def test_ambiguous_topics_list_what_was_found(tmp_path):
    w = BagWriter(tmp_path / "a.bag")
    img = np.zeros((4, 4), np.uint8)
    for topic in ("/a/image", "/b/image", "/c/image"):
        w.image(topic, 1, img)
    w.close()
    with pytest.raises(
        SourceError,
        match=r"3 image topics \(/a/image, /b/image, /c/image\), cannot tell the stereo pair; set",
    ):
        open_source("rosbag", tmp_path / "a.bag", calibration=MAV0).frames()


def test_unmatched_stamps_are_counted_and_stop_the_generator(tmp_path):
    bag = euroc_bag(tmp_path / "s.bag", skip=[("cam0", 2), ("cam1", 4)])
    src = open_source("rosbag", bag, calibration=MAV0)
    assert len(src.frames()) == 4 and src.report.unmatched == 2
    t = euroc_stamps("cam0")
    assert f"1 only in /cam0/image_raw ({t[4]})" in src.report.lines()[1]
    assert f"1 only in /cam1/image_raw ({t[2]})" in src.report.lines()[1]
    cfg = from_dict(
        {
            "name": "u",
            "d_thr": 0.05,
            "samples_per_frame": 1,
            "source": {"kind": "rosbag", "root": str(bag), "calibration": str(MAV0)},
        }
    )
    with pytest.raises(SourceError, match=r"2 image.* without a stereo partner"):
        open_frames(cfg)
    assert len(open_frames(cfg, skip_bad=True).frames) == 4


def test_stamps_beyond_the_tolerance_do_not_pair(tmp_path):
    w = BagWriter(tmp_path / "off.bag")
    for i, t in enumerate(euroc_stamps("cam0")):
        w.image("/cam0/image_raw", t, np.zeros((480, 752), np.uint8))
        w.image("/cam1/image_raw", t + 1000 + i, np.zeros((480, 752), np.uint8))
    w.close()
    with pytest.raises(
        SourceError, match="no /cam0/image_raw image has a /cam1/image_raw partner within 0 ns"
    ):
        open_source("rosbag", tmp_path / "off.bag", calibration=MAV0, tolerance_ns=0).frames()
    assert len(open_source("rosbag", tmp_path / "off.bag", calibration=MAV0).frames()) == 6


def test_unknown_encoding_is_one_line_naming_topic_and_encoding(tmp_path):
    bag = euroc_bag(tmp_path / "s.bag", encoding="yuv422")
    with pytest.raises(
        ImageError,
        match=r"s.bag:/cam0/image_raw: unsupported image encoding 'yuv422', expected one of mono8",
    ):
        open_source("rosbag", bag, calibration=MAV0).frames()


def test_frames_cli_lists_a_bag(tmp_path):
    bag = euroc_bag(tmp_path / "V1_01_easy.bag")
    cli = calq_datagen_cli()
    run = subprocess.run(
        [
            cli,
            "frames",
            "--kind",
            "rosbag",
            bag,
            "--calib",
            MAV0 / "cam0" / "sensor.yaml",
            "--every",
            "2",
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert f"rosbag source {bag}: 3 pairs in 1 sequence" in run.stdout


def test_frames_cli_lists_a_bag_without_camera_info(tmp_path):
    """Issue 28, defect 3: listing needs no calibration; it says that generating will."""
    bag = euroc_bag(tmp_path / "V1_01_easy.bag")
    run = subprocess.run(
        [calq_datagen_cli(), "frames", "--kind", "rosbag", bag], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0] == f"rosbag source {bag}: 6 pairs in 1 sequence"
    assert "generating will need --calib" in run.stdout and "CameraInfo" in run.stdout
    assert lines[-1].startswith("split (ratio 0.8, seed 0): ") and run.stderr == ""
    with_calib = subprocess.run(
        [calq_datagen_cli(), "frames", "--kind", "rosbag", bag, "--calib", MAV0],
        capture_output=True,
        text=True,
    )
    assert with_calib.stdout.splitlines()[-1] == lines[-1]  # the same pairs, the same split
    assert "will need --calib" not in with_calib.stdout


# -- decoding ----------------------------------------------------------------------------------


class _Msg:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def _image_msg(img: np.ndarray, encoding: str, bigendian: bool = False) -> _Msg:
    h, w = img.shape[:2]
    data = np.ascontiguousarray(img).reshape(h, -1).view(np.uint8)
    pad = np.zeros((h, 3), np.uint8)  # rows padded beyond width: step > width * bytes
    rows = np.hstack([data, pad])
    return _Msg(
        height=h,
        width=w,
        step=rows.shape[1],
        encoding=encoding,
        is_bigendian=int(bigendian),
        data=rows.reshape(-1),
    )


def test_decode_encodings():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    img = "sensor_msgs/msg/Image"
    assert np.array_equal(decode_image(_image_msg(rgb, "rgb8"), img, "t"), rgb)
    assert np.array_equal(decode_image(_image_msg(rgb[:, :, ::-1], "bgr8"), img, "t"), rgb)
    wide = rng.integers(0, 65536, (6, 8), dtype=np.uint16)
    for big in (False, True):
        m = _image_msg(wide.astype(">u2" if big else "<u2"), "mono16", big)
        assert np.array_equal(decode_image(m, img, "t"), (wide >> 8).astype(np.uint8))


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_decode_bayer_gives_the_scene_colours(pattern):
    """A flat colour mosaiced in the ROS pattern demosaics back to that colour (RGB order)."""
    colour = np.array([200, 90, 30], np.uint8)
    index = {"r": 0, "g": 1, "b": 2}
    mosaic = np.zeros((8, 8), np.uint8)
    for k, ch in enumerate(pattern):
        mosaic[k // 2 :: 2, k % 2 :: 2] = colour[index[ch]]
    out = decode_image(_image_msg(mosaic, f"bayer_{pattern}8"), "sensor_msgs/msg/Image", "t")
    assert out.shape == (8, 8, 3)
    assert np.abs(out[2:6, 2:6].astype(int) - colour).max() <= 1


def test_decode_compressed_jpeg_and_unknown_format():
    gray = np.tile(np.arange(16, dtype=np.uint8) * 16, (8, 1))
    _, buf = cv2.imencode(".jpg", gray)
    out = decode_image(
        _Msg(format="mono8; jpeg compressed mono8", data=buf.reshape(-1)),
        "sensor_msgs/msg/CompressedImage",
        "t",
    )
    assert out.shape == (8, 16) and np.abs(out.astype(int) - gray).max() < 8
    with pytest.raises(
        ImageError, match=r"t: unsupported CompressedImage format '16UC1; compressedDepth png'"
    ):
        decode_image(
            _Msg(format="16UC1; compressedDepth png", data=buf.reshape(-1)),
            "sensor_msgs/msg/CompressedImage",
            "t",
        )
