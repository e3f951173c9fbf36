"""Calibration readers and writers: one entry point that finds the format.

Formats (see each module for its layout and conventions):

- ``kitti``: KITTI raw ``calib_cam_to_cam.txt`` (:mod:`calq_datagen.formats.kitti`), raw or
  rectified mode, camera pair selectable.
- ``kitti_odometry``: a KITTI odometry ``calib.txt``, labelled ``P0: .. P3: Tr:`` rows or
  unlabelled rows of 12 numbers: the rectified rig (:mod:`calq_datagen.formats.kitti_odometry`).
- ``euroc``: EuRoC ``mav0/camX/sensor.yaml`` (:mod:`calq_datagen.formats.euroc`).
- ``kalibr``: Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` and OpenVINS copies, any
  camera pair (:mod:`calq_datagen.formats.kalibr`).
- ``opencv``: OpenCV FileStorage YAML, XML or JSON, one file or ``intrinsics.*`` +
  ``extrinsics.*`` (:mod:`calq_datagen.formats.opencv`).
- ``json``: the JSON that calq writes (:meth:`StereoCalibration.to_json`).
- ``rosbag``: the ``sensor_msgs/CameraInfo`` topics of a ROS 1 ``.bag`` or ROS 2 bag folder
  (:mod:`calq_datagen.bags.calibration`, :mod:`calq_datagen.formats.camerainfo`; needs the
  ``ros`` extra).

Files are recognised by their content (``docs/calibration-formats.md``). Every malformed input
raises :class:`~calq_common.errors.CalibrationError` naming the file and the key; a calibration
that loads but looks wrong warns with :class:`CalibrationWarning`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    UNITS,
    CalibrationWarning,
    RotationWarning,
    as_float_array,
    atomic_write,
    check_rotation,
    read_text,
)
from calq_datagen.formats.euroc import read_euroc
from calq_datagen.formats.kalibr import list_kalibr_cameras, read_kalibr
from calq_datagen.formats.kitti import (
    DEFAULT_CAMERAS,
    read_kitti_cam_to_cam,
    write_kitti_cam_to_cam,
)
from calq_datagen.formats.kitti import FILE_NAME as KITTI_FILE_NAME
from calq_datagen.formats.kitti_odometry import FILE_NAME as KITTI_ODOMETRY_FILE
from calq_datagen.formats.kitti_odometry import looks_like_kitti_odometry, read_kitti_odometry
from calq_datagen.formats.opencv import INTRINSICS as OPENCV_INTRINSICS
from calq_datagen.formats.opencv import OPENCV_KEYS, read_opencv
from calq_datagen.geometry.calibration import StereoCalibration

FORMATS = ("kitti", "kitti_odometry", "euroc", "kalibr", "opencv", "json", "rosbag")
PathLike = str | Path
CalibrationPath = PathLike | Sequence[PathLike]

__all__ = [
    "FORMATS",
    "UNITS",
    "CalibrationWarning",
    "detect_format",
    "in_metres",
    "list_cameras",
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
_KALIBR_CAM = re.compile(r"^cam\d+\s*:", re.MULTILINE)
_KALIBR_KEYS = re.compile(r"^\s+(intrinsics|distortion_coeffs|resolution)\s*:", re.MULTILINE)
_OPENCV_KEY = "|".join(OPENCV_KEYS)
_OPENCV_YAML = re.compile(rf"^({_OPENCV_KEY})\s*:", re.MULTILINE)
_OPENCV_OTHER = re.compile(rf"<({_OPENCV_KEY})[\s>]|\"({_OPENCV_KEY})\"\s*:")
_CHAIN_SUFFIXES = (".yaml", ".yml")
_OPENCV_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
PLAUSIBLE_BASELINE_M = (0.005, 3.0)


def _detect_text(text: str) -> str | None:
    """The format of a calibration file's text by its keys, or None; names do not matter."""
    head = text.lstrip()
    if head.startswith(("{", "<")):
        if _OPENCV_OTHER.search(text):
            return "opencv"  # OpenCV FileStorage JSON or XML
        return "json" if head.startswith("{") else None
    if "T_BS" in text:
        return "euroc"
    if _KALIBR_CAM.search(text) and _KALIBR_KEYS.search(text):
        return "kalibr"
    if _OPENCV_YAML.search(text) or "!!opencv-matrix" in text:
        return "opencv"
    if _KITTI_LINE.search(text):
        return "kitti"
    if looks_like_kitti_odometry(text):
        return "kitti_odometry"
    return None


