"""Calibration files as real rigs write them (issue 17): fixtures written here, each checked
against extrinsics computed independently with numpy from the matrices the test wrote.

Shapes: a camchain-imucam with only T_cam_imu, an OpenVINS chain with T_imu_cam, a 4-camera
chain, an OpenCV XML pair and a JSON storage, a %YAML:1.0 Kalibr file with an OpenVINS name,
cameraMatrix1 keys, a millimetre file, CRLF files, numbers like 4.6e2.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from calq_common.errors import CalibrationError
from calq_datagen.formats import (
    CalibrationWarning,
    detect_format,
    list_cameras,
    load_calibration,
    read_json,
    write_json,
)
from calq_datagen.geometry.calibration import StereoCalibration

K0 = (458.654, 457.296, 367.215, 248.375)
K1 = (457.587, 456.134, 379.999, 255.238)
D0 = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
D1 = (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05)


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation (3, 3) of the rotation vector (rx, ry, rz), radians (Rodrigues, numpy only)."""
    w = np.array([rx, ry, rz], dtype=np.float64)
    th = np.linalg.norm(w)
    if th == 0:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def _T(R: np.ndarray, t: tuple[float, float, float]) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def _rows(M: np.ndarray, indent: str = "  ") -> str:
    return "".join(f"{indent}- [{', '.join(repr(float(v)) for v in row)}]\n" for row in M)


def _camera(
    name: str, K: tuple[float, ...], D: tuple[float, ...], extra: dict[str, np.ndarray]
) -> str:
    text = f"{name}:\n"
    for key, M in extra.items():
        text += f"  {key}:\n{_rows(M, '  ')}"
    return text + (
        "  camera_model: pinhole\n"
        f"  distortion_coeffs: [{', '.join(map(repr, D))}]\n"
        "  distortion_model: radtan\n"
        f"  intrinsics: [{', '.join(map(repr, K))}]\n"
        "  resolution: [752, 480]\n"
        f"  rostopic: /{name}/image_raw\n"
    )


# the rig: IMU -> camera transforms (Kalibr T_cam_imu) of four cameras, 11 cm apart
T_CAM_IMU = [
    _T(_rot(0.01, -0.02, 1.57), (0.065, -0.016, 0.001)),
    _T(_rot(0.012, -0.018, 1.565), (-0.045, -0.016, 0.0012)),
    _T(_rot(-0.01, 0.03, 1.58), (-0.155, -0.010, 0.004)),
    _T(_rot(0.02, 0.01, 1.56), (-0.262, -0.020, -0.002)),
]


def _inv(M: np.ndarray) -> np.ndarray:
    return np.linalg.inv(M)


def _expected(b: int, a: int) -> np.ndarray:
    """T_b_a (cam a -> cam b) from the IMU transforms, numpy only."""
    return T_CAM_IMU[b] @ _inv(T_CAM_IMU[a])


