"""The corrected calibration in the input's own format (``estimate --out-calib``): each copy
reads back, with calq's reader of its format, as ``R' = dR R``, ``T' = T + (0, t_y, t_z)``, with
everything else (intrinsics, distortion, size, the other cameras) unchanged and the note in it;
an unwritable output is one line, exit 2; end to end on a KITTI raw calibration."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_SHARED, OPENCV_STEREO, SHARED_DATA

from calq_check.estimate import Estimate
from calq_check.reference import corrected_calibration, write_corrected
from calq_datagen.formats import load_calibration, read_json
from calq_datagen.formats.kitti import parse_cam_to_cam
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import rotation_xyz
from calq_datagen.geometry.transforms import stereo_rectify

KITTI_RAW = KITTI_SHARED / "2011_09_26" / "calib_cam_to_cam.txt"
KITTI_EXTRACT = KITTI_SHARED / "2011_09_26" / "2011_09_26_drive_0048_extract"
ODOMETRY_1 = SHARED_DATA / "kitti_odometry" / "KITTI_sequence_1" / "calib.txt"
OPENCV_SIZE = (640, 480)
# the drift of section 3: t_x t_y t_z alpha beta gamma (metres, radians)
D = np.array([0.0, 1.5e-3, -2.5e-3, 1.1e-3, -0.7e-3, 2.3e-3])


def _estimate(d: np.ndarray = D) -> Estimate:
    return Estimate(
        frames=3,
        matches=4321,
        reference=True,
        drift={},
        sigma={},
        labels={},
        verdict="valid",
        reasons=[],
        d=d,
    )


def _load(path: Path, **kw) -> StereoCalibration:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning: chain and IMU transforms still agree
        return load_calibration(path, **kw)


def _corrected(tmp_path: Path, source: Path, fmt: str, **kw) -> tuple:
    """The stored, the expected corrected and the written files' calibrations."""
    calib = _load(source, **kw)
    fixed = corrected_calibration(calib, _estimate())
    written = write_corrected(tmp_path / "fixed.json", fixed, fmt, source)
    return calib, fixed, written


def _check_extrinsics(back: StereoCalibration, calib: StereoCalibration) -> None:
    dR = rotation_xyz(*D[3:])
    assert np.abs(back.R_right_left - dR @ calib.R_right_left).max() < 1e-12
    assert np.abs(back.T_right_left - (calib.T_right_left + D[:3])).max() < 1e-12
    for name in ("K_left", "K_right", "D_left", "D_right"):
        assert np.array_equal(getattr(back, name), getattr(calib, name)), name
    assert back.image_size == calib.image_size
    assert back.distortion_model == calib.distortion_model


def _check_note(text: str) -> None:
    assert "corrected by calq-check estimate" in text
    assert "from 3 frames, 4321 matches" in text
    assert f"gamma {np.degrees(D[5]):+.6f} deg" in text and "t_y +0.0015 m" in text


def test_the_note_says_what_changed_by_how_much_and_from_what() -> None:
    calib = StereoCalibration(
        K_left=np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]]),
        D_left=np.zeros(5),
        K_right=np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]]),
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([-0.5, 0.0, 0.0]),
        image_size=(640, 480),
        source="rig.json",
    )
    fixed = corrected_calibration(calib, _estimate())
    _check_note(fixed.source)
    assert fixed.source.startswith("rig.json corrected") and "t_x unchanged" in fixed.source
    alone = corrected_calibration(
        calib, Estimate(1, 900, False, {}, {}, {}, "valid", [], d=D * [1, 1, 1, 1, 0, 1])
    )
    assert "from 1 frame, 900" in alone.source and "beta 0 (needs a reference)" in alone.source


# -- each format --------------------------------------------------------------------------------


@pytest.mark.usefixtures("shared_data")
def test_kitti_raw_changes_the_right_cameras_lines_only(tmp_path: Path) -> None:
    calib, _, written = _corrected(tmp_path, KITTI_RAW, "kitti")
    assert [p.name for p in written] == ["fixed.json", "fixed.calib_cam_to_cam.txt"]
    back = _load(written[1])
    _check_extrinsics(back, calib)
    old = parse_cam_to_cam(KITTI_RAW.read_text(), KITTI_RAW)
    new = parse_cam_to_cam(written[1].read_text(), written[1])
    assert set(new) - set(old) == {"calq_note"}
    assert {k for k in old if old[k] != new[k]} == {"R_03", "T_03"}
    _check_note(new["calq_note"])
    for pair in (("00", "01"), ("00", "02"), ("01", "02")):
        assert _load(written[1], cameras=pair) == _load(KITTI_RAW, cameras=pair)
    assert _load(written[1], rectified=True) == _load(KITTI_RAW, rectified=True)


