"""OpenCV FileStorage stereo calibration: YAML (``%YAML:1.0``, ``!!opencv-matrix``), XML or JSON.

Either one file with ``M1 D1 M2 D2 R T``, or the split that OpenCV's ``stereo_calib`` sample
writes::

    <folder>/
      intrinsics.yml   M1 D1 M2 D2           (3x3, 1xn, 3x3, 1xn)
      extrinsics.yml   R T [R1 R2 P1 P2 Q ...] (3x3 or a 3x1 Rodrigues vector, 3x1)

(``.yaml``, ``.xml`` and ``.json`` alike). The camera matrices and distortion vectors may also
be named ``K1 K2`` or ``cameraMatrix1 cameraMatrix2`` and ``distCoeffs1 distCoeffs2``.
``R, T`` are already ``x_right = R @ x_left + T`` (``stereoCalibrate``). ``T`` is in the unit
of the calibration target's square size, which the file does not record; calq takes it as
metres unless told otherwise (``load_calibration(units=...)``, CLI ``--units``). ``D`` may have
4, 5, 8, 12 or 14 coefficients (rational / thin-prism / tilted models). An optional
``distortion_model`` string key (``radtan``/``plumb_bob`` or ``equidistant``/``fisheye``)
selects the model, default radial-tangential. The image size comes from ``image_width`` +
``image_height``, or ``imageSize``/``image_size``/``size`` (``[w, h]``), else from the
``image_size`` argument; without either it is an error, not a guess. YAML files are parsed
with PyYAML so that every error names the file, the key and the line; XML and JSON storages
are read with ``cv2.FileStorage`` into the same values, and checked by the same code.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from calq_common.errors import CalibrationError
from calq_datagen.formats._common import (
    CalqLoader,
    as_float_array,
    build_calibration,
    check_rotation,
    image_size_from,
    load_yaml,
    read_text,
)
from calq_datagen.geometry.calibration import StereoCalibration

_WHAT = "an OpenCV FileStorage YAML stereo calibration"
_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
INTRINSICS = tuple(f"intrinsics{s}" for s in _SUFFIXES)
_EXTRINSICS = tuple(f"extrinsics{s}" for s in _SUFFIXES)
_INTRINSICS = INTRINSICS
_MODELS = {
    "radtan": "radtan",
    "radial-tangential": "radtan",
    "plumb_bob": "radtan",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
}
_Finder = Callable[..., "tuple[Path, str, Any] | None"]
_KEYS = {  # StereoCalibration field: the accepted keys, the first named in errors
    "K_left": ("M1", "K1", "cameraMatrix1"),
    "K_right": ("M2", "K2", "cameraMatrix2"),
    "D_left": ("D1", "distCoeffs1"),
    "D_right": ("D2", "distCoeffs2"),
    "R_right_left": ("R",),
    "T_right_left": ("T",),
}
OPENCV_KEYS = tuple(k for names in _KEYS.values() for k in names)
_SPECIAL = re.compile(r"^[-+]?\.(nan|inf)$", re.IGNORECASE)


class _OpenCVMatrix(dict):
    """The mapping of a ``!!opencv-matrix`` node (rows, cols, dt, data)."""


class _OpenCVLoader(CalqLoader):
    """SafeLoader that understands OpenCV's ``!!opencv-matrix`` tag."""


def _construct_matrix(loader: yaml.SafeLoader, node: yaml.MappingNode) -> _OpenCVMatrix:
    return _OpenCVMatrix(loader.construct_mapping(node, deep=True))


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_matrix)


def _special_floats(values: list[Any]) -> list[Any]:
    # OpenCV writes NaN/inf as ``.Nan`` / ``.Inf``, which YAML 1.1 reads as strings.
    return [
        float(v.replace(".", "", 1)) if isinstance(v, str) and _SPECIAL.match(v) else v
        for v in values
    ]


def _matrix(value: Any, path: Path, key: str) -> np.ndarray:
    """A ``!!opencv-matrix`` (or a plain list, as a row) as a float64 (rows, cols) array."""
    if isinstance(value, _OpenCVMatrix):
        for field in ("rows", "cols", "data"):
            if field not in value:
                raise CalibrationError(f"opencv-matrix without '{field}'", path, key)
        rows, cols = value["rows"], value["cols"]
        if not (isinstance(rows, int) and isinstance(cols, int) and rows > 0 and cols > 0):
            raise CalibrationError(
                f"expected positive integer rows and cols, got {rows!r}, {cols!r}", path, key
            )
        dt = str(value.get("dt", "d"))
        if dt not in ("d", "f", "i", "u", "s", "w", "c"):
            raise CalibrationError(f"expected a one-channel dt such as 'd', got {dt!r}", path, key)
        data = value["data"]
        if not isinstance(data, list):
            raise CalibrationError(f"expected data as a list of numbers, got {data!r}", path, key)
        arr = as_float_array(_special_floats(data), path, key)
        if arr.size != rows * cols:
            raise CalibrationError(
                f"expected rows*cols = {rows * cols} numbers in data, got {arr.size}", path, key
            )
        return arr.reshape(rows, cols)
    if isinstance(value, list):
        return as_float_array(_special_floats(value), path, key).reshape(1, -1)
    raise CalibrationError(f"expected an opencv-matrix or a list, got {value!r}", path, key)


