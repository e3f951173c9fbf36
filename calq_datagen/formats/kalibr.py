"""Kalibr ``camchain.yaml``: the stereo pair cam0 (left) / cam1 (right).

Layout (keys that Kalibr tools add, such as ``rostopic`` or ``flip_camera``, are ignored)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]
      distortion_model: radtan | equidistant | none
      distortion_coeffs: [k1, k2, p1, p2] | [k1, k2, k3, k4]
      resolution: [w, h]
    cam1:
      T_cn_cnm1: 4x4 nested list, maps cam0 points into cam1 (``x_1 = T @ x_0``)
      ... as cam0

``T_cn_cnm1`` of cam1 is directly ``T_right_left`` (``../shared/docs/method.md``, section 2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    as_float_array,
    build_calibration,
    check_same_camera_kind,
    check_transform,
    image_size_from,
    intrinsic_matrix,
    load_yaml,
    require,
    stereo_fields,
)
from calq_datagen.geometry.calibration import StereoCalibration

_WHAT = "a Kalibr camchain.yaml"
_MODELS = {"radtan": "radtan", "equidistant": "equidistant", "none": "radtan"}


def _camera(chain: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    cam = require(chain, name, path)
    if not isinstance(cam, dict):
        raise CalibrationError(f"expected a mapping of camera keys, got {cam!r}", path, name)
    model = cam.get("camera_model", "pinhole")
    if model != "pinhole":
        raise CalibrationError(f"expected 'pinhole', got {model!r}", path, f"{name}.camera_model")
    key = f"{name}.distortion_model"
    dist_model = require(cam, "distortion_model", path, key)
    if not isinstance(dist_model, str) or dist_model not in _MODELS:
        raise CalibrationError(
            f"unknown distortion model {dist_model!r}, expected one of {', '.join(_MODELS)}",
            path,
            key,
        )
    key = f"{name}.distortion_coeffs"
    if dist_model == "none":
        D = np.zeros(4)
    else:
        D = as_float_array(require(cam, "distortion_coeffs", path, key), path, key)
    key = f"{name}.intrinsics"
    fu, fv, pu, pv = as_float_array(require(cam, "intrinsics", path, key), path, key, 4)
    key = f"{name}.resolution"
    return {
        "K": intrinsic_matrix(fu, fv, pu, pv),
        "D": D,
        "model": _MODELS[dist_model],
        "size": image_size_from(require(cam, "resolution", path, key), path, key),
        "raw": cam,
    }


def read_kalibr(path: str | Path) -> StereoCalibration:
    """Read cam0 (left) and cam1 (right) of a Kalibr ``camchain.yaml``."""
    path = Path(path)
    chain = load_yaml(path, _WHAT, "cam0")
    left, right = _camera(chain, "cam0", path), _camera(chain, "cam1", path)
    check_same_camera_kind(left, right, path, "cam1.")
    key = "cam1.T_cn_cnm1"
    T = as_float_array(require(right["raw"], "T_cn_cnm1", path, key), path, key, 16)
    T_right_left = check_transform(T.reshape(4, 4), path, key)
    fields = stereo_fields(left, right, T_right_left)
    keys = {
        "K_left": "cam0.intrinsics",
        "D_left": "cam0.distortion_coeffs",
        "K_right": "cam1.intrinsics",
        "D_right": "cam1.distortion_coeffs",
        "R_right_left": key,
        "T_right_left": key,
    }
    return build_calibration(fields, path, f"{path} (Kalibr cam0,cam1)", keys)