def _content_format(path: Path) -> str | None:
    """:func:`_detect_text` of a readable text file, None for any other path."""
    try:
        text = read_text(path, "a calibration file")
    except CalibrationError:
        return None
    return _detect_text(text)


def _kalibr_chains(folder: Path) -> list[Path]:
    """The Kalibr chains of a folder: YAML files with Kalibr content, else ``*camchain*.yaml``."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in _CHAIN_SUFFIXES)
    chains = [p for p in files if p.is_file() and _content_format(p) == "kalibr"]
    return chains or sorted(folder.glob("*camchain*.yaml"))


def _detect_folder(path: Path) -> str:
    if (path / "metadata.yaml").is_file():
        return "rosbag"
    if path.name == "mav0" or (path / "mav0").is_dir() or (path / "cam0" / "sensor.yaml").exists():
        return "euroc"
    if (path / KITTI_FILE_NAME).is_file():
        return "kitti"
    if (path / KITTI_ODOMETRY_FILE).is_file() and _content_format(path / KITTI_ODOMETRY_FILE) in (
        None,
        "kitti_odometry",
    ):
        return "kitti_odometry"
    if any((path / n).is_file() for n in OPENCV_INTRINSICS):
        return "opencv"
    if _kalibr_chains(path):
        return "kalibr"
    raise CalibrationError(
        "folder holds no known calibration (expected mav0/, calib_cam_to_cam.txt, calib.txt, "
        "intrinsics.yml + extrinsics.yml or a Kalibr camchain .yaml)",
        path,
    )


def _detect_name(name: str) -> str | None:
    """The format a file name implies (used when the content says nothing, e.g. empty)."""
    if name == KITTI_FILE_NAME:
        return "kitti"
    if name == KITTI_ODOMETRY_FILE:
        return "kitti_odometry"
    if name == "sensor.yaml":
        return "euroc"
    if name.startswith(("intrinsics.", "extrinsics.")) and name.endswith(_OPENCV_SUFFIXES):
        return "opencv"
    if "camchain" in name and name.endswith(_CHAIN_SUFFIXES):
        return "kalibr"
    if name.endswith(".json"):
        return "json"
    if name.endswith(".bag"):
        return "rosbag"
    return None


def detect_format(path: CalibrationPath) -> str:
    """The format of ``path``: a folder by its layout, a file by its content (keys ``cam0``
    with ``intrinsics``: Kalibr; ``M1``/``K1``/``cameraMatrix1``/``R``/``T``: OpenCV; ``T_BS``:
    EuRoC; ``K_00`` lines: KITTI; a JSON object: calq), whatever its name and ``%YAML`` line;
    the name decides only for a file whose content says nothing (empty, binary)."""
    if not isinstance(path, str | Path):
        return "opencv"
    path = Path(path)
    if path.is_dir():
        return _detect_folder(path)
    fmt = _content_format(path) if path.is_file() else None
    fmt = fmt or _detect_name(path.name.lower())
    if fmt is not None:
        return fmt
    if not path.exists():
        raise CalibrationError("path does not exist, expected a calibration file or folder", path)
    text = read_text(path, "a calibration file")
    if text.lstrip().startswith("%YAML"):
        return "opencv"
    raise CalibrationError(
        "unrecognised calibration file, expected KITTI calib_cam_to_cam.txt or odometry calib.txt, "
        "EuRoC sensor.yaml, "
        "Kalibr camchain.yaml, OpenCV FileStorage (YAML, XML, JSON) or calq JSON "
        "(or pass --format)",
        path,
    )


def load_calibration(
    path: CalibrationPath,
    format: str = "auto",
    cameras: tuple[str, str] | None = None,
    rectified: bool = False,
    image_size: tuple[int, int] | None = None,
    units: str = "m",
) -> StereoCalibration:
    """Load a stereo calibration from any supported format.

    Args:
        path: a file, a folder (EuRoC sequence or ``mav0``, a folder with
            ``calib_cam_to_cam.txt``, an OpenCV ``intrinsics.yml`` + ``extrinsics.yml`` pair,
            a folder with one Kalibr chain), or two paths (the OpenCV pair).
        format: ``"auto"`` or one of :data:`FORMATS`.
        cameras: the camera pair (left, right): KITTI numbers (default ``("02", "03")``) or
            Kalibr names / numbers (default ``("cam0", "cam1")``); other formats have one pair.
        rectified: KITTI only: the calibration of the rectified ("sync") images.
        image_size: ``(width, height)`` for formats whose file may lack it (OpenCV; KITTI
            odometry, which otherwise reads it from the sequence's first image).
        units: the length unit of the file's translations, ``m``, ``cm`` or ``mm`` (OpenCV
            files are in the unit of the target's square size); the result is in metres.

    Returns:
        The calibration, ``T_right_left`` in metres; its ``source`` names the path (and the
        camera pair / mode, the transform used, the unit when not metres). A
        :class:`CalibrationWarning` reports a baseline outside 5 mm .. 3 m, and one line the
        rotations that were rounded in the file (|R^T R - I| over 1e-3, up to 0.05) and
        projected to the nearest rotations.
    """
    fmt = detect_format(path) if format == "auto" else format
    _check_options(path, fmt, format, cameras, rectified, units)
    with _one_rotation_line():
        if fmt == "opencv":
            calib = read_opencv(path, image_size=image_size)
        elif fmt == "kitti_odometry":
            calib = read_kitti_odometry(path, image_size=image_size, cameras=cameras)  # type: ignore[arg-type]
        else:
            calib = _load(Path(path), fmt, cameras, rectified)  # type: ignore[arg-type]
    if image_size is not None and tuple(image_size) != calib.image_size:
        raise CalibrationError(
            f"the file records image size {calib.width}x{calib.height}, but "
            f"{image_size[0]}x{image_size[1]} was given",
            path,
            "image_size",
        )
    calib = in_metres(calib, units)
    _warn_implausible(calib, units)
    return calib


@contextlib.contextmanager
def _one_rotation_line() -> Iterator[None]:
    """Merge the :class:`RotationWarning` of a file's rotations into one line; other warnings
    pass as they came."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    rotations = [w.message for w in caught if isinstance(w.message, RotationWarning)]
    for w in caught:
        if not isinstance(w.message, RotationWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if len(rotations) == 1:
        warnings.warn(rotations[0], stacklevel=3)
    elif rotations:
        worst = max(rotations, key=lambda r: r.deviation)
        turn = max(r.turn_deg for r in rotations)
        warnings.warn(
            f"{worst.path}: {len(rotations)} rotations not orthonormal "
            f"({', '.join(r.key for r in rotations)}), largest |R^T R - I| = "
            f"{worst.deviation:.3g} (rounded in the file?); projected to the nearest rotations, "
            f"which turn a direction by at most {turn:.3g} deg",
            CalibrationWarning,
            stacklevel=3,
        )


def _check_options(
    path: CalibrationPath,
    fmt: str,
    format: str,
    cameras: tuple[str, str] | None,
    rectified: bool,
    units: str,
) -> None:
    """Refuse options that do not fit ``fmt`` (one line naming the option)."""
    if fmt not in FORMATS:
        raise CalibrationError(
            f"unknown format {format!r}, expected auto or one of {', '.join(FORMATS)}",
            None,
            "format",
        )
    where = path if not isinstance(path, list | tuple) else None
    if units not in UNITS:
        raise CalibrationError(
            f"unknown unit {units!r}, expected one of {', '.join(UNITS)}", where, "units"
        )
    if fmt == "json" and units != "m":
        raise CalibrationError("a calq JSON is always in metres, expected units m", where, "units")
    if isinstance(path, list | tuple) and fmt != "opencv":
        raise CalibrationError(
            f"two paths are only meaningful for the OpenCV pair, not format {fmt!r}", None, "path"
        )
    if fmt != "kitti" and rectified:
        raise CalibrationError(
            f"rectified mode is defined for KITTI only, not format {fmt!r}", where, "rectified"
        )
    if fmt not in ("kitti", "kitti_odometry", "kalibr") and cameras is not None:
        raise CalibrationError(
            f"a camera pair is selectable for KITTI and Kalibr only; format {fmt!r} has one pair",
            where,
            "cameras",
        )


def in_metres(calib: StereoCalibration, units: str) -> StereoCalibration:
    """``calib`` with ``T_right_left`` read in ``units`` (m, cm, mm) converted to metres; the
    source records the unit. Metres return ``calib`` itself."""
    if units == "m":
        return calib
    return dataclasses.replace(
        calib,
        T_right_left=calib.T_right_left * UNITS[units],
        source=f"{calib.source} [units {units}, converted to m]",
    )


def _warn_implausible(calib: StereoCalibration, units: str) -> None:
    """A one-line :class:`CalibrationWarning` for a baseline outside 5 mm .. 3 m."""
    lo, hi = PLAUSIBLE_BASELINE_M
    if lo <= calib.baseline_m <= hi:
        return
    small = calib.baseline_m < lo
    others = [u for u in UNITS if (UNITS[u] > UNITS[units]) == small and u != units]
    hint = f"pass --units {' or '.join(others)}" if others else "check the file and --units"
    warnings.warn(
        f"{calib.source}: baseline {calib.baseline_m:.4f} m (read in {units}) is implausible "
        f"for a stereo rig (expected 5 mm to 3 m); if the file is in another unit, {hint} "
        "(pipeline: source.units)",
        CalibrationWarning,
        stacklevel=3,
    )


def list_cameras(path: CalibrationPath, format: str = "auto") -> tuple[str, ...]:
    """The cameras a calibration holds (Kalibr ``cam0 .. camN``, KITTI ``00 .. 03``); for
    formats with a single pair, ``()``."""
    fmt = detect_format(path) if format == "auto" else format
    if not isinstance(path, str | Path) or fmt not in ("kalibr", "kitti"):
        return ()
    path = Path(path)
    if fmt == "kalibr":
        return tuple(list_kalibr_cameras(_kalibr_file(path)))
    if path.is_dir():
        path = path / KITTI_FILE_NAME
    text = read_text(path, "a KITTI calib_cam_to_cam.txt", "K_00")
    return tuple(sorted(set(re.findall(r"^\s*K_(\d\d)\s*:", text, re.MULTILINE))))


def _kalibr_file(path: Path) -> Path:
    if not path.is_dir():
        return path
    chains = _kalibr_chains(path)
    if len(chains) != 1:
        raise CalibrationError(
            f"expected one Kalibr camchain (a .yaml with cam0, cam1) in the folder, found "
            f"{len(chains)}",
            path,
            "cam0",
        )
    return chains[0]


def _load(
    path: Path, fmt: str, cameras: tuple[str, str] | None, rectified: bool
) -> StereoCalibration:
    """Dispatch one path to the reader of ``fmt`` (all but the OpenCV pair)."""
    if fmt == "kitti":
        if path.is_dir():
            path = path / KITTI_FILE_NAME
        return read_kitti_cam_to_cam(path, cameras=cameras or DEFAULT_CAMERAS, rectified=rectified)
    if fmt == "euroc":
        return read_euroc(path)
    if fmt == "rosbag":
        from calq_datagen.bags.calibration import bag_calibration

        return bag_calibration(path)
    if fmt == "kalibr":
        return read_kalibr(_kalibr_file(path), cameras=cameras)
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
    except RecursionError:
        raise CalibrationError(
            "JSON nested too deeply to read, expected a calq calibration", path, "K_left"
        ) from None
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
    R = as_float_array(d["R_right_left"], path, "R_right_left", 9).reshape(3, 3)
    d = {**d, "R_right_left": check_rotation(R, path, "R_right_left").tolist()}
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
