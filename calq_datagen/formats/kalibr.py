"""Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` (and OpenVINS's copies of them): any
pair of the rig's cameras.

Layout (keys that Kalibr tools add, such as ``rostopic``, ``cam_overlaps`` or
``timeshift_cam_imu``, are ignored; the file name and a ``%YAML:1.0`` line do not matter)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]
      distortion_model: radtan | equidistant | none
      distortion_coeffs: [k1, k2, p1, p2] | [k1, k2, k3, k4]
      resolution: [w, h]
      T_cam_imu: 4x4          camchain-imucam: maps IMU points into cam0 (x_c = T @ x_imu)
      T_imu_cam: 4x4          OpenVINS instead: maps cam0 points into the IMU frame
    cam1:
      T_cn_cnm1: 4x4          maps cam0 points into cam1 (``x_1 = T @ x_0``)
      ... as cam0
    cam2: ...                 a rig may have any number of cameras cam0 .. camN

The extrinsics of the pair (a, b), left a, right b (``../shared/docs/method.md``, section 2):

- from the chain: ``T_b_a = T_cn_cnm1(b) @ ... @ T_cn_cnm1(a + 1)`` for ``a < b``, its inverse
  for ``a > b``; for cam0, cam1 this is ``cam1.T_cn_cnm1`` itself;
- else from the camera-IMU transforms: ``T_b_a = T_b_imu @ inv(T_a_imu)`` with ``T_cam_imu``,
  or ``inv(T_imu_b) @ T_imu_a`` with ``T_imu_cam``.

The chain is used when it is complete; when the IMU transforms are also present and give
another answer (over 1 mm or 0.01 deg), a :class:`CalibrationWarning` says so. The source of
the calibration names the transform that was used.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_write_text
from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    CalibrationWarning,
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
from calq_datagen.geometry.calibration import StereoCalibration, rotation_angle_rad

_WHAT = "a Kalibr camchain.yaml"
_MODELS = {"radtan": "radtan", "equidistant": "equidistant", "none": "radtan"}
_CAMERA_MODELS = ("pinhole",)
_NAME = re.compile(r"^cam(\d+)$")
_NUMBER = re.compile(r"^(?:cam)?(\d+)$")
AGREE_M = 1e-3  # chain and camera-IMU extrinsics that differ more than this are reported
AGREE_DEG = 0.01
DEFAULT_PAIR = ("cam0", "cam1")


@dataclass(frozen=True)
class Extrinsics:
    """The transform ``T_b_a`` (4, 4), metres, of a camera pair and how it was obtained."""

    T: np.ndarray
    used: str  # e.g. "cam1.T_cn_cnm1" or "cam1.T_cam_imu @ inv(cam0.T_cam_imu)"
    key: str  # the file key that validation errors name


def camera_names(chain: dict[str, Any]) -> list[str]:
    """The ``camN`` keys of a parsed chain, by number (``cam0, cam1, cam2, ...``)."""
    found = [(int(m.group(1)), k) for k in chain if (m := _NAME.match(str(k)))]
    return [k for _, k in sorted(found)]


def _pair(cameras: tuple[str, str] | None, names: list[str], path: Path) -> tuple[str, str]:
    """``cameras`` (``("cam1", "cam2")``, ``("1", "2")`` or ``("01", "02")``) as two names."""
    if cameras is None:
        cameras = DEFAULT_PAIR
    picked = []
    for c in cameras:
        m = _NUMBER.match(str(c).strip())
        name = f"cam{int(m.group(1))}" if m else str(c)
        if name not in names:
            raise CalibrationError(
                f"unknown camera {c!r}, expected one of {', '.join(names) or 'none (no camN key)'}",
                path,
                "cameras",
            )
        picked.append(name)
    if len(picked) != 2 or picked[0] == picked[1]:
        raise CalibrationError(
            f"expected two different cameras like cam0,cam1, got {','.join(map(str, cameras))}",
            path,
            "cameras",
        )
    return picked[0], picked[1]


def _camera(chain: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    cam = require(chain, name, path)
    if not isinstance(cam, dict):
        raise CalibrationError(f"expected a mapping of camera keys, got {cam!r}", path, name)
    model = cam.get("camera_model", "pinhole")
    if model not in _CAMERA_MODELS:
        raise CalibrationError(
            f"unsupported camera model {model!r} (calq reads pinhole with radtan, equidistant "
            "or none distortion; omni / MEI and ds / eucm are not supported)",
            path,
            f"{name}.camera_model",
        )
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


def _transform(chain: dict[str, Any], name: str, field: str, path: Path) -> np.ndarray | None:
    """``chain[name][field]`` as a checked (4, 4) transform, or None when absent."""
    cam = chain.get(name)
    if not isinstance(cam, dict) or cam.get(field) is None:
        return None
    key = f"{name}.{field}"
    return check_transform(as_float_array(cam[field], path, key, 16).reshape(4, 4), path, key)


def _from_chain(chain: dict[str, Any], a: str, b: str, path: Path) -> Extrinsics | None:
    """``T_b_a`` composed from the ``T_cn_cnm1`` links between a and b, or None if one lacks."""
    lo, hi = sorted((int(a[3:]), int(b[3:])))
    T, used = np.eye(4), list[str]()
    for n in range(lo + 1, hi + 1):
        link = _transform(chain, f"cam{n}", "T_cn_cnm1", path)
        if link is None:
            return None
        T = link @ T
        used.insert(0, f"cam{n}.T_cn_cnm1")
    text = " @ ".join(used)
    if int(a[3:]) > int(b[3:]):
        return Extrinsics(rigid_inverse(T), f"inv({text})", used[0])
    return Extrinsics(T, text, used[0])


def _from_imu(chain: dict[str, Any], a: str, b: str, path: Path) -> Extrinsics | None:
    """``T_b_a`` from both cameras' ``T_cam_imu`` (or OpenVINS ``T_imu_cam``), or None."""
    Ta, Tb = _transform(chain, a, "T_cam_imu", path), _transform(chain, b, "T_cam_imu", path)
    if Ta is not None and Tb is not None:
        used = f"{b}.T_cam_imu @ inv({a}.T_cam_imu)"
        return Extrinsics(Tb @ rigid_inverse(Ta), used, f"{b}.T_cam_imu")
    Ia, Ib = _transform(chain, a, "T_imu_cam", path), _transform(chain, b, "T_imu_cam", path)
    if Ia is not None and Ib is not None:
        used = f"inv({b}.T_imu_cam) @ {a}.T_imu_cam"
        return Extrinsics(rigid_inverse(Ib) @ Ia, used, f"{b}.T_imu_cam")
    return None


