"""KITTI raw ``calib_cam_to_cam.txt``: reader (raw and rectified modes) and writer.

Layout (one ``key: numbers`` line each, camera ``i`` in ``00 .. 03``)::

    calib_time: 09-Jan-2012 13:57:47
    corner_dist: 9.950000e-02
    S_i: w h                    raw image size, pixels
    K_i: 9 numbers              (3, 3) row-major, pixels
    D_i: k1 k2 p1 p2 k3         radial-tangential, OpenCV order
    R_i: 9 numbers, T_i: 3      reference camera 00 -> camera i: x_i = R_i @ x_00 + T_i, metres
    S_rect_i: w h               rectified image size
    R_rect_i: 9 numbers         rectifying rotation of camera i
    P_rect_i: 12 numbers        (3, 4) projection of the rectified camera i

Raw mode (left ``a``, right ``b``): ``R = R_b @ R_a.T``, ``T = T_b - R @ T_a``, intrinsics
``K_a, D_a, K_b, D_b``, size ``S_a``. Rectified mode ("sync" images): ``K = P_rect[:, :3]``,
``D = 0``, ``R = I``, ``T = ((P_rect_b[0, 3] - P_rect_a[0, 3]) / fx, 0, 0)``, size
``S_rect_a``. See ``../shared/docs/method.md``, section 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    atomic_write,
    build_calibration,
    check_rotation,
    format_float,
    parse_numbers,
    read_text,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.transforms import stereo_rectify

FILE_NAME = "calib_cam_to_cam.txt"
DEFAULT_CAMERAS = ("02", "03")
_WHAT = "a KITTI calib_cam_to_cam.txt"


def check_cameras(
    cameras: tuple[str, str] | list[str], path: Path | None = None
) -> tuple[str, str]:
    """Normalise a camera pair like ``("2", "03")`` to ``("02", "03")``; two distinct numbers."""
    try:
        a, b = (str(c).strip().zfill(2) for c in cameras)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(
            f"expected two camera numbers like ('02', '03'), got {cameras!r}", path, "cameras"
        ) from exc
    if not (a.isdigit() and b.isdigit()) or a == b:
        raise CalibrationError(
            f"expected two different camera numbers like ('02', '03'), got {cameras!r}",
            path,
            "cameras",
        )
    return a, b


def parse_cam_to_cam(text: str, path: Path) -> dict[str, str]:
    """The ``key: value`` lines of a calib_cam_to_cam file, values as unparsed text."""
    entries: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise CalibrationError(
                f"line {lineno}: expected 'KEY: numbers', got {line.strip()[:40]!r}", path
            )
        if key in entries:
            raise CalibrationError(f"line {lineno}: duplicate key", path, key)
        entries[key] = value
    return entries


def _numbers(entries: dict[str, str], key: str, n: int, path: Path) -> np.ndarray:
    if key not in entries:
        raise CalibrationError(f"missing key, expected {n} numbers", path, key)
    return parse_numbers(entries[key], path, key, n)


def _size(entries: dict[str, str], key: str, path: Path) -> tuple[int, int]:
    wh = _numbers(entries, key, 2, path)
    if np.any(wh != np.round(wh)) or np.any(wh <= 0):
        raise CalibrationError(f"expected two positive integers, got {wh.tolist()}", path, key)
    return int(wh[0]), int(wh[1])


def _same_size(
    entries: dict[str, str], prefix: str, cameras: tuple[str, str], path: Path
) -> tuple[int, int]:
    size_left = _size(entries, f"{prefix}{cameras[0]}", path)
    size_right = _size(entries, f"{prefix}{cameras[1]}", path)
    if size_left != size_right:
        raise CalibrationError(
            f"expected the size of {prefix}{cameras[0]} {size_left}, got {size_right}",
            path,
            f"{prefix}{cameras[1]}",
        )
    return size_left


def read_kitti_cam_to_cam(
    path: str | Path,
    cameras: tuple[str, str] = DEFAULT_CAMERAS,
    rectified: bool = False,
) -> StereoCalibration:
    """Read a KITTI ``calib_cam_to_cam.txt`` as the stereo pair ``cameras`` (left, right).

    Args:
        path: the file.
        cameras: KITTI camera numbers of the left and right camera (default colour pair).
        rectified: False for raw ("extract") images; True for rectified ("sync") images.

    Returns:
        The calibration; ``source`` names the file, the pair and the mode.
    """
    path = Path(path)
    left, right = check_cameras(cameras, path)
    text = read_text(path, _WHAT, f"K_{left}")
    entries = parse_cam_to_cam(text, path)
    mode = "rectified" if rectified else "raw"
    source = f"{path} (KITTI cameras {left},{right}, {mode})"
    if rectified:
        P_left = _numbers(entries, f"P_rect_{left}", 12, path).reshape(3, 4)
        P_right = _numbers(entries, f"P_rect_{right}", 12, path).reshape(3, 4)
        fx = P_left[0, 0]
        if fx <= 0:
            raise CalibrationError(
                f"expected a positive focal length, got {fx}", path, f"P_rect_{left}"
            )
        fields = {
            "K_left": P_left[:, :3],
            "D_left": np.zeros(5),
            "K_right": P_right[:, :3],
            "D_right": np.zeros(5),
            "R_right_left": np.eye(3),
            "T_right_left": np.array([(P_right[0, 3] - P_left[0, 3]) / fx, 0.0, 0.0]),
            "image_size": _same_size(entries, "S_rect_", (left, right), path),
        }
        keys = {
            "K_left": f"P_rect_{left}",
            "K_right": f"P_rect_{right}",
            "T_right_left": f"P_rect_{right}",
        }
        return build_calibration(fields, path, source, keys)

    K_left = _numbers(entries, f"K_{left}", 9, path).reshape(3, 3)
    K_right = _numbers(entries, f"K_{right}", 9, path).reshape(3, 3)
    D_left = _numbers_any(entries, f"D_{left}", path)
    D_right = _numbers_any(entries, f"D_{right}", path)
    R_left = check_rotation(
        _numbers(entries, f"R_{left}", 9, path).reshape(3, 3), path, f"R_{left}"
    )
    R_right = check_rotation(
        _numbers(entries, f"R_{right}", 9, path).reshape(3, 3), path, f"R_{right}"
    )
    T_left = _numbers(entries, f"T_{left}", 3, path)
    T_right = _numbers(entries, f"T_{right}", 3, path)
    R_right_left = R_right @ R_left.T
    fields = {
        "K_left": K_left,
        "D_left": D_left,
        "K_right": K_right,
        "D_right": D_right,
        "R_right_left": R_right_left,
        "T_right_left": T_right - R_right_left @ T_left,
        "image_size": _same_size(entries, "S_", (left, right), path),
    }
    keys = {
        "K_left": f"K_{left}",
        "K_right": f"K_{right}",
        "D_left": f"D_{left}",
        "D_right": f"D_{right}",
        "R_right_left": f"R_{right}",
        "T_right_left": f"T_{right}",
    }
    return build_calibration(fields, path, source, keys)


def _numbers_any(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    if key not in entries:
        raise CalibrationError("missing key, expected distortion coefficients", path, key)
    return parse_numbers(entries[key], path, key)


def _line(key: str, values: np.ndarray) -> str:
    return f"{key}:" + "".join(f" {format_float(v)}" for v in np.asarray(values).reshape(-1)) + "\n"


def write_kitti_cam_to_cam(
    path: str | Path,
    calib: StereoCalibration,
    cameras: tuple[str, str] = DEFAULT_CAMERAS,
    alpha: float = 0.0,
    calib_time: str = "01-Jan-1970 00:00:00",
    corner_dist_m: float | None = None,
) -> Path:
    """Write ``calib`` as a KITTI ``calib_cam_to_cam.txt`` for the pair ``cameras``; atomic.

    The left camera is the reference: ``R_left = I``, ``T_left = 0``, ``R_right = R_right_left``,
    ``T_right = T_right_left``, so :func:`read_kitti_cam_to_cam` (raw mode) reads back an equal
    calibration (numbers are written in the shortest text that round-trips float64). The
    rectified lines (``S_rect``, ``R_rect``, ``P_rect``) come from ``cv2.stereoRectify`` with
    ``CALIB_ZERO_DISPARITY`` and ``alpha`` at the raw image size, the left camera's ``P_rect``
    with zero offset as in the rectified frame of the reference camera (a horizontal rig is
    assumed, as in KITTI; for a vertical one the raw lines still round-trip but the rectified
    lines describe vertical rectification). Only the two cameras of
    the pair are written (no ``corner_dist`` line unless ``corner_dist_m`` is given).

    Args:
        path: the file to write (parent folder must exist).
        calib: a radial-tangential calibration (KITTI has no other distortion model).
        cameras: the KITTI camera numbers to write for left and right.
        alpha: stereoRectify free scaling (0: valid pixels only, 1: all source pixels).
        calib_time: the ``calib_time`` header text.
        corner_dist_m: checkerboard corner distance for a ``corner_dist`` line, or None for none.

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    left, right = check_cameras(cameras, path)
    if "\n" in calib_time or "\r" in calib_time:
        raise CalibrationError(f"expected one line, got {calib_time!r}", path, "calib_time")
    if calib.distortion_model != "radtan":
        raise CalibrationError(
            f"KITTI calib_cam_to_cam.txt holds radial-tangential distortion only, got "
            f"{calib.distortion_model!r}",
            path,
            "distortion_model",
        )
    rect = stereo_rectify(calib, alpha)
    R1, R2, P1, P2 = rect.R1, rect.R2, rect.P1, rect.P2
    for key, M in ((f"P_rect_{left}", P1), (f"P_rect_{right}", P2), (f"R_rect_{left}", R1)):
        if not np.all(np.isfinite(M)):
            raise CalibrationError(
                f"cv2.stereoRectify gave non-finite values (alpha={alpha}); the distortion may be "
                "too strong to rectify",
                path,
                key,
            )
    size = np.asarray(calib.image_size, dtype=np.float64)
    cams = (
        (left, calib.K_left, calib.D_left, np.eye(3), np.zeros(3), R1, P1),
        (right, calib.K_right, calib.D_right, calib.R_right_left, calib.T_right_left, R2, P2),
    )

    def write(f: IO[str]) -> None:
        f.write(f"calib_time: {calib_time}\n")
        if corner_dist_m is not None:
            f.write(_line("corner_dist", np.array([corner_dist_m])))
        for cam, K, D, R, T, R_rect, P_rect in cams:
            f.write(_line(f"S_{cam}", size))
            f.write(_line(f"K_{cam}", K))
            f.write(_line(f"D_{cam}", D))
            f.write(_line(f"R_{cam}", R))
            f.write(_line(f"T_{cam}", T))
            f.write(_line(f"S_rect_{cam}", size))
            f.write(_line(f"R_rect_{cam}", R_rect))
            f.write(_line(f"P_rect_{cam}", P_rect))

    return atomic_write(path, write, _WHAT)


