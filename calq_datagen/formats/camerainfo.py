"""Stereo calibration from ROS ``sensor_msgs/CameraInfo`` (the ``camera_calibration`` convention).

Per camera a CameraInfo holds the raw image size, ``distortion_model`` with ``D``, the raw
intrinsics ``K`` (3x3), the rectification rotation ``R`` (3x3, raw camera frame -> rectified
frame: ``x_rect = R @ x_cam``) and the rectified projection ``P`` (3x4). ``P`` projects points
given in the *left* (first) camera's rectified frame: ``P = K' [I | t]`` with
``t = (Tx / fx', Ty / fy', 0)``; the left camera has ``t = 0`` and the right one of a horizontal
pair ``Tx = -fx' * B`` (baseline ``B``, metres). With ``t_i = K'_i^-1 P_i[:, 3]``::

    x_rect_left  = R1 @ x_left  - t1          (the common rectified frame)
    x_rect_right = x_rect_common + t2 = R2 @ x_right
    =>  R_right_left = R2^T R1,   T_right_left = R2^T (t2 - t1)

which with ``t1 = 0`` is ``T_right_left = R2^T (Tx / fx', Ty / fy', 0)``. Models:
``plumb_bob`` and ``rational_polynomial`` are calq's ``radtan`` (``D`` in OpenCV order, 5 or 8
coefficients), ``equidistant`` is ``equidistant`` (``k1..k4``). Uncalibrated drivers publish
CameraInfo full of zeros: that is refused, not guessed around.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import build_calibration
from calq_datagen.geometry.calibration import StereoCalibration

MODELS = {
    "plumb_bob": "radtan",
    "rational_polynomial": "radtan",
    "equidistant": "equidistant",
}


@dataclass(frozen=True)
class CameraInfo:
    """The calibration fields of one CameraInfo message (see the module docstring).

    ``where`` names the message in errors (``<bag>:<topic>``); ``D`` (n,), ``K`` (3, 3),
    ``R`` (3, 3), ``P`` (3, 4) float64; ``size`` is ``(width, height)`` px; ``binning`` is
    ``(x, y)``; ``roi`` is ``(x_offset, y_offset, width, height)`` px.
    """

    where: str
    size: tuple[int, int]
    distortion_model: str
    D: np.ndarray
    K: np.ndarray
    R: np.ndarray
    P: np.ndarray
    binning: tuple[int, int] = (0, 0)
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)


def _field(msg: Any, name: str) -> Any:
    """ROS 2 names the arrays ``d k r p``, ROS 1 ``D K R P``."""
    return getattr(msg, name.lower()) if hasattr(msg, name.lower()) else getattr(msg, name)


def camera_info(msg: Any, where: str) -> CameraInfo:
    """The :class:`CameraInfo` of a deserialised ``sensor_msgs/CameraInfo`` (ROS 1 or 2)."""
    roi = msg.roi
    return CameraInfo(
        where=where,
        size=(int(msg.width), int(msg.height)),
        distortion_model=str(msg.distortion_model),
        D=np.asarray(_field(msg, "D"), dtype=np.float64).reshape(-1),
        K=np.asarray(_field(msg, "K"), dtype=np.float64).reshape(3, 3),
        R=np.asarray(_field(msg, "R"), dtype=np.float64).reshape(3, 3),
        P=np.asarray(_field(msg, "P"), dtype=np.float64).reshape(3, 4),
        binning=(int(msg.binning_x), int(msg.binning_y)),
        roi=(int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)),
    )


def same_calibration(a: CameraInfo, b: CameraInfo) -> bool:
    """Whether two messages carry the same calibration (headers aside)."""
    arrays = ("D", "K", "R", "P")
    same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in arrays)
    return same and (a.size, a.distortion_model, a.binning, a.roi) == (
        b.size,
        b.distortion_model,
        b.binning,
        b.roi,
    )


def _check_camera(c: CameraInfo) -> str:
    """The calq distortion model of ``c``; CalibrationError for what calq cannot use."""
    if not np.any(c.K) and not np.any(c.P):
        raise CalibrationError(
            "CameraInfo is all zeros (an uncalibrated camera driver publishes that), expected "
            "K, D, R, P of a calibrated camera; give a calibration file instead",
            c.where,
            "K",
        )
    for key in ("K", "R", "P"):
        if not np.any(getattr(c, key)):
            raise CalibrationError(
                f"{key} is all zeros, expected the camera_calibration result", c.where, key
            )
    if c.distortion_model not in MODELS:
        raise CalibrationError(
            f"unsupported distortion model {c.distortion_model!r}, expected one of "
            f"{', '.join(MODELS)}",
            c.where,
            "distortion_model",
        )
    if c.binning[0] > 1 or c.binning[1] > 1:
        raise CalibrationError(
            f"binning {c.binning[0]}x{c.binning[1]}, expected full-resolution images (0 or 1)",
            c.where,
            "binning_x",
        )
    x, y, w, h = c.roi
    if (w or h) and (x, y, w, h) != (0, 0, *c.size):
        raise CalibrationError(
            f"region of interest {w}x{h}+{x}+{y}, expected the full {c.size[0]}x{c.size[1]} image",
            c.where,
            "roi",
        )
    return MODELS[c.distortion_model]


def _offset(c: CameraInfo) -> np.ndarray:
    """``t = K'^-1 P[:, 3]`` (3,), metres: the camera's offset in the rectified frame."""
    try:
        return np.linalg.solve(c.P[:, :3], c.P[:, 3])
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(
            "P[:, :3] is singular, expected K' of the rectified camera", c.where, "P"
        ) from exc


def stereo_from_camera_info(left: CameraInfo, right: CameraInfo, source: str) -> StereoCalibration:
    """The :class:`StereoCalibration` of a stereo pair's two CameraInfo (module docstring).

    Raises:
        CalibrationError: naming the message and key: all-zero fields, an unsupported model,
            binning or ROI, cameras of different size or model, or no baseline in ``right.P``.
    """
    model = _check_camera(left)
    if _check_camera(right) != model or right.size != left.size:
        raise CalibrationError(
            f"{right.distortion_model} {right.size[0]}x{right.size[1]}, expected the left "
            f"camera's {left.distortion_model} {left.size[0]}x{left.size[1]}",
            right.where,
            "distortion_model",
        )
    t = _offset(right) - _offset(left)
    if np.linalg.norm(t) <= 1e-9:
        raise CalibrationError(
            "P[0, 3] (Tx) is 0 on both cameras, expected the right camera's P to hold "
            "Tx = -fx' * baseline (are left and right swapped, or not a stereo calibration?)",
            right.where,
            "P",
        )
    fields = {
        "K_left": left.K,
        "D_left": left.D,
        "K_right": right.K,
        "D_right": right.D,
        "R_right_left": right.R.T @ left.R,
        "T_right_left": right.R.T @ t,
        "image_size": left.size,
        "distortion_model": model,
    }
    keys: dict[str, str | tuple[Path, str]] = {
        "K_left": (Path(left.where), "K"),
        "D_left": (Path(left.where), "D"),
        "K_right": "K",
        "D_right": "D",
        "R_right_left": "R",
        "T_right_left": "P",
    }
    return build_calibration(fields, Path(right.where), source, keys)
