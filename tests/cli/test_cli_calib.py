"""``calq-datagen calib show``: summaries, JSON output, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_CALIB, KITTI_DATE, OPENCV_STEREO, REPO_ROOT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "formats"))  # the shared corpus
from test_formats_malformed import CORPUS, build_case

import calq_datagen.cli.calib  # noqa: F401  (registers the calib group on cli)
from calq_common.cli import run_cli
from calq_datagen.cli import cli
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.calibration import StereoCalibration

pytestmark = pytest.mark.usefixtures("shared_data")

EXE = REPO_ROOT / ".venv" / "bin" / "calq-datagen"


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    """Run the CLI in-process as ``calq_datagen.cli.main`` does (through run_cli), with only the
    calib verbs registered; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        run_cli(cli, args)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def _assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("calq-datagen"), err
    assert "error:" in lines[0] and "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, err)


def test_show_kitti_raw_prints_the_summary(capsys):
    code, out, err = _run(["calib", "show", str(KITTI_CALIB)], capsys)
    assert code == 0 and err == ""
    assert "image size:       1392x512 px" in out
    assert "distortion model: radtan" in out
    assert "left fx=959.791 fy=956.925, right fx=903.760 fy=901.965 px" in out
    assert "baseline:         0.5327 m" in out
    assert "rotation angle:   1.7074 deg" in out


def test_show_kitti_rectified_and_camera_pair(capsys):
    code, out, _ = _run(
        ["calib", "show", str(KITTI_DATE), "--rectified-calib", "--cameras", "00,01"], capsys
    )
    assert code == 0
    assert "1242x375 px" in out and "rotation angle:   0.0000 deg" in out
    assert "baseline:         0.5372 m" in out and "cameras 00,01, rectified" in out


def test_show_euroc_kalibr_and_opencv(capsys):
    code, out, _ = _run(["calib", "show", str(EUROC_V101)], capsys)
    assert code == 0 and "baseline:         0.1101 m" in out and "752x480 px" in out
    code, out, _ = _run(["calib", "show", str(KALIBR_CAMCHAIN), "--format", "kalibr"], capsys)
    assert code == 0 and "distortion model: equidistant (4 + 4 coefficients)" in out
    code, out, _ = _run(["calib", "show", str(OPENCV_STEREO), "--image-size", "1280x720"], capsys)
    assert code == 0 and "1280x720 px" in out and "radtan (14 + 14 coefficients)" in out
    pair = [str(OPENCV_STEREO / "intrinsics.yml"), str(OPENCV_STEREO / "extrinsics.yml")]
    code, out2, _ = _run(["calib", "show", *pair, "--image-size", "1280x720"], capsys)
    assert code == 0 and out2.splitlines()[1:] == out.splitlines()[1:]


def test_show_json_is_the_whole_calibration(capsys):
    code, out, _ = _run(["calib", "show", str(EUROC_V101), "--json"], capsys)
    assert code == 0
    shown = StereoCalibration.from_dict(json.loads(out))
    expected = load_calibration(EUROC_V101)
    assert shown == expected and shown.source == expected.source


def test_opencv_without_size_is_one_line_error(capsys):
    code, _, err = _run(["calib", "show", str(OPENCV_STEREO)], capsys)
    _assert_one_line_error(code, err, "intrinsics.yml", "[image_size]", "--image-size")


@pytest.mark.parametrize(
    "args",
    [
        ["--cameras", "2"],
        ["--image-size", "12x"],
        ["--format", "matlab"],
        ["--rectified-calib"],  # EuRoC has no rectified mode
    ],
)
def test_bad_options_are_one_line_errors(args, capsys):
    code, _, err = _run(["calib", "show", str(EUROC_V101), *args], capsys)
    _assert_one_line_error(code, err)


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id) for c in CORPUS])
def test_malformed_corpus_through_the_cli(case, tmp_path, capsys):
    load_path, damaged, kwargs = build_case(case, tmp_path)
    args = ["calib", "show", str(load_path)]
    if "image_size" in kwargs:
        args += ["--image-size", "{}x{}".format(*kwargs["image_size"])]
    code, out, err = _run(args, capsys)
    assert out == ""
    _assert_one_line_error(code, err, str(damaged), f"[{case.key}]")


