"""Helpers shared by the calibration readers and writers: text loading, checks, atomic writes.

Everything here raises :class:`~calq_common.errors.CalibrationError` with a one-line message
that names the file and, where there is one, the key.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from calq_common.atomic import atomic_path
from calq_common.errors import CalibrationError
from calq_datagen.geometry.calibration import StereoCalibration, orthonormalize

_ORTHO_QUIET = 1e-3  # the repair limit of StereoCalibration: below it, print precision
ORTHO_LIMIT = 0.05  # up to it, a rotation rounded in the file: projected, with a warning

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # the length unit of a file's translations, in metres


class CalibrationWarning(UserWarning):
    """A calibration that loads but looks wrong (implausible baseline, inconsistent chain)."""


class RotationWarning(CalibrationWarning):
    """A rotation of the file rounded beyond print precision, projected to the nearest one
    (``load_calibration`` merges a file's into one line). Carries the numbers."""

    def __init__(self, path: Path, key: str, deviation: float, turn_deg: float):
        self.path, self.key, self.deviation, self.turn_deg = path, key, deviation, turn_deg
        super().__init__(
            f"{path} [{key}]: rotation not orthonormal, |R^T R - I| = {deviation:.3g} (rounded in "
            f"the file?); projected to the nearest rotation, which turns a direction by at most "
            f"{turn_deg:.3g} deg"
        )


class CalqLoader(yaml.SafeLoader):
    """SafeLoader that also reads ``4.6e2`` and ``-11006339056724425e-17`` as floats.

    YAML 1.1 (PyYAML) resolves a float only with a dot and a signed exponent, so numbers that
    C and Python print (and that OpenCV, Kalibr and OpenVINS files hold) would be strings.
    """


CalqLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def read_text(path: Path, what: str, first_key: str | None = None) -> str:
    """The UTF-8 text of ``path``; CalibrationError for a missing, empty or binary file.

    Args:
        path: the file to read.
        what: what the file should be, for messages (e.g. ``"KITTI calib_cam_to_cam.txt"``).
        first_key: the first key a reader looks for, named in the message of an empty or binary
            file so that every message names a key.
    """
    if not path.exists():
        raise CalibrationError(f"file does not exist, expected {what}", path, first_key)
    if not path.is_file():
        raise CalibrationError(f"not a regular file, expected {what}", path, first_key)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read ({exc.strerror}), expected {what}", path) from exc
    if not data.strip():
        raise CalibrationError(f"empty file, expected {what}", path, first_key)
    if b"\x00" in data:
        raise CalibrationError(f"binary data, expected {what} as text", path, first_key)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(
            f"not UTF-8 text (byte {exc.start}), expected {what} as text", path, first_key
        ) from exc


def _flatten(value: Any) -> list[Any]:
    if isinstance(value, list | tuple | np.ndarray):
        out: list[Any] = []
        for v in value:
            out.extend(_flatten(v))
        return out
    return [value]


def as_float_array(value: Any, path: Path, key: str, n: int | None = None) -> np.ndarray:
    """``value`` (a number or a possibly nested, possibly ragged list) as flat float64 (m,).

    Raises CalibrationError naming ``key`` for non-numeric entries, NaN/inf, or when ``n`` is
    given and the count differs.
    """
    if value is None or isinstance(value, str | bytes | Mapping):
        raise CalibrationError(f"expected a list of numbers, got {value!r}", path, key)
    flat = _flatten(value)
    for v in flat:
        if isinstance(v, bool) or not isinstance(v, int | float | np.number):
            raise CalibrationError(f"expected numbers, got {v!r}", path, key)
    try:
        arr = np.asarray(flat, dtype=np.float64)
    except OverflowError as exc:
        raise CalibrationError("expected finite numbers, found one too large", path, key) from exc
    if n is not None and arr.size != n:
        raise CalibrationError(f"expected {n} numbers, got {arr.size}", path, key)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError("expected finite numbers, found NaN or inf", path, key)
    return arr


def parse_numbers(text: str, path: Path, key: str, n: int | None = None) -> np.ndarray:
    """Whitespace-separated numbers in ``text`` as float64 (n,); errors name ``key``."""
    parts = text.split()
    values = []
    for p in parts:
        try:
            values.append(float(p))
        except ValueError as exc:
            raise CalibrationError(f"expected numbers, got {p!r}", path, key) from exc
    return as_float_array(values, path, key, n)


def check_rotation(R: np.ndarray, path: Path, key: str) -> np.ndarray:
    """``R`` (3, 3) checked as a rotation: returned as it is within print precision
    (|R^T R - I| <= 1e-3, which StereoCalibration repairs silently), projected to the nearest
    rotation (SVD, det +1) with a :class:`RotationWarning` up to :data:`ORTHO_LIMIT` (a file
    rounded to few decimals), refused beyond it or with det <= 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise CalibrationError(f"expected a 3x3 rotation, got shape {R.shape}", path, key)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not err <= ORTHO_LIMIT or det <= 0:
        raise CalibrationError(
            f"expected an orthonormal rotation with det +1, got |R^T R - I| = {err:.3g}, "
            f"det = {det:.6g}",
            path,
            key,
        )
    if err <= _ORTHO_QUIET:
        return R
    warnings.warn(RotationWarning(path, key, err, _projection_turn_deg(R)), stacklevel=2)
    return orthonormalize(R)


def _projection_turn_deg(R: np.ndarray) -> float:
    """The largest angle (degrees) between ``R v`` and ``P v`` over directions ``v``, ``P``
    the nearest rotation to ``R`` (3, 3, det > 0). ``R = P S`` with ``S`` symmetric, singular
    values ``s``: the angle is ``atan((s_max - s_min) / (2 sqrt(s_max s_min)))``."""
    s = np.linalg.svd(R, compute_uv=False)
    return float(np.degrees(np.arctan((s[0] - s[-1]) / (2.0 * np.sqrt(s[0] * s[-1])))))


def check_transform(M: np.ndarray, path: Path, key: str) -> np.ndarray:
    """Check a homogeneous (4, 4) rigid transform: last row [0 0 0 1] and the rotation block
    (:func:`check_rotation`: the result holds the projected rotation of a rounded file)."""
    M = np.array(M, dtype=np.float64)
    if M.shape != (4, 4):
        raise CalibrationError(f"expected a 4x4 transform, got shape {M.shape}", path, key)
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise CalibrationError(f"expected last row [0, 0, 0, 1], got {M[3].tolist()}", path, key)
    M[:3, :3] = check_rotation(M[:3, :3], path, key)
    return M


def build_calibration(
    fields: Mapping[str, Any],
    path: Path,
    source: str,
    keys: Mapping[str, str | tuple[Path, str]],
) -> StereoCalibration:
    """``StereoCalibration(**fields, source=source)``, re-raising its errors with file keys.

    ``keys`` maps a StereoCalibration field (``K_left``) to the file key it came from (``K_02``),
    or to ``(file, key)`` when it came from another file than ``path``, so that a validation
    error names the file and the key the user must fix.
    """
    try:
        return StereoCalibration(**fields, source=source)
    except CalibrationError as exc:
        prefix = str(CalibrationError("", exc.path, exc.key))
        text = str(exc)
        message = text[len(prefix) :] if text.startswith(prefix) else text
        where = keys.get(exc.key or "", exc.key)
        file_path, key = where if isinstance(where, tuple) else (path, where)
        raise CalibrationError(message, file_path, key) from exc


def rigid_inverse(M: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform ``[R t; 0 1]``: ``[R^T, -R^T t; 0 1]``."""
    R, t = M[:3, :3], M[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


def intrinsic_matrix(fu: float, fv: float, cu: float, cv: float) -> np.ndarray:
    """Pinhole ``K`` (3, 3), pixels, from focal lengths and principal point (zero skew)."""
    return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]], dtype=np.float64)