@pytest.mark.usefixtures("shared_data")
def test_kitti_raw_with_another_left_camera_keeps_its_place(tmp_path: Path) -> None:
    """Pair 00/01 (left the reference) and 01/03 (left not the reference, R_01 rounded to 7
    digits): the right camera's lines carry the correction exactly either way."""
    from calq_datagen.formats.kitti import write_kitti_corrected

    for pair in (("00", "01"), ("01", "03")):
        calib = _load(KITTI_RAW, cameras=pair)
        fixed = corrected_calibration(calib, _estimate())
        out = write_kitti_corrected(tmp_path / "c.txt", KITTI_RAW, fixed, "note", cameras=pair)
        _check_extrinsics(_load(out, cameras=pair), calib)
        assert _load(out, cameras=("00", "02")) == _load(KITTI_RAW, cameras=("00", "02"))


@pytest.mark.usefixtures("shared_data")
def test_kalibr_changes_cam1_and_keeps_the_imu_transforms_agreeing(tmp_path: Path) -> None:
    calib, _, written = _corrected(tmp_path, KALIBR_CAMCHAIN, "kalibr")
    assert [p.name for p in written] == ["fixed.json", "fixed.camchain.yaml"]
    _check_extrinsics(_load(written[1]), calib)  # warnings are errors: the IMU agrees
    old = yaml.safe_load(KALIBR_CAMCHAIN.read_text())
    new = yaml.safe_load(written[1].read_text())
    assert new["cam0"] == old["cam0"]
    changed = {k for k in old["cam1"] if old["cam1"][k] != new["cam1"][k]}
    assert changed == {"T_cn_cnm1", "T_cam_imu"} and set(new) == set(old)
    text = written[1].read_text()
    _check_note(text.splitlines()[0])
    assert text.startswith("# ") and "cam1.T_cn_cnm1, cam1.T_cam_imu changed" in text


def _chain(cams: int) -> dict:
    rng = np.random.default_rng(3)
    chain = {}
    for i in range(cams):
        cam = {
            "camera_model": "pinhole",
            "intrinsics": [450.0 + i, 451.0, 320.0, 240.0],
            "distortion_model": "radtan",
            "distortion_coeffs": [-0.1, 0.01, 0.001, -0.002],
            "resolution": [640, 480],
        }
        if i:
            T = np.eye(4)
            T[:3, :3] = rotation_xyz(*rng.uniform(-0.02, 0.02, 3))
            T[:3, 3] = [-0.1, 0.002, -0.001]
            cam["T_cn_cnm1"] = T.tolist()
        chain[f"cam{i}"] = cam
    return chain


def test_kalibr_moves_one_camera_of_three_and_keeps_the_others(tmp_path: Path) -> None:
    source = tmp_path / "chain.yaml"
    source.write_text(yaml.safe_dump(_chain(3)))
    from calq_datagen.formats.kalibr import write_kalibr_corrected

    for pair in (("cam0", "cam1"), ("cam1", "cam2"), ("cam2", "cam1")):
        calib = _load(source, cameras=pair)
        fixed = corrected_calibration(calib, _estimate())
        out = write_kalibr_corrected(tmp_path / "c.yaml", source, fixed, "note", cameras=pair)
        _check_extrinsics(_load(out, cameras=pair), calib)
        moved = pair[1]
        still = [c for c in ("cam0", "cam1", "cam2") if c != moved]
        before, after = _load(source, cameras=still), _load(out, cameras=still)
        assert np.abs(after.R_right_left - before.R_right_left).max() < 1e-12
        assert np.abs(after.T_right_left - before.T_right_left).max() < 1e-12


