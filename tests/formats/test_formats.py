"""Calibration readers and writers: real files load, conventions, round trips, detection."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_CALIB, KITTI_DATE, OPENCV_STEREO
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from calq_common.errors import CalibrationError
from calq_datagen.formats import (
    detect_format,
    load_calibration,
    read_json,
    read_kitti_cam_to_cam,
    write_json,
    write_kitti_cam_to_cam,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.transforms import stereo_rectify

pytestmark = pytest.mark.usefixtures("shared_data")

ELP_SIZE = (1280, 720)
_ARRAYS = ("K_left", "D_left", "K_right", "D_right", "R_right_left", "T_right_left")


def _all_real() -> dict[str, StereoCalibration]:
    return {
        "kitti_raw": load_calibration(KITTI_CALIB),
        "kitti_rect": load_calibration(KITTI_CALIB, rectified=True),
        "euroc": load_calibration(EUROC_V101),
        "kalibr": load_calibration(KALIBR_CAMCHAIN),
        "opencv": load_calibration(OPENCV_STEREO, image_size=ELP_SIZE),
    }


def _assert_bitwise_equal(a: StereoCalibration, b: StereoCalibration) -> None:
    assert a == b
    for name in _ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype
        assert np.array_equal(x, y), name
    assert a.image_size == b.image_size and a.distortion_model == b.distortion_model


# -- smoke and shapes ---------------------------------------------------------------------------


def test_every_real_calibration_loads_with_valid_shapes():
    for name, c in _all_real().items():
        assert c.K_left.shape == (3, 3) and c.K_right.shape == (3, 3), name
        assert c.R_right_left.shape == (3, 3) and c.T_right_left.shape == (3,), name
        assert c.source, name


# -- golden numbers -----------------------------------------------------------------------------


def test_kitti_raw_02_03_golden():
    c = read_kitti_cam_to_cam(KITTI_CALIB)
    assert c.baseline_m == pytest.approx(0.5327, abs=1e-3)
    assert c.image_size == (1392, 512)
    assert c.distortion_model == "radtan"
    assert c.K_left[0, 0] == 959.791 and c.K_right[0, 0] == 903.7596
    np.testing.assert_array_equal(
        c.D_left, [-0.3691481, 0.1968681, 0.001353473, 0.0005677587, -0.06770705]
    )
    assert c.T_right_left[0] == pytest.approx(-0.53260, abs=1e-5)  # right camera on the right
    assert c.rotation_angle_deg == pytest.approx(1.7074, abs=1e-3)
    assert "calib_cam_to_cam.txt" in c.source and "02,03" in c.source and "raw" in c.source


def test_kitti_rectified_uses_p_rect():
    c = load_calibration(KITTI_CALIB, rectified=True)
    assert c.image_size == (1242, 375)
    np.testing.assert_array_equal(c.R_right_left, np.eye(3))
    np.testing.assert_array_equal(c.D_left, np.zeros(5))
    assert c.K_left[0, 0] == 721.5377 and c.K_left[0, 2] == 609.5593
    # (P_rect_03[0, 3] - P_rect_02[0, 3]) / fx, along x only
    assert c.T_right_left[0] == pytest.approx((-339.5242 - 44.85728) / 721.5377, rel=1e-12)
    assert c.T_right_left[0] == pytest.approx(-0.5327, abs=1e-3)
    assert c.T_right_left[1] == 0.0 and c.T_right_left[2] == 0.0
    assert "rectified" in c.source


def test_kitti_camera_pair_is_selectable():
    grey = load_calibration(KITTI_CALIB, cameras=("00", "01"))
    assert grey.K_left[0, 0] == 984.2439 and grey.image_size == (1392, 512)
    # camera 00 is the reference (R_00 = I), so T = T_01 - R_01 @ T_00 ~ T_01
    assert grey.baseline_m == pytest.approx(0.5372, abs=1e-3)
    assert load_calibration(KITTI_CALIB, cameras=("2", "3")) == load_calibration(KITTI_CALIB)
    assert load_calibration(KITTI_DATE) == load_calibration(KITTI_CALIB)  # a folder works too


def test_euroc_v1_01_easy_golden():
    c = load_calibration(EUROC_V101)
    assert c.baseline_m == pytest.approx(0.1101, abs=1e-4)
    assert c.image_size == (752, 480) and c.distortion_model == "radtan"
    np.testing.assert_array_equal(
        c.K_left, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]]
    )
    assert c.D_right.tolist() == [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
    assert c.T_right_left[0] == pytest.approx(-0.11007, abs=1e-5)
    assert c.rotation_angle_deg == pytest.approx(0.8184, abs=1e-3)
    # the mav0 folder and a sensor.yaml path give the same calibration
    assert load_calibration(EUROC_V101 / "mav0") == c
    assert load_calibration(EUROC_V101 / "mav0" / "cam1" / "sensor.yaml") == c


def test_kalibr_camchain_equidistant_golden():
    c = load_calibration(KALIBR_CAMCHAIN)
    assert c.distortion_model == "equidistant" and c.D_left.shape == (4,)
    assert c.image_size == (752, 480)
    assert c.K_right[0, 0] == 459.6820431465863
    assert c.T_right_left[0] == -0.11006339056724425
    assert c.baseline_m == pytest.approx(0.11007, abs=1e-4)


def test_kalibr_and_euroc_describe_the_same_rig():
    kalibr, euroc = load_calibration(KALIBR_CAMCHAIN), load_calibration(EUROC_V101)
    assert abs(kalibr.baseline_m - euroc.baseline_m) / euroc.baseline_m < 0.01
    cosine = kalibr.T_right_left @ euroc.T_right_left / (kalibr.baseline_m * euroc.baseline_m)
    assert cosine > 0.9999
    assert abs(kalibr.rotation_angle_deg - euroc.rotation_angle_deg) < 0.05


def test_opencv_pair_with_explicit_size():
    c = load_calibration(OPENCV_STEREO, image_size=ELP_SIZE)
    assert c.image_size == ELP_SIZE and c.distortion_model == "radtan"
    assert c.D_left.shape == (14,) and c.D_left[7] == 9.5655643768722556e-02
    assert c.K_left[0, 0] == c.K_right[0, 0] == 8.6556379449979477e02
    assert c.T_right_left.tolist() == [
        -2.4560713608781235e00,
        -3.6360962927344362e-03,
        5.1306285045626683e-02,
    ]
    assert c.baseline_m == pytest.approx(2.45661, abs=1e-5)  # unit of the square size
    pair = (OPENCV_STEREO / "intrinsics.yml", OPENCV_STEREO / "extrinsics.yml")
    assert load_calibration(pair, image_size=ELP_SIZE) == c
    assert load_calibration(list(pair), image_size=ELP_SIZE) == c
    assert load_calibration(pair[0], image_size=ELP_SIZE) == c  # sibling found


def test_opencv_without_size_is_an_error_not_a_guess():
    with pytest.raises(CalibrationError, match=r"intrinsics\.yml \[image_size\]"):
        load_calibration(OPENCV_STEREO)


def _single_opencv_file(tmp_path: Path, extra: str = "") -> Path:
    intr = (OPENCV_STEREO / "intrinsics.yml").read_text()
    extr = (OPENCV_STEREO / "extrinsics.yml").read_text().replace("%YAML:1.0\n", "", 1)
    path = tmp_path / "stereo.yml"
    path.write_text(intr + extr + extra)
    return path


def test_opencv_single_file_with_recorded_size(tmp_path):
    path = _single_opencv_file(tmp_path, "image_width: 1280\nimage_height: 720\n")
    assert detect_format(path) == "opencv"
    c = load_calibration(path)
    assert c.image_size == ELP_SIZE
    assert c == load_calibration(OPENCV_STEREO, image_size=ELP_SIZE)
    assert load_calibration(path, image_size=ELP_SIZE) == c
    with pytest.raises(CalibrationError, match=r"stereo\.yml \[image_width\].*640x480"):
        load_calibration(path, image_size=(640, 480))


def _opencv_matrix(name: str, M: np.ndarray) -> str:
    rows, cols = M.shape
    data = ", ".join(repr(float(v)) for v in M.reshape(-1))
    header = f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n"
    return header + f"   data: [ {data} ]\n"


def test_opencv_image_size_as_list_and_fisheye_model(tmp_path):
    kalibr = load_calibration(KALIBR_CAMCHAIN)
    intr = "%YAML:1.0\nimageSize: [ 752, 480 ]\ndistortion_model: fisheye\n"
    intr += _opencv_matrix("M1", kalibr.K_left) + _opencv_matrix("M2", kalibr.K_right)
    intr += "D1: [ " + ", ".join(repr(v) for v in kalibr.D_left.tolist()) + " ]\n"
    intr += "D2: [ " + ", ".join(repr(v) for v in kalibr.D_right.tolist()) + " ]\n"
    intr += _opencv_matrix("R", kalibr.R_right_left)
    intr += _opencv_matrix("T", kalibr.T_right_left.reshape(3, 1))
    path = tmp_path / "fisheye.yml"
    path.write_text(intr)
    c = load_calibration(path)
    assert c.distortion_model == "equidistant" and c.image_size == (752, 480)
    _assert_bitwise_equal(c, kalibr)


# -- conventions with synthetic ground truth ----------------------------------------------------


def _rot(rng: np.random.Generator) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(rng.normal(0, 0.05, 3))[0]


def _kitti_line(key: str, values) -> str:
    return f"{key}: " + " ".join(repr(float(v)) for v in np.ravel(values)) + "\n"


def test_kitti_reader_maps_left_points_into_the_right_camera(tmp_path):
    rng = np.random.default_rng(3)
    R_a, R_b = _rot(rng), _rot(rng)
    T_a, T_b = np.array([0.06, 0.0, 0.002]), np.array([-0.47, 0.005, -0.005])
    K = [[900.0, 0, 690], [0, 900.0, 250], [0, 0, 1]]
    text = "calib_time: 09-Jan-2012 13:57:47\n"
    for cam, R, T in (("02", R_a, T_a), ("03", R_b, T_b)):
        text += _kitti_line(f"S_{cam}", [1392, 512]) + _kitti_line(f"K_{cam}", K)
        text += _kitti_line(f"D_{cam}", [0.0] * 5) + _kitti_line(f"R_{cam}", R)
        text += _kitti_line(f"T_{cam}", T)
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(text)
    c = load_calibration(path)
    X_ref = rng.normal(0, 5, (10, 3))
    x_left, x_right = X_ref @ R_a.T + T_a, X_ref @ R_b.T + T_b
    np.testing.assert_allclose(x_left @ c.R_right_left.T + c.T_right_left, x_right, atol=1e-12)


def test_euroc_reader_maps_left_points_into_the_right_camera(tmp_path):
    rng = np.random.default_rng(4)
    poses = []
    for cam in ("cam0", "cam1"):
        T_BS = np.eye(4)
        T_BS[:3, :3], T_BS[:3, 3] = _rot(rng), rng.normal(0, 0.1, 3)
        poses.append(T_BS)
        folder = tmp_path / "seq" / "mav0" / cam
        folder.mkdir(parents=True)
        text = (EUROC_V101 / "mav0" / cam / "sensor.yaml").read_text()
        start = text.index("  data: [")
        stop = text.index("]", start) + 1
        data = ", ".join(repr(float(v)) for v in T_BS.reshape(-1))
        (folder / "sensor.yaml").write_text(text[:start] + f"  data: [{data}]" + text[stop:])
    c = load_calibration(tmp_path / "seq")
    X_body = rng.normal(0, 3, (10, 3))

    def to_cam(T_BS: np.ndarray, X: np.ndarray) -> np.ndarray:  # body -> camera
        return (X - T_BS[:3, 3]) @ T_BS[:3, :3]

    x_left, x_right = to_cam(poses[0], X_body), to_cam(poses[1], X_body)
    np.testing.assert_allclose(x_left @ c.R_right_left.T + c.T_right_left, x_right, atol=1e-12)


# -- round trips ------------------------------------------------------------------------------


def test_json_round_trip_is_exact(tmp_path):
    for name, c in _all_real().items():
        path = write_json(tmp_path / f"{name}.json", c)
        back = read_json(path)
        _assert_bitwise_equal(back, c)
        assert back.source == c.source
        assert back.to_json() == c.to_json()
        assert load_calibration(path) == c  # detected as JSON
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.json" for n in _all_real())


def test_json_without_source_takes_the_path(tmp_path):
    c = load_calibration(EUROC_V101)
    path = tmp_path / "calib"  # no suffix: detected by content
    path.write_text(c.to_json(include_source=False))
    back = load_calibration(path)
    assert back == c and back.source == str(path)


@pytest.mark.parametrize("name", ["kitti_raw", "euroc", "opencv"])
def test_kitti_writer_reader_round_trip_is_exact(tmp_path, name):
    c = _all_real()[name]
    path = write_kitti_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", c)
    assert [p.name for p in tmp_path.iterdir()] == ["calib_cam_to_cam.txt"]
    _assert_bitwise_equal(read_kitti_cam_to_cam(path), c)
    assert load_calibration(tmp_path) == c


def test_kitti_writer_writes_the_full_layout_with_consistent_rectification(tmp_path):
    c = load_calibration(EUROC_V101)
    path = write_kitti_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", c, cameras=("00", "01"))
    keys = [line.split(":")[0] for line in path.read_text().splitlines()]
    per_cam = ["S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect"]
    assert keys == ["calib_time"] + [f"{k}_{cam}" for cam in ("00", "01") for k in per_cam]
    lines = dict(line.split(": ", 1) for line in path.read_text().splitlines())
    assert lines["K_00"].split()[0] == "4.586540e+02"  # KITTI's %e look, exact digits
    np.testing.assert_array_equal(np.array(lines["R_00"].split(), float), np.eye(3).ravel())
    for cam in ("00", "01"):
        R_rect = np.array(lines[f"R_rect_{cam}"].split(), float).reshape(3, 3)
        np.testing.assert_allclose(R_rect @ R_rect.T, np.eye(3), atol=1e-12)
    rect = load_calibration(path, cameras=("00", "01"), rectified=True)
    assert rect.image_size == c.image_size
    assert rect.baseline_m == pytest.approx(c.baseline_m, rel=1e-9)
    assert rect.T_right_left[0] < 0
    assert load_calibration(path, cameras=("00", "01")) == c


def test_kitti_writer_is_atomic(tmp_path, monkeypatch):
    import calq_datagen.formats.kitti as kitti

    c = load_calibration(KITTI_CALIB)
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text("previous content\n")
    calls = {"n": 0}

    def failing(v: float) -> str:
        calls["n"] += 1
        if calls["n"] > 20:
            raise RuntimeError("disk full (simulated)")
        return repr(float(v))

    monkeypatch.setattr(kitti, "format_float", failing)
    with pytest.raises(RuntimeError, match="simulated"):
        write_kitti_cam_to_cam(path, c)
    assert path.read_text() == "previous content\n"
    assert [p.name for p in tmp_path.iterdir()] == ["calib_cam_to_cam.txt"]


def test_writers_report_unwritable_paths(tmp_path):
    c = load_calibration(KITTI_CALIB)
    missing = tmp_path / "no_such_folder" / "calib_cam_to_cam.txt"
    with pytest.raises(CalibrationError, match="no_such_folder"):
        write_kitti_cam_to_cam(missing, c)
    with pytest.raises(CalibrationError, match="no_such_folder"):
        write_json(tmp_path / "no_such_folder" / "c.json", c)
    assert list(tmp_path.iterdir()) == []


def test_kitti_writer_refuses_equidistant(tmp_path):
    with pytest.raises(CalibrationError, match=r"\[distortion_model\].*radial-tangential"):
        write_kitti_cam_to_cam(tmp_path / "c.txt", load_calibration(KALIBR_CAMCHAIN))
    assert list(tmp_path.iterdir()) == []


# -- detection and options ----------------------------------------------------------------------


def test_detect_format_by_layout_name_and_content(tmp_path):
    assert detect_format(KITTI_CALIB) == "kitti"
    assert detect_format(KITTI_DATE) == "kitti"
    assert detect_format(EUROC_V101) == "euroc"
    assert detect_format(EUROC_V101 / "mav0") == "euroc"
    assert detect_format(KALIBR_CAMCHAIN) == "kalibr"
    assert detect_format(OPENCV_STEREO) == "opencv"
    for src, name, fmt in (
        (KITTI_CALIB, "kitti.txt", "kitti"),
        (KALIBR_CAMCHAIN, "chain.yaml", "kalibr"),
        (EUROC_V101 / "mav0" / "cam0" / "sensor.yaml", "cam0.yaml", "euroc"),
        (OPENCV_STEREO / "intrinsics.yml", "left_right.yml", "opencv"),
    ):
        shutil.copy(src, tmp_path / name)
        assert detect_format(tmp_path / name) == fmt, name
    (tmp_path / "notes.txt").write_text("hello: world\n")
    with pytest.raises(CalibrationError, match=r"notes\.txt: unrecognised"):
        detect_format(tmp_path / "notes.txt")
    (tmp_path / "empty_folder").mkdir()
    with pytest.raises(CalibrationError, match="empty_folder: folder holds no known"):
        load_calibration(tmp_path / "empty_folder")


def test_explicit_format_overrides_detection(tmp_path):
    shutil.copy(KALIBR_CAMCHAIN, tmp_path / "rig.txt")
    assert load_calibration(tmp_path / "rig.txt", format="kalibr") == load_calibration(
        KALIBR_CAMCHAIN
    )
    with pytest.raises(CalibrationError, match=r"rig\.txt: line 3: expected 'KEY: numbers'"):
        load_calibration(tmp_path / "rig.txt", format="kitti")


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"format": "matlab"}, "format"),
        ({"rectified": True}, "rectified"),
        ({"cameras": ("00", "01")}, "cameras"),
        ({"image_size": (640, 480)}, "image_size"),
    ],
)
def test_options_that_do_not_fit_the_format_are_errors(kwargs, key):
    with pytest.raises(CalibrationError, match=rf"\[{key}\]") as exc:
        load_calibration(EUROC_V101, **kwargs)
    assert "\n" not in str(exc.value)


def test_bad_camera_pairs_are_errors():
    for cameras in (("02", "02"), ("02",), ("a", "b")):
        with pytest.raises(CalibrationError, match=r"\[cameras\]"):
            load_calibration(KITTI_CALIB, cameras=cameras)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match=r"\[K_04\]: missing key"):
        load_calibration(KITTI_CALIB, cameras=("02", "04"))


# -- property: any radial-tangential calibration survives both writers exactly --------------------


@st.composite
def _calibrations(draw) -> StereoCalibration:
    import cv2

    finite = {"allow_nan": False, "allow_infinity": False}

    # realistic rigs: landscape images, fields of view up to about 90 degrees
    width = draw(st.integers(64, 4096))
    height = int(width * draw(st.floats(0.25, 1.0, **finite))) + 1

    def intrinsics() -> np.ndarray:
        fx, fy = (draw(st.floats(0.5, 2.0, **finite)) * width for _ in range(2))
        cx = draw(st.floats(0.4, 0.6, **finite)) * width
        cy = draw(st.floats(0.4, 0.6, **finite)) * height
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def distortion() -> np.ndarray:  # realistic magnitudes: stereoRectify must converge
        k = draw(st.lists(st.floats(-0.2, 0.2, **finite), min_size=n, max_size=n))
        D = np.array(k) * (np.arange(n) < 2) + np.array(k) * 0.01 * (np.arange(n) >= 2)
        return D

    n = draw(st.sampled_from([4, 5, 8, 14]))
    rvec = np.array(draw(st.lists(st.floats(-0.1, 0.1, **finite), min_size=3, max_size=3)))
    baseline = draw(st.floats(0.05, 1.0, **finite))  # a horizontal rig, right camera on the right
    off_axis = draw(st.lists(st.floats(-0.05, 0.05, **finite), min_size=2, max_size=2))
    T = baseline * np.array([-1.0, *off_axis])
    calib = StereoCalibration(
        K_left=intrinsics(),
        D_left=distortion(),
        K_right=intrinsics(),
        D_right=distortion(),
        R_right_left=cv2.Rodrigues(rvec)[0],
        T_right_left=T,
        image_size=(width, height),
        source="synthetic",
    )
    # a wide lens with strong barrel distortion may not rectify at all (the KITTI writer refuses
    # it, tested below): such rigs are not round-trip examples. Which draws come up depends on
    # the constants of the modules imported before (hypothesis samples them), so filter here.
    rect = stereo_rectify(calib, 0.0)
    assume(all(bool(np.all(np.isfinite(m))) for m in (rect.R1, rect.R2, rect.P1, rect.P2)))
    return calib


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(calib=_calibrations())
def test_random_calibrations_round_trip_exactly(calib, tmp_path):
    _assert_bitwise_equal(read_json(write_json(tmp_path / "c.json", calib)), calib)
    path = write_kitti_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", calib, cameras=("04", "05"))
    _assert_bitwise_equal(read_kitti_cam_to_cam(path, cameras=("04", "05")), calib)
    rect = read_kitti_cam_to_cam(path, cameras=("04", "05"), rectified=True)
    assert rect.baseline_m == pytest.approx(calib.baseline_m, rel=1e-9)


def test_kitti_writer_refuses_a_calibration_it_cannot_rectify(tmp_path):
    K_left = np.array([[100.0, 0, 100], [0, 100.0, 263], [0, 0, 1]])
    K_right = np.array([[100.0, 0, 10], [0, 100.0, 10], [0, 0, 1]])
    calib = StereoCalibration(
        K_left, np.array([0, 0, 0, 0.5]), K_right, np.zeros(4), np.eye(3), [-1.0, 0, 0], (64, 64)
    )
    with pytest.raises(CalibrationError, match=r"\[P_rect_02\]: cv2.stereoRectify gave non-finite"):
        write_kitti_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", calib)
    assert list(tmp_path.iterdir()) == []


def test_euroc_sensor_yaml_with_opencv_directive_loads(tmp_path):
    # Kimera-VIO's copies of these files start with "%YAML:1.0", which is not YAML 1.1
    for cam in ("cam0", "cam1"):
        (tmp_path / "mav0" / cam).mkdir(parents=True)
        text = (EUROC_V101 / "mav0" / cam / "sensor.yaml").read_text()
        (tmp_path / "mav0" / cam / "sensor.yaml").write_text("%YAML:1.0\n" + text)
    assert load_calibration(tmp_path) == load_calibration(EUROC_V101)
