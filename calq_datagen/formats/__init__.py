"""Calibration readers and writers: one entry point that finds the format.

Formats (see each module for its layout and conventions):

- ``kitti``: KITTI raw ``calib_cam_to_cam.txt`` (:mod:`calq_datagen.formats.kitti`), raw or
  rectified mode, camera pair selectable.
- ``euroc``: EuRoC ``mav0/camX/sensor.yaml`` (:mod:`calq_datagen.formats.euroc`).
- ``kalibr``: Kalibr ``camchain.yaml`` (:mod:`calq_datagen.formats.kalibr`).
- ``opencv``: OpenCV FileStorage YAML, one file or ``intrinsics.yml`` + ``extrinsics.yml``
  (:mod:`calq_datagen.formats.opencv`).
- ``json``: the JSON that calq writes (:meth:`StereoCalibration.to_json`).
- ``rosbag``: the ``sensor_msgs/CameraInfo`` topics of a ROS 1 ``.bag`` or ROS 2 bag folder
  (:mod:`calq_datagen.formats.camerainfo`; needs the ``ros`` extra).

Every malformed input raises :class:`~calq_common.errors.CalibrationError` naming the file and
the key.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import as_float_array, atomic_write, read_text
from calq_datagen.formats.euroc import read_euroc
from calq_datagen.formats.kalibr import read_kalibr
from calq_datagen.formats.kitti import (
    DEFAULT_CAMERAS,
    check_cameras,
    read_kitti_cam_to_cam,
    write_kitti_cam_to_cam,
)
from calq_datagen.formats.kitti import FILE_NAME as KITTI_FILE_NAME
from calq_datagen.formats.opencv import read_opencv
from calq_datagen.geometry.calibration import StereoCalibration

FORMATS = ("kitti", "euroc", "kalibr", "opencv", "json", "rosbag")
PathLike = str | Path
CalibrationPath = PathLike | Sequence[PathLike]

__all__ = [
    "FORMATS",
    "detect_format",
    "load_calibration",
    "read_euroc",
    "read_json",
    "read_kalibr",
    "read_kitti_cam_to_cam",
    "read_opencv",
    "write_json",
    "write_kitti_cam_to_cam",
]

_KITTI_LINE = re.compile(r"^\s*(K|P_rect|S)_\d\d\s*:", re.MULTILINE)
_KALIBR_CAM = re.compile(r"^cam0\s*:", re.MULTILINE)


def _detect_folder(path: Path) -> str:
    if (path / "metadata.yaml").is_file():
        return "rosbag"
    if path.name == "mav0" or (path / "mav0").is_dir() or (path / "cam0" / "sensor.yaml").exists():
        return "euroc"
    if (path / KITTI_FILE_NAME).is_file():
        return "kitti"
    if any((path / n).is_file() for n in ("intrinsics.yml", "intrinsics.yaml")):
        return "opencv"
    if any(path.glob("*camchain*.yaml")):
        return "kalibr"
    raise CalibrationError(
        "folder holds no known calibration (expected mav0/, calib_cam_to_cam.txt, "
        "intrinsics.yml + extrinsics.yml or *camchain*.yaml)",
        path,
    )


def detect_format(path: CalibrationPath) -> str:
    """The format of ``path``: from the folder layout, the file name, then the content."""
    if isinstance(path, list | tuple):
        return "opencv"
    path = Path(path)
    if path.is_dir():
        return _detect_folder(path)
    name = path.name.lower()
    if name == KITTI_FILE_NAME:
        return "kitti"
    if name == "sensor.yaml":
        return "euroc"
    if name in ("intrinsics.yml", "intrinsics.yaml", "extrinsics.yml", "extrinsics.yaml"):
        return "opencv"
    if "camchain" in name and name.endswith((".yaml", ".yml")):
        return "kalibr"
    if name.endswith(".json"):
        return "json"
    if name.endswith(".bag"):
        return "rosbag"
    if not path.exists():
        raise CalibrationError("path does not exist, expected a calibration file or folder", path)
    text = read_text(path, "a calibration file")
    head = text.lstrip()
    if head.startswith("{"):
        return "json"
    if "T_BS" in text:
        return "euroc"
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        return "opencv"
    if "T_cn_cnm1" in text or _KALIBR_CAM.search(text):
        return "kalibr"
    if _KITTI_LINE.search(text):
        return "kitti"
    raise CalibrationError(
        "unrecognised calibration file, expected KITTI calib_cam_to_cam.txt, EuRoC sensor.yaml, "
        "Kalibr camchain.yaml, OpenCV FileStorage YAML or calq JSON (or pass --format)",
        path,
    )


def load_calibration(
    path: CalibrationPath,
    format: str = "auto",
    cameras: tuple[str, str] = DEFAULT_CAMERAS,
    rectified: bool = False,
    image_size: tuple[int, int] | None = None,
) -> StereoCalibration:
    """Load a stereo calibration from any supported format.

    Args:
        path: a file, a folder (EuRoC sequence or ``mav0``, a folder with
            ``calib_cam_to_cam.txt``, an OpenCV ``intrinsics.yml`` + ``extrinsics.yml`` pair),
            or two paths (the OpenCV pair).
        format: ``"auto"`` or one of :data:`FORMATS`.
        cameras: the KITTI camera pair (left, right); other formats take cam0/cam1 and refuse
            another pair.
        rectified: KITTI only: the calibration of the rectified ("sync") images.
        image_size: ``(width, height)`` for formats whose file may lack it (OpenCV).

    Returns:
        The calibration; its ``source`` names the path (and the camera pair / mode).
    """
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in FORMATS:
        raise CalibrationError(
            f"unknown format {format!r}, expected auto or one of {', '.join(FORMATS)}",
            None,
            "format",
        )
    if isinstance(path, list | tuple) and fmt != "opencv":
        raise CalibrationError(
            f"two paths are only meaningful for the OpenCV pair, not format {fmt!r}", None, "path"
        )
    if fmt != "kitti":
        where = path if not isinstance(path, list | tuple) else None
        if rectified:
            raise CalibrationError(
                f"rectified mode is defined for KITTI only, not format {fmt!r}", where, "rectified"
            )
        if check_cameras(cameras) != DEFAULT_CAMERAS:
            raise CalibrationError(
                f"a camera pair is selectable for KITTI only; format {fmt!r} uses cam0,cam1",
                where,
                "cameras",
            )
    if fmt == "opencv":
        return read_opencv(path, image_size=image_size)
    calib = _load(Path(path), fmt, cameras, rectified)  # type: ignore[arg-type]
    if image_size is not None and tuple(image_size) != calib.image_size:
        raise CalibrationError(
            f"the file records image size {calib.width}x{calib.height}, but "
            f"{image_size[0]}x{image_size[1]} was given",
            path,
            "image_size",
        )
    return calib


def _load(path: Path, fmt: str, cameras: tuple[str, str], rectified: bool) -> StereoCalibration:
    """Dispatch one path to the reader of ``fmt`` (all but the OpenCV pair)."""
    if fmt == "kitti":
        if path.is_dir():
            path = path / KITTI_FILE_NAME
        return read_kitti_cam_to_cam(path, cameras=cameras, rectified=rectified)
    if fmt == "euroc":
        return read_euroc(path)
    if fmt == "rosbag":
        from calq_datagen.sources.rosbag import bag_calibration

        return bag_calibration(path)
    if fmt == "kalibr":
        if path.is_dir():
            chains = sorted(path.glob("*camchain*.yaml"))
            if len(chains) != 1:
                raise CalibrationError(
                    f"expected one *camchain*.yaml in the folder, found {len(chains)}",
                    path,
                    "cam0",
                )
            path = chains[0]
        return read_kalibr(path)
    return read_json(path)


# -- JSON ------------------------------------------------------------------------------------

_JSON_ARRAYS = {
    "K_left": 9,
    "K_right": 9,
    "R_right_left": 9,
    "T_right_left": 3,
    "D_left": None,
    "D_right": None,
}


def read_json(path: PathLike) -> StereoCalibration:
    """Read a calibration written by :func:`write_json` (or ``StereoCalibration.to_json``).

    The stored ``source`` is kept when present, else the file path becomes the source; errors
    name this file and the key.
    """
    path = Path(path)
    text = read_text(path, "a calq calibration JSON", "K_left")
    try:
        d: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"not valid JSON ({exc.msg}, line {exc.lineno}), expected a calq calibration",
            path,
            "K_left",
        ) from exc
    if not isinstance(d, dict):
        raise CalibrationError(f"expected a JSON object, got {type(d).__name__}", path, "K_left")
    for key, n in _JSON_ARRAYS.items():
        if key not in d:
            raise CalibrationError("missing key", path, key)
        as_float_array(d[key], path, key, n)
    if "image_size" not in d:
        raise CalibrationError("missing key", path, "image_size")
    if not isinstance(d["image_size"], list):
        raise CalibrationError(
            f"expected [width, height], got {d['image_size']!r}", path, "image_size"
        )
    model = d.get("distortion_model", "radtan")
    if not isinstance(model, str):
        raise CalibrationError(f"expected a string, got {model!r}", path, "distortion_model")
    if not d.get("source"):
        d = {**d, "source": str(path)}
    try:
        return StereoCalibration.from_dict(d, source=str(path))
    except CalibrationError as exc:
        prefix = str(CalibrationError("", exc.path, exc.key))
        message = str(exc)[len(prefix) :] if str(exc).startswith(prefix) else str(exc)
        raise CalibrationError(message, path, exc.key) from exc


def write_json(path: PathLike, calib: StereoCalibration, indent: int | None = 2) -> Path:
    """Write ``calib`` as JSON (exact: float64 values round-trip); atomic."""
    path = Path(path)

    def write(f: IO[str]) -> None:
        f.write(calib.to_json(include_source=True, indent=indent))
        f.write("\n")

    return atomic_write(path, write, "a calq calibration JSON")
