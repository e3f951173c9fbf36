"""EuRoC / ASL ``mav0/camX/sensor.yaml``: the stereo pair cam0 (left) / cam1 (right).

Layout::

    <sequence>/            e.g. V1_01_easy (optional level)
      mav0/
        cam0/sensor.yaml   left camera
        cam1/sensor.yaml   right camera

Each ``sensor.yaml`` holds ``T_BS`` (rows: 4, cols: 4, data: 16 numbers; camera -> body),
``resolution: [w, h]``, ``camera_model: pinhole``, ``intrinsics: [fu, fv, cu, cv]``,
``distortion_model`` (``radial-tangential`` or ``equidistant``) and
``distortion_coefficients``. The extrinsics left -> right are
``T_right_left = inv(T_BS_cam1) @ T_BS_cam0`` (``../shared/docs/method.md``, section 2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_write_text
from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    as_float_array,
    build_calibration,
    check_same_camera_kind,
    check_transform,
    image_size_from,
    intrinsic_matrix,
    load_yaml,
    read_text,
    require,
    rigid_inverse,
    stereo_fields,
    yaml_with_note,
)
from calq_datagen.geometry.calibration import StereoCalibration

_WHAT = "a EuRoC camera sensor.yaml"
_MODELS = {
    "radial-tangential": "radtan",
    "radtan": "radtan",
    "plumb_bob": "radtan",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
}


def find_mav0(path: str | Path) -> Path:
    """The ``mav0`` folder for a sequence folder, a ``mav0`` folder, or a ``camX/sensor.yaml``."""
    path = Path(path)
    if path.is_file() or path.name == "sensor.yaml":
        candidate = path.parent.parent
    elif (path / "mav0").is_dir():
        candidate = path / "mav0"
    else:
        candidate = path
    return candidate


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    """One camera's ``sensor.yaml`` as ``{K (3,3), D (n,), model, size (w,h), T_BS (4,4)}``."""
    data = load_yaml(path, _WHAT, "T_BS")
    sensor_type = data.get("sensor_type", "camera")
    if sensor_type != "camera":
        raise CalibrationError(f"expected 'camera', got {sensor_type!r}", path, "sensor_type")
    camera_model = data.get("camera_model", "pinhole")
    if camera_model != "pinhole":
        raise CalibrationError(f"expected 'pinhole', got {camera_model!r}", path, "camera_model")
    T_BS = require(data, "T_BS", path)
    if isinstance(T_BS, dict):
        rows = require(T_BS, "rows", path, "T_BS.rows")
        cols = require(T_BS, "cols", path, "T_BS.cols")
        if (rows, cols) != (4, 4):
            raise CalibrationError(f"expected rows 4, cols 4, got {rows}x{cols}", path, "T_BS")
        T_BS = require(T_BS, "data", path, "T_BS.data")
    M = check_transform(as_float_array(T_BS, path, "T_BS", 16).reshape(4, 4), path, "T_BS")
    model_name = require(data, "distortion_model", path)
    if not isinstance(model_name, str) or model_name not in _MODELS:
        raise CalibrationError(
            f"unknown distortion model {model_name!r}, expected one of {', '.join(_MODELS)}",
            path,
            "distortion_model",
        )
    fu, fv, cu, cv = as_float_array(require(data, "intrinsics", path), path, "intrinsics", 4)
    D = as_float_array(
        require(data, "distortion_coefficients", path), path, "distortion_coefficients"
    )
    return {
        "K": intrinsic_matrix(fu, fv, cu, cv),
        "D": D,
        "model": _MODELS[model_name],
        "size": image_size_from(require(data, "resolution", path), path, "resolution"),
        "T_BS": M,
    }