def _assert_extrinsics(calib: StereoCalibration, T: np.ndarray) -> None:
    np.testing.assert_allclose(calib.R_right_left, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(calib.T_right_left, T[:3, 3], atol=1e-12)
    assert calib.baseline_m == pytest.approx(np.linalg.norm(T[:3, 3]), rel=1e-12)


# -- Kalibr camera-IMU chains ----------------------------------------------------------------


def test_camchain_imucam_with_only_T_cam_imu(tmp_path):
    text = _camera("cam0", K0, D0, {"T_cam_imu": T_CAM_IMU[0]})
    text += _camera("cam1", K1, D1, {"T_cam_imu": T_CAM_IMU[1]})
    path = tmp_path / "camchain-imucam-rig.yaml"
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        calib = load_calibration(path)
    _assert_extrinsics(calib, _expected(1, 0))
    assert "T_right_left from cam1.T_cam_imu @ inv(cam0.T_cam_imu)" in calib.source
    assert "T_cam_imu" in json.loads(calib.to_json())["source"]  # the JSON records it
    np.testing.assert_array_equal(calib.K_left, [[K0[0], 0, K0[2]], [0, K0[1], K0[3]], [0, 0, 1]])


def test_openvins_chain_with_T_imu_cam(tmp_path):
    # OpenVINS: T_imu_cam maps camera points into the IMU frame, the inverse of T_cam_imu
    text = "%YAML:1.0\n\n"
    text += _camera("cam0", K0, D0, {"T_imu_cam": _inv(T_CAM_IMU[0])})
    text += _camera("cam1", K1, D1, {"T_imu_cam": _inv(T_CAM_IMU[1])})
    path = tmp_path / "kalibr_imucam_chain.yaml"
    path.write_text(text)
    assert detect_format(path) == "kalibr"
    calib = load_calibration(path)
    T_imu_c0, T_imu_c1 = _inv(T_CAM_IMU[0]), _inv(T_CAM_IMU[1])
    expected = _inv(T_imu_c1) @ T_imu_c0
    np.testing.assert_allclose(calib.T_right_left, expected[:3, 3], atol=1e-12)
    np.testing.assert_allclose(calib.R_right_left, expected[:3, :3], atol=1e-12)
    assert "inv(cam1.T_imu_cam) @ cam0.T_imu_cam" in calib.source


def test_yaml_1_0_kalibr_file_with_an_openvins_name_and_its_folder(tmp_path):
    T10 = _expected(1, 0)
    text = "%YAML:1.0\n---\n"
    text += _camera("cam0", K0, D0, {"T_imu_cam": _inv(T_CAM_IMU[0])})
    text += _camera("cam1", K1, D1, {"T_imu_cam": _inv(T_CAM_IMU[1]), "T_cn_cnm1": T10})
    (tmp_path / "kalibr_imucam_chain.yaml").write_text(text)
    (tmp_path / "estimator_config.yaml").write_text("%YAML:1.0\nuse_stereo: true\nmax_cameras: 2\n")
    for path in (tmp_path / "kalibr_imucam_chain.yaml", tmp_path):
        assert detect_format(path) == "kalibr"
        with warnings.catch_warnings():
            warnings.simplefilter("error", CalibrationWarning)  # chain and IMU agree
            calib = load_calibration(path)
        _assert_extrinsics(calib, T10)
        assert "from cam1.T_cn_cnm1" in calib.source


def test_chain_and_imu_transforms_that_disagree_warn_and_the_chain_wins(tmp_path):
    chain = _expected(1, 0).copy()
    chain[0, 3] += 0.002  # 2 mm off the camera-IMU answer
    text = _camera("cam0", K0, D0, {"T_cam_imu": T_CAM_IMU[0]})
    text += _camera("cam1", K1, D1, {"T_cam_imu": T_CAM_IMU[1], "T_cn_cnm1": chain})
    path = tmp_path / "camchain-imucam.yaml"
    path.write_text(text)
    with pytest.warns(CalibrationWarning, match=r"disagree by 2\.000 mm .* using cam1\.T_cn_cnm1"):
        calib = load_calibration(path)
    _assert_extrinsics(calib, chain)


# -- rigs with more cameras ------------------------------------------------------------------


@pytest.fixture
def four_cameras(tmp_path) -> Path:
    text = _camera("cam0", K0, D0, {})
    for n in (1, 2, 3):
        text += _camera(f"cam{n}", K1, D1, {"T_cn_cnm1": _expected(n, n - 1)})
    path = tmp_path / "camchain-4.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("cameras", "a", "b", "used"),
    [
        (None, 0, 1, "cam1.T_cn_cnm1"),
        (("cam1", "cam2"), 1, 2, "cam2.T_cn_cnm1"),
        (("cam0", "cam2"), 0, 2, "cam2.T_cn_cnm1 @ cam1.T_cn_cnm1"),
        (("1", "3"), 1, 3, "cam3.T_cn_cnm1 @ cam2.T_cn_cnm1"),
        (("cam3", "cam1"), 3, 1, "inv(cam3.T_cn_cnm1 @ cam2.T_cn_cnm1)"),
    ],
)
def test_four_camera_chain_any_pair(four_cameras, cameras, a, b, used):
    calib = load_calibration(four_cameras, cameras=cameras)
    # independent: the product of the links as written, composed with numpy
    links = {n: _expected(n, n - 1) for n in (1, 2, 3)}
    T = np.eye(4)
    for n in range(min(a, b) + 1, max(a, b) + 1):
        T = links[n] @ T
    T = T if a < b else np.linalg.inv(T)
    _assert_extrinsics(calib, T)
    np.testing.assert_allclose(T, _expected(b, a), atol=1e-12)  # and the rig's own
    assert f"(Kalibr cam{a},cam{b}; T_right_left from {used})" in calib.source
    assert list_cameras(four_cameras) == ("cam0", "cam1", "cam2", "cam3")