def _shaped(M: np.ndarray, shapes: Sequence[tuple[int, int]], path: Path, key: str) -> np.ndarray:
    if M.shape not in shapes:
        wanted = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise CalibrationError(
            f"expected a {wanted} matrix, got {M.shape[0]}x{M.shape[1]}", path, key
        )
    return M


def _vector(M: np.ndarray, path: Path, key: str) -> np.ndarray:
    if min(M.shape) != 1:
        raise CalibrationError(
            f"expected a 1xn or nx1 vector, got {M.shape[0]}x{M.shape[1]}", path, key
        )
    return M.reshape(-1)


def opencv_files(path: str | Path | Sequence[str | Path]) -> list[Path]:
    """The files of an OpenCV stereo calibration: one file, a folder, or two paths.

    A folder must hold ``intrinsics.yml`` + ``extrinsics.yml`` (or ``.yaml``) or exactly one
    ``.yml``/``.yaml`` file. A lone ``intrinsics.yml`` brings its ``extrinsics.yml`` sibling.
    """
    if not isinstance(path, str | Path):
        if len(path) != 2:
            raise CalibrationError(
                f"expected two paths (intrinsics, extrinsics), got {len(path)}", None, "path"
            )
        return [Path(p) for p in path]
    path = Path(path)
    if path.is_dir():
        intr = [path / n for n in _INTRINSICS if (path / n).is_file()]
        extr = [path / n for n in _EXTRINSICS if (path / n).is_file()]
        if intr or extr:
            if not (intr and extr):
                missing = "extrinsics.yml" if intr else "intrinsics.yml"
                raise CalibrationError(
                    f"file does not exist, expected {missing} next to {(intr or extr)[0].name}",
                    path / missing,
                    "R" if missing.startswith("extr") else "M1",
                )
            return [intr[0], extr[0]]
        ymls = sorted(p for p in path.iterdir() if p.suffix in _SUFFIXES[:3] and p.is_file())
        if len(ymls) != 1:
            raise CalibrationError(
                f"expected intrinsics.yml + extrinsics.yml or one .yml file, found {len(ymls)}",
                path,
            )
        return ymls
    if path.name in _INTRINSICS:
        sibling = [path.with_name(n) for n in _EXTRINSICS if path.with_name(n).is_file()]
        if sibling:
            return [path, sibling[0]]
    if path.name in _EXTRINSICS:
        sibling = [path.with_name(n) for n in _INTRINSICS if path.with_name(n).is_file()]
        if sibling:
            return [sibling[0], path]
    return [path]


def _storage_value(node: Any) -> Any:
    """A ``cv2.FileNode`` as the value PyYAML gives for the same YAML node."""
    if node.isMap():
        keys = node.keys()  # a FileNode, not a dict
        value = {k: _storage_value(node.getNode(k)) for k in keys}
        if {"rows", "cols", "data"} <= set(keys):  # XML keeps type_id as an attribute
            return _OpenCVMatrix(value)
        return value
    if node.isSeq():
        return [_storage_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def _load_storage(path: Path, first_key: str) -> dict[str, Any]:
    """An OpenCV FileStorage XML or JSON file (``cv2.FileStorage``) as a mapping of keys."""
    read_text(path, _WHAT, first_key)  # missing, empty or binary: the messages of every reader
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        root = fs.root()
        data = {k: _storage_value(root.getNode(k)) for k in root.keys()}  # noqa: SIM118 (a FileNode)
        fs.release()
    except cv2.error as exc:
        reason = " ".join(str(exc).split()).split(" error: ")[-1][:160]
        raise CalibrationError(
            f"not a readable OpenCV FileStorage ({reason}), expected {_WHAT}", path, first_key
        ) from exc
    if not data:
        raise CalibrationError(f"expected {_WHAT}, found no keys", path, first_key)
    return data


def _load_doc(path: Path) -> dict[str, Any]:
    """One file of the calibration: YAML through PyYAML (errors name the line), XML and JSON
    through ``cv2.FileStorage``."""
    first_key = "R" if path.name in _EXTRINSICS else "M1"
    if path.suffix.lower() in (".xml", ".json") and path.is_file():
        head = path.read_bytes().lstrip()[:1]
        if head in (b"<", b"{"):
            return _load_storage(path, first_key)
    return load_yaml(path, _WHAT, first_key, loader=_OpenCVLoader)


def read_opencv(
    path: str | Path | Sequence[str | Path],
    image_size: tuple[int, int] | None = None,
) -> StereoCalibration:
    """Read an OpenCV FileStorage stereo calibration.

    Args:
        path: one YAML, XML or JSON file, a folder, or ``(intrinsics.yml, extrinsics.yml)``.
        image_size: ``(width, height)`` in pixels when the files do not record it; when they
            do, it must agree.
    """
    files = opencv_files(path)
    docs = [(p, _load_doc(p)) for p in files]

    def find(*names: str) -> tuple[Path, str, Any] | None:
        for name in names:
            for p, doc in docs:
                if name in doc and doc[name] is not None:
                    return p, name, doc[name]
        return None

    values, where = _stereo_matrices(find, files)
    final_size = _final_size(find, files, image_size)
    label = ", ".join(str(p) for p in files)
    fields = {**values, "image_size": final_size, "distortion_model": _model(find)}
    return build_calibration(fields, files[0], f"{label} (OpenCV FileStorage)", where)


def _stereo_matrices(
    find: _Finder, files: list[Path]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[Path, str]]]:
    """The six StereoCalibration arrays found under any accepted key, checked for shape, and
    the ``(file, key)`` each came from."""
    where: dict[str, tuple[Path, str]] = {}
    values: dict[str, np.ndarray] = {}
    for field, names in _KEYS.items():
        hit = find(*names)
        if hit is None:
            home = files[-1] if field in ("R_right_left", "T_right_left") else files[0]
            accepted = f" (accepted names: {', '.join(names)})" if len(names) > 1 else ""
            raise CalibrationError(f"missing key{accepted}", home, names[0])
        p, key, value = hit
        M = _matrix(value, p, key)
        where[field] = (p, key)
        if field.startswith("K"):
            M = _shaped(M, [(3, 3)], p, key)
        elif field.startswith("D"):
            M = _vector(M, p, key)
        elif field == "R_right_left":
            M = _shaped(M, [(3, 3), (3, 1), (1, 3)], p, key)
            M = cv2.Rodrigues(M.reshape(3, 1))[0] if M.size == 3 else M
            M = check_rotation(M, p, key)
        else:
            M = _vector(_shaped(M, [(3, 1), (1, 3)], p, key), p, key)
        values[field] = M
    return values, where