def read_euroc(path: str | Path) -> StereoCalibration:
    """Read the cam0/cam1 stereo calibration of a EuRoC sequence.

    Args:
        path: a sequence folder containing ``mav0``, the ``mav0`` folder itself, or one of its
            ``camX/sensor.yaml`` files.
    """
    mav0 = find_mav0(path)
    left_path, right_path = mav0 / "cam0" / "sensor.yaml", mav0 / "cam1" / "sensor.yaml"
    for p in (left_path, right_path):
        if not p.is_file():
            raise CalibrationError(
                f"file does not exist, expected {_WHAT} in the EuRoC folder {Path(path)}",
                p,
                "T_BS",
            )
    left, right = read_sensor_yaml(left_path), read_sensor_yaml(right_path)
    check_same_camera_kind(left, right, right_path)
    T_right_left = rigid_inverse(right["T_BS"]) @ left["T_BS"]
    fields = stereo_fields(left, right, T_right_left)
    keys: dict[str, str | tuple[Path, str]] = {
        "K_left": (left_path, "intrinsics"),
        "D_left": (left_path, "distortion_coefficients"),
        "K_right": "intrinsics",
        "D_right": "distortion_coefficients",
        "R_right_left": "T_BS",
        "T_right_left": "T_BS",
    }
    return build_calibration(fields, right_path, f"{mav0} (EuRoC cam0,cam1)", keys)


def write_euroc_corrected(
    folder: str | Path, source: str | Path, calib: StereoCalibration, note: str
) -> list[Path]:
    """A copy of the EuRoC calibration ``source`` (anything :func:`read_euroc` takes) as
    ``folder/cam0/sensor.yaml`` and ``folder/cam1/sensor.yaml`` (``folder`` reads like a
    ``mav0``) whose pair reads as ``calib``'s extrinsics; each file atomic.

    cam0 is the reference: its file is copied as it is, under a comment line with the note.
    cam1's ``T_BS`` becomes ``[R1 t1]`` with ``R1 = R0^-T R'^T`` (``R0 R'^T`` for an orthonormal
    ``R0``) and ``t1 = t0 - R1^-T T'``, solved against the inverse the reader takes, so that
    :func:`read_euroc` reads ``R', T'`` back exactly. Its other keys keep their values, the
    file re-written as YAML (its comments give way to the note, a ``#`` line).
    """
    folder, mav0 = Path(folder), find_mav0(source)
    paths = [mav0 / cam / "sensor.yaml" for cam in ("cam0", "cam1")]
    texts = [read_text(p, _WHAT, "T_BS") for p in paths]
    T0 = read_sensor_yaml(paths[0])["T_BS"]
    read_sensor_yaml(paths[1])  # the right camera is valid too
    R1 = np.linalg.solve(T0[:3, :3].T, np.asarray(calib.R_right_left, np.float64).T)
    t1 = T0[:3, 3] - np.linalg.solve(R1.T, np.asarray(calib.T_right_left, np.float64).reshape(3))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R1, t1
    doc = load_yaml(paths[1], _WHAT, "T_BS")
    old = doc["T_BS"]
    flat = [float(v) for v in M.reshape(-1)]
    if isinstance(old, dict):
        doc["T_BS"] = {**old, "data": flat}
    else:
        doc["T_BS"] = M.tolist() if isinstance(old, list) and isinstance(old[0], list) else flat
    note = " ".join(note.split())
    texts[0] = _with_comment(texts[0], f"{note}; this file: unchanged (cam0, the reference)")
    texts[1] = yaml_with_note(doc, f"{note}; this file: T_BS changed (cam1 moved)", texts[1])
    written = []
    for cam, text in zip(("cam0", "cam1"), texts, strict=True):
        target = folder / cam / "sensor.yaml"
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            written.append(atomic_write_text(target, text))
        except OSError as exc:
            raise CalibrationError(f"cannot write {_WHAT} ({exc.strerror or exc})", target) from exc
    return written


def _with_comment(text: str, comment: str) -> str:
    """``text`` with a ``# comment`` line first (after a ``%YAML`` directive, which must open)."""
    lines = text.splitlines(keepends=True)
    at = 1 if lines and lines[0].lstrip().startswith("%YAML") else 0
    lines.insert(at, f"# {comment}\n")
    return "".join(lines)