def format_float(v: float) -> str:
    """``v`` in KITTI's ``%e`` look, with as many digits (>= 6) as reading back exactly needs."""
    v = float(v)
    for digits in range(6, 18):
        text = f"{v:.{digits}e}"
        if float(text) == v:
            return text
    return repr(v)


def atomic_write(path: Path, write: Callable[[Any], None], what: str) -> Path:
    """Write ``path`` through ``write(file)`` under a temporary name, fsync, then rename.

    On any error the temporary file is removed and nothing appears under the final name.
    """
    path = Path(path)
    try:
        with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
            write(f)
    except OSError as exc:
        raise CalibrationError(f"cannot write {what} ({exc.strerror or exc})", path) from exc
    return path


_TOP_KEY = re.compile(r"^([A-Za-z_][\w\-]*)\s*:")


def _key_at_line(text: str, line: int) -> str | None:
    """The last top-level ``key:`` at or above ``line`` (0-based) of a YAML text."""
    lines = text.splitlines()
    for i in range(min(line, len(lines) - 1), -1, -1):
        m = _TOP_KEY.match(lines[i])
        if m:
            return m.group(1)
    return None


def load_yaml(
    path: Path,
    what: str,
    first_key: str | None = None,
    loader: type[yaml.SafeLoader] = CalqLoader,
) -> dict[str, Any]:
    """Parse a YAML mapping from ``path``; CalibrationError naming the file and the nearest key.

    A leading OpenCV-style ``%YAML:1.0`` directive (not valid YAML 1.1) is blanked out first,
    keeping line numbers.
    """
    text = read_text(path, what, first_key)
    lines = text.splitlines(keepends=True)
    if lines and lines[0].lstrip().startswith("%YAML"):
        lines[0] = "\n"
    body = "".join(lines)
    try:
        data = yaml.load(body, Loader=loader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        line = mark.line if mark is not None else 0
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise CalibrationError(
            f"YAML syntax error at line {line + 1} ({problem}), expected {what}",
            path,
            _key_at_line(body, line) or first_key,
        ) from exc
    except RecursionError:
        raise CalibrationError(
            f"YAML nested too deeply to read, expected {what}", path, first_key
        ) from None
    if not isinstance(data, dict):
        raise CalibrationError(
            f"expected {what} (a YAML mapping of keys), got a YAML {type(data).__name__}",
            path,
            first_key,
        )
    return data


def require(mapping: Mapping[str, Any], key: str, path: Path, name: str | None = None) -> Any:
    """``mapping[key]``; CalibrationError naming ``name`` (default ``key``) when missing."""
    if not isinstance(mapping, Mapping):
        raise CalibrationError(f"expected a mapping, got {mapping!r}", path, name or key)
    if key not in mapping or mapping[key] is None:
        raise CalibrationError("missing key", path, name or key)
    return mapping[key]


def image_size_from(value: Any, path: Path, key: str) -> tuple[int, int]:
    """``[width, height]`` as two positive integers."""
    wh = as_float_array(value, path, key, 2)
    if np.any(wh != np.round(wh)) or np.any(wh <= 0):
        raise CalibrationError(
            f"expected [width, height] as two positive integers, got {wh.tolist()}", path, key
        )
    return int(wh[0]), int(wh[1])


def check_same_camera_kind(
    left: Mapping[str, Any],
    right: Mapping[str, Any],
    path: Path,
    key_prefix: str = "",
    left_name: str = "cam0",
) -> None:
    """The right camera has the left's distortion ``model`` and image ``size``.

    ``key_prefix`` names where the right camera's keys live (``"cam1."`` in a camchain);
    ``left_name`` names the left camera in messages.
    """
    if right["model"] != left["model"]:
        raise CalibrationError(
            f"expected the distortion model of {left_name} ({left['model']}), got {right['model']}",
            path,
            f"{key_prefix}distortion_model",
        )
    if right["size"] != left["size"]:
        raise CalibrationError(
            f"expected the resolution of {left_name} {list(left['size'])}, got "
            f"{list(right['size'])}",
            path,
            f"{key_prefix}resolution",
        )


def stereo_fields(
    left: Mapping[str, Any], right: Mapping[str, Any], T_right_left: np.ndarray
) -> dict[str, Any]:
    """:func:`build_calibration`'s values from two read cameras (``K``, ``D``, ``size``,
    ``model``) and the 4x4 left-to-right transform."""
    return {
        "K_left": left["K"],
        "D_left": left["D"],
        "K_right": right["K"],
        "D_right": right["D"],
        "R_right_left": T_right_left[:3, :3],
        "T_right_left": T_right_left[:3, 3],
        "image_size": left["size"],
        "distortion_model": left["model"],
    }


def yaml_with_note(data: Mapping[str, Any], note: str, original: str = "") -> str:
    """``data`` as YAML text (block mappings, flow lists of numbers, floats in the shortest text
    that round-trips float64, keys in their order) under one ``#`` comment line carrying
    ``note``; a ``%YAML`` directive that opens ``original`` opens the result too (OpenCV-based
    readers need it). A corrected file's note is a comment, not a key: readers that walk all
    top-level keys (Kalibr's ``camN``) meet none they do not know."""
    head = original.lstrip().splitlines()[0] if original.strip() else ""
    lines = [head] if head.startswith("%YAML") else []
    lines.append("# " + " ".join(note.split()))
    body = yaml.safe_dump(dict(data), sort_keys=False, default_flow_style=None, width=100)
    return "\n".join(lines) + "\n" + body