def pair_extrinsics(chain: dict[str, Any], a: str, b: str, path: Path) -> Extrinsics:
    """The extrinsics of cameras a (left) and b (right): the chain, else the IMU transforms.

    Warns (:class:`CalibrationWarning`) when both exist and differ by over 1 mm or 0.01 deg.
    """
    direct, imu = _from_chain(chain, a, b, path), _from_imu(chain, a, b, path)
    if direct is None and imu is None:
        hi = max((a, b), key=lambda n: int(n[3:]))
        raise CalibrationError(
            f"missing key (and no T_cam_imu or T_imu_cam for both {a} and {b} to derive the "
            "extrinsics from)",
            path,
            f"{hi}.T_cn_cnm1",
        )
    if direct is not None and imu is not None:
        diff = direct.T @ rigid_inverse(imu.T)
        dt_m = float(np.linalg.norm(direct.T[:3, 3] - imu.T[:3, 3]))
        dr_deg = float(np.degrees(rotation_angle_rad(diff[:3, :3])))
        if dt_m > AGREE_M or dr_deg > AGREE_DEG:
            warnings.warn(
                f"{path}: {direct.used} and {imu.used} disagree by {dt_m * 1e3:.3f} mm and "
                f"{dr_deg:.4f} deg; using {direct.used}",
                CalibrationWarning,
                stacklevel=3,
            )
    return direct if direct is not None else imu  # type: ignore[return-value]


def list_kalibr_cameras(path: str | Path) -> list[str]:
    """The camera names (``cam0 .. camN``) of a Kalibr chain file."""
    return camera_names(load_yaml(Path(path), _WHAT, "cam0"))


