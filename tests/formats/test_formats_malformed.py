"""The malformed-input corpus: tmp copies of the real files, each with one defect introduced.

Every case must raise CalibrationError with one line that names the damaged file and the key.
The corpus (:data:`CORPUS`, :func:`build_case`) is shared with tests/cli/test_cli_calib.py.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import EUROC_V101, KALIBR_CAMCHAIN, KITTI_CALIB, OPENCV_STEREO

from calq_common.errors import CalibrationError
from calq_datagen.formats import load_calibration, write_json

pytestmark = pytest.mark.usefixtures("shared_data")

GARBAGE = bytes(range(256)) * 8  # holds NUL and invalid UTF-8


def _layout(root: Path, fmt: str) -> Path:
    """A tmp copy of one real calibration; returns the path to load."""
    if fmt == "kitti":
        shutil.copy(KITTI_CALIB, root / "calib_cam_to_cam.txt")
        return root / "calib_cam_to_cam.txt"
    if fmt == "euroc":
        for cam in ("cam0", "cam1"):
            (root / "V1_01_easy" / "mav0" / cam).mkdir(parents=True)
            src = EUROC_V101 / "mav0" / cam / "sensor.yaml"
            shutil.copy(src, root / "V1_01_easy" / "mav0" / cam / "sensor.yaml")
        return root / "V1_01_easy"
    if fmt == "kalibr":
        shutil.copy(KALIBR_CAMCHAIN, root / "euroc_camchain.yaml")
        return root / "euroc_camchain.yaml"
    if fmt == "opencv":
        (root / "elp").mkdir()
        for name in ("intrinsics.yml", "extrinsics.yml"):
            shutil.copy(OPENCV_STEREO / name, root / "elp" / name)
        return root / "elp"
    if fmt == "json":
        return write_json(root / "calib.json", load_calibration(KITTI_CALIB))
    raise AssertionError(fmt)


_TARGET = {
    "kitti": "calib_cam_to_cam.txt",
    "euroc": "V1_01_easy/mav0/cam1/sensor.yaml",
    "euroc0": "V1_01_easy/mav0/cam0/sensor.yaml",
    "kalibr": "euroc_camchain.yaml",
    "opencv": "elp/intrinsics.yml",
    "opencv_extr": "elp/extrinsics.yml",
    "json": "calib.json",
}


def _replace(old: str, new: str) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        text = path.read_text()
        assert old in text, f"{old!r} not in {path}"  # the defect must really be introduced
        path.write_text(text.replace(old, new, 1))

    return damage


def _write(data: bytes) -> Callable[[Path], None]:
    return lambda path: path.write_bytes(data)


def _truncate_after(marker: str, keep: int) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        text = path.read_text()
        assert marker in text
        path.write_text(text[: text.index(marker) + keep])

    return damage


def _delete_lines(start: str, count: int = 1) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        lines = path.read_text().splitlines(keepends=True)
        i = next(n for n, line in enumerate(lines) if line.startswith(start))
        del lines[i : i + count]
        path.write_text("".join(lines))

    return damage


def _both(first: Callable[[Path], None], second: Callable[[Path], None]) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        first(path)
        second(path)

    return damage


def _edit_json(key: str, value: object = None, delete: bool = False) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        d = json.loads(path.read_text())
        assert key in d
        if delete:
            del d[key]
        else:
            d[key] = value
        path.write_text(json.dumps(d))  # NaN is written as the (non-standard) literal NaN

    return damage


def _remove(path: Path) -> None:
    path.unlink()


@dataclass(frozen=True)
class Case:
    """One defect in one format: damage ``target`` of a fresh layout, expect ``key``."""

    defect: str
    fmt: str
    target: str  # key of _TARGET
    damage: Callable[[Path], None]
    key: str

    @property
    def id(self) -> str:
        return f"{self.defect}-{self.target}"


_K03 = "K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02"
CORPUS: list[Case] = [
    # empty file
    Case("empty", "kitti", "kitti", _write(b""), "K_02"),
    Case("empty", "euroc", "euroc0", _write(b""), "T_BS"),
    Case("empty", "kalibr", "kalibr", _write(b"\n\n"), "cam0"),
    Case("empty", "opencv", "opencv", _write(b""), "M1"),
    Case("empty", "json", "json", _write(b""), "K_left"),
    # binary garbage
    Case("garbage", "kitti", "kitti", _write(GARBAGE), "K_02"),
    Case("garbage", "euroc", "euroc", _write(GARBAGE), "T_BS"),
    Case("garbage", "kalibr", "kalibr", _write(GARBAGE), "cam0"),
    Case("garbage", "opencv", "opencv", _write(GARBAGE), "M1"),
    Case("garbage", "json", "json", _write(GARBAGE), "K_left"),
    # a truncated matrix line
    Case(
        "truncated",
        "kitti",
        "kitti",
        _replace(_K03, "K_03: 9.037596e+02 0.000000e+00 6.95"),
        "K_03",
    ),
    Case("truncated", "euroc", "euroc", _replace("0.0, 0.0, 0.0, 1.0]", "0.0, 0.0]"), "T_BS"),
    Case(
        "truncated",
        "kalibr",
        "kalibr",
        _replace(", -0.0006164896618526655]", "]"),
        "cam1.T_cn_cnm1",
    ),
    Case("truncated", "opencv", "opencv", _truncate_after("D1: !!opencv-matrix", 75), "D1"),
    # a missing key
    Case("missing_key", "kitti", "kitti", _delete_lines("T_03:"), "T_03"),
    Case("missing_key", "euroc", "euroc", _delete_lines("intrinsics:"), "intrinsics"),
    Case(
        "missing_key",
        "kalibr",
        "kalibr",
        _both(_delete_lines("  T_cn_cnm1:", 5), _delete_lines("  T_cam_imu:", 5)),  # no fallback
        "cam1.T_cn_cnm1",
    ),
    Case("missing_key", "opencv", "opencv_extr", _delete_lines("T: !!opencv-matrix", 6), "T"),
    Case("missing_key", "json", "json", _edit_json("R_right_left", delete=True), "R_right_left"),
    # a non-numeric value
    Case("non_numeric", "kitti", "kitti", _replace("D_02: -3.691481e-01", "D_02: abc"), "D_02"),
    Case("non_numeric", "euroc", "euroc", _replace("[457.587,", "[457.5x7,"), "intrinsics"),
    Case(
        "non_numeric",
        "kalibr",
        "kalibr",
        _replace("intrinsics: [461.3418503026154", "intrinsics: [fu"),
        "cam0.intrinsics",
    ),
    Case(
        "non_numeric",
        "opencv",
        "opencv",
        _replace("data: [ 8.6556379449979477e+02", "data: [ abc"),
        "M1",
    ),
    Case(
        "non_numeric",
        "json",
        "json",
        _edit_json("T_right_left", ["x", 0, 0]),
        "T_right_left",
    ),
    # NaN
    Case("nan", "kitti", "kitti", _replace("K_03: 9.037596e+02", "K_03: nan"), "K_03"),
    Case("nan", "euroc", "euroc0", _replace("[0.0148655429818,", "[.nan,"), "T_BS"),
    Case("nan", "kalibr", "kalibr", _replace("[459.6820431465863,", "[.nan,"), "cam1.intrinsics"),
    Case(
        "nan",
        "opencv",
        "opencv_extr",
        _replace("data: [ 9.9997584455229227e-01", "data: [ .Nan"),
        "R",
    ),
    Case(
        "nan",
        "json",
        "json",
        _edit_json("T_right_left", [float("nan"), 0, 0]),
        "T_right_left",
    ),
    # a non-orthonormal R
    Case(
        "non_orthonormal",
        "kitti",
        "kitti",
        _replace("R_03: 9.995599e-01", "R_03: 1.100000e+00"),
        "R_03",
    ),
    Case("non_orthonormal", "euroc", "euroc0", _replace("[0.0148655429818,", "[0.5,"), "T_BS"),
    Case(
        "non_orthonormal",
        "kalibr",
        "kalibr",
        _replace("[0.9999964092230391,", "[1.2,"),
        "cam1.T_cn_cnm1",
    ),
    Case(
        "non_orthonormal",
        "opencv",
        "opencv_extr",
        _replace("data: [ 9.9997584455229227e-01", "data: [ 1.3"),
        "R",
    ),
    Case(
        "non_orthonormal",
        "json",
        "json",
        _edit_json("R_right_left", [[1.5, 0, 0], [0, 1, 0], [0, 0, 1]]),
        "R_right_left",
    ),
    # a wrong matrix shape
    Case("wrong_shape", "kitti", "kitti", _replace("K_02: ", "K_02: 1.0 2.0 3.0 "), "K_02"),
    Case("wrong_shape", "euroc", "euroc", _replace("rows: 4", "rows: 3"), "T_BS"),
    Case(
        "wrong_shape",
        "kalibr",
        "kalibr",
        _replace("resolution: [752, 480]", "resolution: [752, 480, 3]"),
        "cam0.resolution",
    ),
    Case(
        "wrong_shape",
        "opencv",
        "opencv",
        _replace(
            "   cols: 3\n   dt: d\n   data: [ 8.6556379449979477e+02, 0., 6.1621587368116400e+02,",
            "   cols: 4\n   dt: d\n   data: [ 1., 2., 3., 8.6556379449979477e+02, 0., "
            "6.1621587368116400e+02,",
        ),
        "M1",
    ),
    Case("wrong_shape", "json", "json", _edit_json("K_left", [[1.0, 0.0], [0.0, 1.0]]), "K_left"),
    # an unknown distortion model
    Case(
        "unknown_model", "euroc", "euroc", _replace("radial-tangential", "fov"), "distortion_model"
    ),
    Case(
        "unknown_model",
        "kalibr",
        "kalibr",
        _replace("distortion_model: equidistant", "distortion_model: omni"),
        "cam0.distortion_model",
    ),
    Case(
        "unknown_model",
        "opencv",
        "opencv",
        _replace("%YAML:1.0\n", "%YAML:1.0\ndistortion_model: thin-lens\n"),
        "distortion_model",
    ),
    Case(
        "unknown_model",
        "json",
        "json",
        _edit_json("distortion_model", "fisheye-ish"),
        "distortion_model",
    ),
    # a path that does not exist
    Case("no_such_path", "kitti", "kitti", _remove, "K_02"),
    Case("no_such_path", "euroc", "euroc", _remove, "T_BS"),
    Case("no_such_path", "kalibr", "kalibr", _remove, "cam0"),
    Case("no_such_path", "opencv", "opencv_extr", _remove, "R"),
    Case("no_such_path", "json", "json", _remove, "K_left"),
]


def build_case(case: Case, root: Path) -> tuple[Path, Path, dict]:
    """Lay out a fresh copy under ``root`` and damage it: ``(load_path, damaged_file, kwargs)``."""
    load_path = _layout(root, case.fmt)
    damaged = root / _TARGET[case.target]
    case.damage(damaged)
    kwargs = {"image_size": (1280, 720)} if case.fmt == "opencv" else {}
    return load_path, damaged, kwargs


def _cases(defect: str) -> list:
    return [pytest.param(c, id=c.id) for c in CORPUS if c.defect == defect]


def _check(case: Case, tmp_path: Path) -> None:
    load_path, damaged, kwargs = build_case(case, tmp_path)
    with pytest.raises(CalibrationError) as exc:
        load_calibration(load_path, **kwargs)
    message = str(exc.value)
    assert "\n" not in message
    assert str(damaged) in message, message
    assert f"[{case.key}]" in message, message
    assert exc.value.key == case.key


def test_corpus_covers_every_defect_in_several_formats():
    defects = {c.defect for c in CORPUS}
    assert len(defects) == 10
    for defect in defects:
        assert len({c.fmt for c in CORPUS if c.defect == defect}) >= 3, defect


@pytest.mark.parametrize("case", _cases("empty"))
def test_empty_file(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("garbage"))
def test_binary_garbage(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("truncated"))
def test_truncated_matrix_line(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("missing_key"))
def test_missing_key(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("non_numeric"))
def test_non_numeric_value(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("nan"))
def test_nan(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("non_orthonormal"))
def test_non_orthonormal_rotation(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("wrong_shape"))
def test_wrong_matrix_shape(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("unknown_model"))
def test_unknown_distortion_model(case, tmp_path):
    _check(case, tmp_path)


@pytest.mark.parametrize("case", _cases("no_such_path"))
def test_path_that_does_not_exist(case, tmp_path):
    _check(case, tmp_path)


def test_nonexistent_path_with_auto_format_names_the_path(tmp_path):
    missing = tmp_path / "nowhere" / "rig"
    with pytest.raises(CalibrationError, match=r"nowhere/rig: path does not exist"):
        load_calibration(missing)


def test_unchanged_copies_load():
    # guards the corpus: each layout without a defect is valid, so the defect causes the error
    import tempfile

    for fmt in ("kitti", "euroc", "kalibr", "opencv", "json"):
        with tempfile.TemporaryDirectory() as tmp:
            kwargs = {"image_size": (1280, 720)} if fmt == "opencv" else {}
            load_calibration(_layout(Path(tmp), fmt), **kwargs)