def test_unknown_and_repeated_camera_names_are_refused(four_cameras):
    with pytest.raises(
        CalibrationError,
        match=r"\[cameras\]: unknown camera 'cam5', expected "
        r"one of cam0, cam1, cam2, cam3$",
    ):
        load_calibration(four_cameras, cameras=("cam0", "cam5"))
    with pytest.raises(CalibrationError, match=r"\[cameras\]: expected two different cameras"):
        load_calibration(four_cameras, cameras=("cam2", "2"))


def test_kalibr_omni_is_refused_naming_the_supported_models(tmp_path):
    text = _camera("cam0", K0, D0, {}).replace("pinhole", "omni")
    text += _camera("cam1", K1, D1, {"T_cn_cnm1": _expected(1, 0)})
    path = tmp_path / "camchain.yaml"
    path.write_text(text)
    with pytest.raises(
        CalibrationError,
        match=r"\[cam0\.camera_model\]: unsupported camera "
        r"model 'omni' \(calq reads pinhole with radtan, equidistant or none",
    ):
        load_calibration(path)


# -- OpenCV FileStorage: XML, JSON, key aliases ----------------------------------------------

R_LR = _rot(0.003, -0.006, 0.002)
T_LR = np.array([[-0.1201], [0.0012], [0.0021]])
M1 = np.array([[700.5, 0, 320.25], [0, 701.25, 240.5], [0, 0, 1]])
M2 = np.array([[699.75, 0, 318.5], [0, 700.0, 241.0], [0, 0, 1]])
DIST = np.array([[-0.17, 0.031, 0.0004, -0.0002, 0.0]])


def _storage(path: Path, values: dict[str, object]) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in values.items():
        fs.write(key, value)
    fs.release()
    return path


def test_opencv_xml_pair(tmp_path):
    _storage(tmp_path / "intrinsics.xml", {"M1": M1, "D1": DIST, "M2": M2, "D2": DIST})
    _storage(
        tmp_path / "extrinsics.xml", {"R": R_LR, "T": T_LR, "image_width": 640, "image_height": 480}
    )
    for path in (
        tmp_path,
        tmp_path / "intrinsics.xml",
        [tmp_path / "intrinsics.xml", tmp_path / "extrinsics.xml"],
    ):
        assert detect_format(path) == "opencv"
        calib = load_calibration(path)
        np.testing.assert_array_equal(calib.K_left, M1)
        np.testing.assert_array_equal(calib.R_right_left, R_LR)
        np.testing.assert_array_equal(calib.T_right_left, T_LR.ravel())
        assert calib.baseline_m == pytest.approx(float(np.sqrt((T_LR**2).sum())), rel=1e-15)
        assert calib.image_size == (640, 480)


def test_opencv_json_storage_with_cameramatrix_keys(tmp_path):
    path = _storage(
        tmp_path / "stereo.json",
        {
            "cameraMatrix1": M1,
            "distCoeffs1": DIST,
            "cameraMatrix2": M2,
            "distCoeffs2": DIST,
            "R": R_LR,
            "T": T_LR,
            "imageSize": np.array([[640, 480]], dtype=np.int32),
        },
    )
    assert detect_format(path) == "opencv"
    calib = load_calibration(path)
    np.testing.assert_array_equal(calib.K_right, M2)
    np.testing.assert_array_equal(calib.T_right_left, T_LR.ravel())