@pytest.mark.parametrize("defect", ["empty", "garbage", "non_orthonormal", "no_such_path"])
def test_console_script_gives_exit_2_and_one_line(defect, tmp_path):
    if not EXE.exists():
        pytest.skip(f"console script not installed at {EXE}")
    case = next(c for c in CORPUS if c.defect == defect and c.fmt == "kitti")
    load_path, damaged, _ = build_case(case, tmp_path)
    proc = subprocess.run(
        [str(EXE), "calib", "show", str(load_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.stdout == ""
    _assert_one_line_error(proc.returncode, proc.stderr, str(damaged), f"[{case.key}]")


def test_console_script_prints_a_summary():
    if not EXE.exists():
        pytest.skip(f"console script not installed at {EXE}")
    proc = subprocess.run(
        [str(EXE), "calib", "show", str(Path(KITTI_CALIB))],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "baseline:         0.5327 m" in proc.stdout


# -- issue 17: rigs, units, zero baseline --------------------------------------------------------


def _four_camera_chain(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    links = []
    text = ""
    for n in range(4):
        text += (
            f"cam{n}:\n  camera_model: pinhole\n  distortion_model: equidistant\n"
            "  distortion_coeffs: [0.01, -0.002, 0.0003, -0.00004]\n"
            "  intrinsics: [460.0, 459.0, 370.0, 250.0]\n  resolution: [752, 480]\n"
        )
        if n:
            T = np.eye(4)
            T[:3, 3] = (-0.1 * n, 0.001 * n, 0.0)
            links.append(T)
            text += f"  T_cn_cnm1: {T.tolist()}\n"
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    return path, links


def test_show_lists_all_cameras_and_the_transform_of_any_pair(tmp_path, capsys):
    path, links = _four_camera_chain(tmp_path)
    code, out, err = _run(["calib", "show", str(path), "--cameras", "cam0,cam2"], capsys)
    T = links[1] @ links[0]  # cam0 -> cam2, composed independently
    assert code == 0, err
    assert "cameras:          cam0, cam1, cam2, cam3" in out
    assert "T_right_left from cam2.T_cn_cnm1 @ cam1.T_cn_cnm1" in out
    assert f"baseline:         {np.linalg.norm(T[:3, 3]):.4f} m" in out
    code, _, err = _run(["calib", "show", str(path), "--cameras", "cam0,cam7"], capsys)
    _assert_one_line_error(code, err, "unknown camera 'cam7'", "cam0, cam1, cam2, cam3")


def test_show_rectified_says_none_and_units_convert_with_a_one_line_warning(tmp_path, capsys):
    code, out, _ = _run(["calib", "show", str(KITTI_DATE), "--rectified-calib"], capsys)
    assert code == 0 and "distortion model: none (rectified)" in out
    calib = load_calibration(KITTI_CALIB)
    code, out, err = _run(["calib", "show", str(KITTI_CALIB), "--units", "mm"], capsys)
    assert code == 0
    assert f"baseline:         {calib.baseline_m / 1000:.4f} m" in out
    assert len(err.splitlines()) == 1 and err.startswith("warning: ")
    assert "implausible" in err and "--units m or cm" in err
    code, out, _ = _run(["calib", "show", str(KITTI_CALIB), "--units", "mm", "--json"], capsys)
    assert "units mm" in json.loads(out)["source"]


def test_zero_baseline_is_one_line_error(tmp_path, capsys):
    d = load_calibration(KITTI_CALIB).to_dict()
    d["T_right_left"] = [1e-8, 0.0, 0.0]
    (tmp_path / "zero.json").write_text(json.dumps(d))
    code, _, err = _run(["calib", "show", str(tmp_path / "zero.json")], capsys)
    _assert_one_line_error(code, err, "[T_right_left]", "expected a non-zero baseline")