@pytest.mark.usefixtures("shared_data")
def test_euroc_changes_cam1s_t_bs_in_a_mav0_folder(tmp_path: Path) -> None:
    calib, _, written = _corrected(tmp_path, EUROC_V101, "euroc")
    folder = tmp_path / "fixed.mav0"
    assert written[1:] == [folder / "cam0" / "sensor.yaml", folder / "cam1" / "sensor.yaml"]
    for path in (folder, written[1], written[2]):
        _check_extrinsics(_load(path), calib)
    cam0 = (EUROC_V101 / "mav0" / "cam0" / "sensor.yaml").read_text()
    note, rest = written[1].read_text().split("\n", 1)
    assert rest == cam0 and "unchanged (cam0, the reference)" in note
    _check_note(note)
    old = yaml.safe_load((EUROC_V101 / "mav0" / "cam1" / "sensor.yaml").read_text())
    new = yaml.safe_load(written[2].read_text())
    assert {k for k in old if old[k] != new[k]} == {"T_BS"} and set(new) == set(old)
    assert new["T_BS"]["rows"] == 4 and len(new["T_BS"]["data"]) == 16
    _check_note(written[2].read_text().splitlines()[0])


@pytest.mark.usefixtures("shared_data")
def test_opencv_writes_a_filestorage_copy(tmp_path: Path) -> None:
    calib, _, written = _corrected(tmp_path, OPENCV_STEREO, "opencv", image_size=OPENCV_SIZE)
    assert [p.name for p in written] == ["fixed.json", "fixed.yml"]
    _check_extrinsics(_load(written[1]), calib)
    _check_note(written[1].read_text())


@pytest.mark.usefixtures("shared_data")
def test_a_kitti_odometry_rig_gets_the_json_alone(tmp_path: Path) -> None:
    """A rectified rig's P rows hold R = I: a rotation cannot be said in them."""
    from calq_datagen.formats.corrected import JSON_ONLY

    calib, _, written = _corrected(tmp_path, ODOMETRY_1, "kitti_odometry")
    assert [p.name for p in written] == ["fixed.json"] and "rectified rig" in JSON_ONLY[
        "kitti_odometry"
    ]
    back = read_json(written[0])
    _check_extrinsics(back, calib)
    _check_note(back.source)


# -- through the CLI ----------------------------------------------------------------------------


def _run(capsys, *args: str) -> tuple[int, str, str]:
    from calq_check.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def _kitti_estimate(capsys, out_calib: Path) -> tuple[int, str, str]:
    frame = "0000000005.png"
    return _run(
        capsys,
        "estimate",
        "--calib",
        str(KITTI_RAW),
        "--left",
        str(KITTI_EXTRACT / "image_02" / "data" / frame),
        "--right",
        str(KITTI_EXTRACT / "image_03" / "data" / frame),
        "--json",
        "--out-calib",
        str(out_calib),
    )


@pytest.mark.usefixtures("shared_data")
def test_estimate_on_kitti_raw_writes_both_files_that_rectify_alike(tmp_path: Path, capsys):
    code, out, err = _kitti_estimate(capsys, tmp_path / "fixed.json")
    assert code == 0, err
    doc = json.loads(out)
    assert [Path(p).name for p in doc["out_calib"]] == ["fixed.json", "fixed.calib_cam_to_cam.txt"]
    from_json = read_json(tmp_path / "fixed.json")
    from_kitti = _load(tmp_path / "fixed.calib_cam_to_cam.txt")
    assert np.abs(from_kitti.R_right_left - from_json.R_right_left).max() < 1e-12
    assert np.abs(from_kitti.T_right_left - from_json.T_right_left).max() < 1e-12
    assert from_kitti == _load(KITTI_RAW).with_extrinsics(
        from_kitti.R_right_left, from_kitti.T_right_left
    )
    a, b = stereo_rectify(from_json, 0.0), stereo_rectify(from_kitti, 0.0)
    for name in ("R1", "R2", "P1", "P2"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9), name
    drift = doc["drift"]
    dR = rotation_xyz(drift["alpha"], 0.0, drift["gamma"])
    assert np.abs(from_json.R_right_left - dR @ _load(KITTI_RAW).R_right_left).max() < 1e-12
    assert f"from 1 frame, {doc['matches']} matches" in from_json.source


@pytest.mark.usefixtures("shared_data")
@pytest.mark.parametrize("where", ["no folder", "copy blocked"])
def test_an_unwritable_output_is_one_line_exit_2(tmp_path: Path, capsys, where: str) -> None:
    if where == "no folder":
        out, named = tmp_path / "no" / "such" / "fixed.json", "fixed.json: cannot write"
    else:
        (tmp_path / "fixed.calib_cam_to_cam.txt").mkdir()  # a folder where the copy goes
        out, named = tmp_path / "fixed.json", "fixed.calib_cam_to_cam.txt"
    code, _, err = _kitti_estimate(capsys, out)
    assert code == 2 and named in err and "cannot write" in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