def _model(find: _Finder) -> str:
    """The ``distortion_model`` key's model, default radial-tangential."""
    hit = find("distortion_model")
    if hit is None:
        return "radtan"
    p, key, name = hit
    if not isinstance(name, str) or name not in _MODELS:
        raise CalibrationError(
            f"unknown distortion model {name!r}, expected one of {', '.join(_MODELS)}", p, key
        )
    return _MODELS[name]


def _final_size(
    find: _Finder, files: list[Path], image_size: tuple[int, int] | None
) -> tuple[int, int]:
    """The recorded image size, checked against ``image_size``; else ``image_size``."""
    size = _file_image_size(find)
    if size is not None and image_size is not None and tuple(image_size) != size[1]:
        raise CalibrationError(
            f"the file records image size {size[1][0]}x{size[1][1]}, but "
            f"{image_size[0]}x{image_size[1]} was given",
            size[0],
            size[2],
        )
    if size is not None:
        return size[1]
    if image_size is None:
        raise CalibrationError(
            "missing image size: the file has no image_width/image_height or imageSize; "
            "pass image_size (CLI: --image-size WxH)",
            files[0],
            "image_size",
        )
    return int(image_size[0]), int(image_size[1])


def _file_image_size(find: _Finder) -> tuple[Path, tuple[int, int], str] | None:
    """``(file, (w, h), key)`` of an image size recorded in the files, or None."""
    width, height = find("image_width"), find("image_height")
    if width is not None or height is not None:
        if width is None or height is None:
            p, key, _ = next(hit for hit in (width, height) if hit is not None)
            other = "image_height" if key == "image_width" else "image_width"
            raise CalibrationError(f"expected {other} next to {key}", p, other)
        p, _, w = width
        _, _, h = height
        return p, image_size_from([w, h], p, "image_width"), "image_width"
    hit = find("imageSize", "image_size", "size")
    if hit is None:
        return None
    p, key, value = hit
    if isinstance(value, _OpenCVMatrix):
        value = _matrix(value, p, key).reshape(-1).tolist()
    return p, image_size_from(value, p, key), key


def write_opencv(path: str | Path, calib: StereoCalibration, note: str = "") -> Path:
    """Write ``calib`` as an OpenCV FileStorage stereo file (``image_width``, ``image_height``,
    ``M1 D1 M2 D2 R T``, the layout this module reads), with ``note`` as a ``calq_note`` key (one
    line, ``'`` as ``\u2019``); atomic (a temporary sibling, then a rename)."""
    from calq_common.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp) + ".yml", cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise CalibrationError("cannot write an OpenCV FileStorage file here", path)
        try:
            fs.write("image_width", int(calib.width))
            fs.write("image_height", int(calib.height))
            for key, value in (
                ("M1", calib.K_left),
                ("D1", np.asarray(calib.D_left).reshape(1, -1)),
                ("M2", calib.K_right),
                ("D2", np.asarray(calib.D_right).reshape(1, -1)),
                ("R", calib.R_right_left),
                ("T", np.asarray(calib.T_right_left).reshape(3, 1)),
            ):
                fs.write(key, np.asarray(value, np.float64))
            if note:  # FileStorage writes ' as \', which YAML readers refuse
                fs.write("calq_note", " ".join(note.split()).replace("'", "\u2019"))
        finally:
            fs.release()
        Path(str(tmp) + ".yml").replace(tmp)
    return path