def test_cameramatrix1_keys_in_yaml(tmp_path):
    path = _storage(
        tmp_path / "stereo_calib.yml",
        {
            "cameraMatrix1": M1,
            "distCoeffs1": DIST,
            "cameraMatrix2": M2,
            "distCoeffs2": DIST,
            "R": R_LR,
            "T": T_LR,
            "image_width": 640,
            "image_height": 480,
        },
    )
    path.write_text(path.read_text().replace("%YAML 1.2\n---\n", "%YAML:1.0\n"))  # OpenCV 3/4
    assert path.read_text().startswith("%YAML:1.0\ncameraMatrix1: !!opencv-matrix")
    assert detect_format(path) == "opencv"
    calib = load_calibration(path)
    np.testing.assert_array_equal(calib.K_left, M1)
    np.testing.assert_array_equal(calib.D_right, DIST.ravel())
    np.testing.assert_array_equal(calib.T_right_left, T_LR.ravel())


def test_missing_opencv_key_lists_the_accepted_names(tmp_path):
    path = _storage(
        tmp_path / "stereo.yml",
        {
            "M1": M1,
            "D1": DIST,
            "D2": DIST,
            "R": R_LR,
            "T": T_LR,
            "image_width": 640,
            "image_height": 480,
        },
    )
    with pytest.raises(
        CalibrationError,
        match=r"stereo\.yml \[M2\]: missing key \(accepted "
        r"names: M2, K2, cameraMatrix2\)$",
    ):
        load_calibration(path)


def test_malformed_xml_is_one_line_naming_the_file(tmp_path):
    path = tmp_path / "intrinsics.xml"
    path.write_text(
        "<?xml version='1.0'?>\n<opencv_storage>\n<M1 type_id='opencv-matrix'>"
        "<rows>3</rows><cols>3</cols><dt>d</dt><data>1 0 0 0 1</data></M1>\n"
        "</opencv_storage>\n"
    )
    _storage(tmp_path / "extrinsics.xml", {"R": R_LR, "T": T_LR})
    with pytest.raises(CalibrationError) as exc:
        load_calibration(tmp_path, image_size=(640, 480))
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


# -- units -----------------------------------------------------------------------------------