def read_kalibr(path: str | Path, cameras: tuple[str, str] | None = None) -> StereoCalibration:
    """Read a camera pair of a Kalibr chain.

    Args:
        path: the chain file (any name; ``%YAML:1.0`` allowed).
        cameras: ``(left, right)`` as ``("cam1", "cam2")`` or numbers ``("1", "2")``; default
            cam0, cam1. A name that the file lacks is an error listing the cameras it has.
    """
    path = Path(path)
    chain = load_yaml(path, _WHAT, "cam0")
    names = camera_names(chain)
    if not names:
        require(chain, "cam0", path)
    a, b = _pair(cameras, names, path)
    left, right = _camera(chain, a, path), _camera(chain, b, path)
    check_same_camera_kind(left, right, path, f"{b}.", a)
    ext = pair_extrinsics(chain, a, b, path)
    fields = stereo_fields(left, right, ext.T)
    keys = {
        "K_left": f"{a}.intrinsics",
        "D_left": f"{a}.distortion_coeffs",
        "K_right": f"{b}.intrinsics",
        "D_right": f"{b}.distortion_coeffs",
        "R_right_left": ext.key,
        "T_right_left": ext.key,
    }
    source = f"{path} (Kalibr {a},{b}; T_right_left from {ext.used})"
    return build_calibration(fields, path, source, keys)


_INTO = ("T_cn_cnm1", "T_cam_imu")  # map points into the camera's frame
_OUT_OF = ("T_imu_cam",)  # map the camera's points out of its frame


def write_kalibr_corrected(
    path: str | Path,
    source: str | Path,
    calib: StereoCalibration,
    note: str,
    cameras: tuple[str, str] | None = None,
) -> Path:
    """A copy of the Kalibr chain ``source`` whose pair ``cameras`` (default cam0, cam1) reads
    as ``calib``'s extrinsics; atomic.

    The right camera ``b`` moves by ``D = [R' T'] inv(T_b_a)``, ``T_b_a`` the extrinsics the
    reader takes (:func:`pair_extrinsics`): every transform of the file into ``b``'s frame
    (``b.T_cn_cnm1``, ``b.T_cam_imu``) becomes ``D @ T``, every one out of it
    (``b.T_imu_cam``, the next camera's ``T_cn_cnm1``) ``T @ inv(D)``, so that the other
    cameras and the IMU keep their places and chain and IMU transforms still agree. For
    cam0, cam1, ``cam1.T_cn_cnm1`` is ``[R' T']``. All other keys keep their values; the file is
    re-written as YAML under a ``#`` comment line with the note and the keys changed.
    """
    path, source = Path(path), Path(source)
    original = read_text(source, _WHAT, "cam0")
    chain = load_yaml(source, _WHAT, "cam0")
    names = camera_names(chain)
    if not names:
        require(chain, "cam0", source)
    a, b = _pair(cameras, names, source)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)  # the reader said it already
        old = pair_extrinsics(chain, a, b, source).T
    X = np.eye(4)
    X[:3, :3] = calib.R_right_left
    X[:3, 3] = np.asarray(calib.T_right_left, np.float64).reshape(3)
    D = X @ np.linalg.inv(old)
    after = f"cam{int(b[3:]) + 1}"
    moves = [(b, f, lambda T: D @ T) for f in _INTO]
    moves += [(b, f, lambda T: T @ np.linalg.inv(D)) for f in _OUT_OF]
    moves.append((after, "T_cn_cnm1", lambda T: T @ np.linalg.inv(D)))
    changed = []
    for name, field, move in moves:
        T = _transform(chain, name, field, source)
        if T is None:
            continue
        new = X if (name, field) == (b, "T_cn_cnm1") and _is_link(a, b) else move(T)
        nested = isinstance(chain[name][field][0], list)
        chain[name][field] = new.tolist() if nested else [float(v) for v in new.reshape(-1)]
        changed.append(f"{name}.{field}")
    what = f"{note}; this file: {', '.join(changed)} changed ({b} moved, the others kept)"
    try:
        return atomic_write_text(path, yaml_with_note(chain, what, original))
    except OSError as exc:
        raise CalibrationError(f"cannot write {_WHAT} ({exc.strerror or exc})", path) from exc


def _is_link(a: str, b: str) -> bool:
    """Whether ``b`` is the camera after ``a``: the pair's extrinsics are ``b.T_cn_cnm1``."""
    return int(b[3:]) == int(a[3:]) + 1