NOTE_KEY = "calq_note"
"""The line a corrected file carries its note on (``calq_note: text``): the reader, like KITTI's
devkit and pykitti, skips a line whose value is not numbers (as it does ``calib_time``)."""


def write_kitti_corrected(
    path: str | Path,
    source: str | Path,
    calib: StereoCalibration,
    note: str,
    cameras: tuple[str, str] = DEFAULT_CAMERAS,
) -> Path:
    """A copy of the KITTI ``calib_cam_to_cam.txt`` ``source`` whose pair ``cameras`` reads
    (raw mode) as ``calib``'s extrinsics; atomic.

    Only the right camera's ``R_b``, ``T_b`` lines change: ``R_b = R' R_a^-T`` (``R' R_a`` for an
    orthonormal ``R_a``), ``T_b = T' + (R_b R_a^T) T_a`` (the reader's own product, so that it
    reads ``R', T'`` back exactly), ``a`` the left camera as the file has it. Every other line
    (the other cameras' and the rectified lines ``S_rect``, ``R_rect``, ``P_rect``, which
    describe the rectified images as published) is copied as it is. ``note`` (one line) and
    what this file changed go on a ``calq_note:`` line after ``calib_time`` (one in ``source``
    is replaced).
    """
    path, source = Path(path), Path(source)
    if source.is_dir():
        source = source / FILE_NAME
    left, right = check_cameras(cameras, source)
    text = read_text(source, _WHAT, f"K_{left}")
    entries = parse_cam_to_cam(text, source)
    R_a = check_rotation(
        _numbers(entries, f"R_{left}", 9, source).reshape(3, 3), source, f"R_{left}"
    )
    T_a = _numbers(entries, f"T_{left}", 3, source)
    R_b = np.linalg.solve(R_a, np.asarray(calib.R_right_left, np.float64).T).T  # R' R_a^-T
    T_b = np.asarray(calib.T_right_left, np.float64).reshape(3) + (R_b @ R_a.T) @ T_a
    changed = {f"R_{right}": _line(f"R_{right}", R_b), f"T_{right}": _line(f"T_{right}", T_b)}
    for key in changed:
        _numbers(entries, key, 9 if key.startswith("R") else 3, source)  # present and valid
    what = (
        f"{note}; this file: R_{right}, T_{right} changed (camera {right} moved, the others "
        "kept), the S_rect/R_rect/P_rect lines unchanged (they describe the published "
        "rectified images)"
    )
    note_line = f"{NOTE_KEY}: {' '.join(what.split())}\n"
    out: list[str] = []
    for line in text.splitlines(keepends=True):
        key = line.partition(":")[0].strip()
        if key == NOTE_KEY:
            continue
        out.append(changed.get(key, line if line.endswith("\n") else line + "\n"))
        if key == "calib_time":
            out.append(note_line)
    if note_line not in out:
        out.insert(0, note_line)

    def write(f: IO[str]) -> None:
        f.writelines(out)

    return atomic_write(path, write, _WHAT)