def test_millimetre_file(tmp_path):
    T_mm = np.array([[-60.7472], [0.215], [1.31]])  # a 6 cm rig calibrated with mm squares
    path = _storage(
        tmp_path / "stereo.yml",
        {
            "M1": M1,
            "D1": DIST,
            "M2": M2,
            "D2": DIST,
            "R": R_LR,
            "T": T_mm,
            "square_size": 22.5555,
            "image_width": 640,
            "image_height": 480,
        },
    )
    with pytest.warns(CalibrationWarning, match=r"baseline 60\.7\d* m .* --units cm or mm"):
        as_metres = load_calibration(path)
    assert as_metres.baseline_m == pytest.approx(float(np.linalg.norm(T_mm)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        calib = load_calibration(path, units="mm")
    np.testing.assert_allclose(calib.T_right_left, T_mm.ravel() / 1000.0, rtol=1e-15)
    assert calib.baseline_m == pytest.approx(float(np.linalg.norm(T_mm)) / 1000.0, rel=1e-12)
    assert "[units mm, converted to m]" in calib.source
    back = read_json(write_json(tmp_path / "calib.json", calib))
    assert back == calib and "units mm" in back.source  # recorded in the JSON
    cm = load_calibration(path, units="cm")
    np.testing.assert_allclose(cm.T_right_left, T_mm.ravel() / 100.0, rtol=1e-15)
    with pytest.raises(CalibrationError, match=r"\[units\]: unknown unit 'in'"):
        load_calibration(path, units="in")
    with pytest.raises(CalibrationError, match=r"\[units\]: a calq JSON is always in metres"):
        load_calibration(tmp_path / "calib.json", units="mm")


def test_tiny_baseline_warns_naming_the_option(tmp_path):
    path = _storage(
        tmp_path / "stereo.yml",
        {
            "M1": M1,
            "D1": DIST,
            "M2": M2,
            "D2": DIST,
            "R": R_LR,
            "T": T_LR,
            "image_width": 640,
            "image_height": 480,
        },
    )
    with pytest.warns(CalibrationWarning, match=r"implausible .* pass --units m or cm"):
        load_calibration(path, units="mm")  # 0.12 mm


# -- text: CRLF, numbers ---------------------------------------------------------------------


def test_crlf_files(tmp_path):
    text = _camera("cam0", K0, D0, {}) + _camera("cam1", K1, D1, {"T_cn_cnm1": _expected(1, 0)})
    kalibr = tmp_path / "camchain.yaml"
    kalibr.write_bytes(("%YAML:1.0\n" + text).replace("\n", "\r\n").encode())
    _assert_extrinsics(load_calibration(kalibr), _expected(1, 0))
    opencv = _storage(
        tmp_path / "stereo.yml",
        {
            "M1": M1,
            "D1": DIST,
            "M2": M2,
            "D2": DIST,
            "R": R_LR,
            "T": T_LR,
            "image_width": 640,
            "image_height": 480,
        },
    )
    opencv.write_bytes(opencv.read_bytes().replace(b"\n", b"\r\n"))
    assert b"\r\n" in opencv.read_bytes()
    calib = load_calibration(opencv)
    np.testing.assert_array_equal(calib.T_right_left, T_LR.ravel())


def test_numbers_without_a_dot_or_exponent_sign(tmp_path):
    T10 = np.eye(4)
    T10[:3, 3] = (-11006339056724425e-17, 0.000510253673254922, -0.0006164896618526655)
    text = _camera("cam0", K0, D0, {}) + _camera("cam1", K1, D1, {"T_cn_cnm1": T10})
    text = text.replace(repr(K0[0]), "4.6e2").replace(
        "-0.11006339056724425", "-11006339056724425e-17"
    )
    assert "-11006339056724425e-17" in text and "4.6e2" in text
    path = tmp_path / "camchain.yaml"
    path.write_text(text)
    calib = load_calibration(path)
    assert calib.K_left[0, 0] == 460.0
    assert calib.T_right_left[0] == float("-11006339056724425e-17")


# -- zero baseline ---------------------------------------------------------------------------


@pytest.mark.parametrize("t", [(0.0, 0.0, 0.0), (1e-8, 0.0, 0.0)])
def test_zero_baseline_is_refused_at_construction(t):
    with pytest.raises(CalibrationError, match=r"\[T_right_left\]: expected a non-zero baseline"):
        StereoCalibration(M1, DIST.ravel(), M2, DIST.ravel(), np.eye(3), np.array(t), (640, 480))


# -- the pipeline key ------------------------------------------------------------------------


def test_pipeline_units_key(tmp_path):
    from calq_common.errors import ConfigError
    from calq_datagen.run.config import from_dict

    base = {"name": "rig", "d_thr": 0.05, "samples_per_frame": 2}
    plain = from_dict({**base, "source": {"kind": "folder", "root": "x"}})
    assert "units" not in plain.to_json()  # configs without it keep their hash
    cfg = from_dict({**base, "source": {"kind": "folder", "root": "x", "units": "mm"}})
    assert cfg.source.units == "mm" and cfg.source.options()["units"] == "mm"
    assert cfg.config_hash() != plain.config_hash()
    with pytest.raises(ConfigError, match=r"source\.units: expected one of m, cm, mm"):
        from_dict({**base, "source": {"kind": "folder", "root": "x", "units": "in"}})
    # a KITTI source takes units for its calibration file (tests/run/test_config_keys.py);
    # a synthetic one renders its own rig in metres
    kitti = from_dict({**base, "source": {"kind": "kitti", "root": "x", "units": "mm"}})
    assert kitti.source.units == "mm"
    with pytest.raises(ConfigError, match=r"source\.units: not an option of a synthetic source"):
        from_dict({**base, "source": {"kind": "synthetic", "root": "x", "units": "mm"}})
