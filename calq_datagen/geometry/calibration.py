"""The stereo calibration model, and the one statement of calq's conventions.

Conventions (``../shared/docs/method.md``, section 2):

- Per camera: ``K`` (3, 3) float64 in pixels; ``D`` distortion in OpenCV order
  (``k1 k2 p1 p2 [k3 ...]`` for ``radtan``; ``k1 k2 k3 k4`` for ``equidistant``, the fisheye
  model of ``cv2.fisheye``); ``image_size`` is ``(width, height)`` in pixels.
- Extrinsics ``R_right_left, T_right_left`` map a point from the left camera frame into the
  right camera frame: ``x_right = R_right_left @ x_left + T_right_left``, ``T`` in metres (the
  OpenCV ``stereoRectify`` convention). Intrinsics and distortion are assumed correct; only
  extrinsics drift.

A :class:`StereoCalibration` is immutable: arrays are copied and made read-only, and
:meth:`StereoCalibration.with_extrinsics` returns a new object.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import CalibrationError

DISTORTION_MODELS = ("radtan", "equidistant")
_RADTAN_LENGTHS = (0, 4, 5, 8, 12, 14)
_ORTHO_REPAIR_LIMIT = 1e-3  # larger deviations from orthonormality are an error, not noise
_ORTHO_TOL = 1e-6
_MIN_BASELINE_M = 1e-6  # a micrometre: below it the cameras coincide and nothing is defined


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def rotation_angle_rad(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles (radians) of the rotations ``R`` (..., 3, 3): the norms of their rotation vectors.

    Returns an array of shape ``R.shape[:-2]`` (0-d for one (3, 3) rotation). ``atan2`` of the
    sine and cosine parts, so exact near 0 where ``arccos`` of the trace would lose precision.
    """
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = np.linalg.norm(skew, axis=-1) / 2.0
    angle: NDArray[np.float64] = np.arctan2(s, np.clip(c, -1.0, 1.0))
    return angle


def orthonormalize(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Nearest rotation matrix to ``R`` (3, 3) in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(R)
    Rn: NDArray[np.float64] = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


def _check_matrix(name: str, a: Any, shape: tuple[int, ...], source: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"expected numbers, got {a!r}", source or None, name) from exc
    if arr.shape != shape:
        raise CalibrationError(f"expected shape {shape}, got {arr.shape}", source or None, name)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError("expected finite values, found NaN or inf", source or None, name)
    return arr


def _check_intrinsics(name: str, value: Any, source: str) -> NDArray[np.float64]:
    K = _check_matrix(name, value, (3, 3), source)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(
            f"expected positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}", source or None, name
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or K[0, 0] == 0:
        raise CalibrationError("expected last row [0, 0, 1] and K[1, 0] = 0", source or None, name)
    return K


def _check_distortion(name: str, D: Any, model: str, source: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(D, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"expected numbers, got {D!r}", source or None, name) from exc
    allowed = (4,) if model == "equidistant" else _RADTAN_LENGTHS
    if arr.size not in allowed:
        raise CalibrationError(
            f"expected {' or '.join(map(str, allowed))} coefficients for model {model!r}, "
            f"got {arr.size}",
            source or None,
            name,
        )
    if not np.all(np.isfinite(arr)):
        raise CalibrationError("expected finite values, found NaN or inf", source or None, name)
    return arr


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated stereo pair; see the module docstring for frames and units.

    Attributes:
        K_left, K_right: (3, 3) float64, pixels.
        D_left, D_right: (n,) float64, OpenCV order for ``distortion_model``.
        R_right_left: (3, 3) float64 rotation, left camera frame -> right camera frame.
        T_right_left: (3,) float64, metres: ``x_right = R_right_left @ x_left + T_right_left``.
        image_size: ``(width, height)`` of the raw images, pixels.
        distortion_model: ``"radtan"`` or ``"equidistant"``.
        source: where the calibration came from (a path and a note), informational.
    """

    K_left: NDArray[np.float64]
    D_left: NDArray[np.float64]
    K_right: NDArray[np.float64]
    D_right: NDArray[np.float64]
    R_right_left: NDArray[np.float64]
    T_right_left: NDArray[np.float64]
    image_size: tuple[int, int]
    distortion_model: str = "radtan"
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        src = self.source
        if self.distortion_model not in DISTORTION_MODELS:
            raise CalibrationError(
                f"unknown distortion model {self.distortion_model!r}, expected one of "
                f"{', '.join(DISTORTION_MODELS)}",
                src or None,
                "distortion_model",
            )
        try:
            w, h = (int(v) for v in self.image_size)
            ok = [w, h] == [float(v) for v in self.image_size]
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok or w <= 0 or h <= 0:
            raise CalibrationError(
                f"expected (width, height) as two positive integers, got {self.image_size!r}",
                src or None,
                "image_size",
            )
        R = _check_matrix("R_right_left", self.R_right_left, (3, 3), src)
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > _ORTHO_REPAIR_LIMIT or np.linalg.det(R) <= 0:
            raise CalibrationError(
                f"expected an orthonormal rotation with det +1, got |R^T R - I| = {err:.3g}, "
                f"det = {np.linalg.det(R):.6g}",
                src or None,
                "R_right_left",
            )
        if err > 1e-12:
            R = orthonormalize(R)
        if abs(np.linalg.det(R) - 1.0) > _ORTHO_TOL:
            raise CalibrationError("expected det(R) = +1", src or None, "R_right_left")
        T = _check_matrix("T_right_left", np.asarray(self.T_right_left).reshape(-1), (3,), src)
        if np.linalg.norm(T) < _MIN_BASELINE_M:
            raise CalibrationError(
                f"expected a non-zero baseline, got |T_right_left| = {np.linalg.norm(T):.3g} m "
                "(the two cameras coincide)",
                src or None,
                "T_right_left",
            )
        model = self.distortion_model
        values = {
            "K_left": _check_intrinsics("K_left", self.K_left, src),
            "K_right": _check_intrinsics("K_right", self.K_right, src),
            "D_left": _check_distortion("D_left", self.D_left, model, src),
            "D_right": _check_distortion("D_right", self.D_right, model, src),
            "R_right_left": R,
            "T_right_left": T,
        }
        for name, value in values.items():
            object.__setattr__(self, name, _frozen(value))
        object.__setattr__(self, "image_size", (w, h))

    # -- derived quantities -------------------------------------------------------------

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def baseline_m(self) -> float:
        """Distance between the camera centres, metres."""
        return float(np.linalg.norm(self.T_right_left))

    @property
    def rotation_angle_deg(self) -> float:
        """Angle of the relative rotation between the cameras, degrees."""
        return float(np.degrees(rotation_angle_rad(self.R_right_left)))

    @property
    def T_right_left_4x4(self) -> NDArray[np.float64]:
        """Homogeneous (4, 4) transform, left camera frame -> right camera frame."""
        M = np.eye(4)
        M[:3, :3] = self.R_right_left
        M[:3, 3] = self.T_right_left
        return M

    def with_extrinsics(
        self, R_right_left: NDArray[np.float64], T_right_left: NDArray[np.float64]
    ) -> StereoCalibration:
        """A new calibration with the same intrinsics and other extrinsics."""
        return StereoCalibration(
            K_left=self.K_left,
            D_left=self.D_left,
            K_right=self.K_right,
            D_right=self.D_right,
            R_right_left=R_right_left,
            T_right_left=T_right_left,
            image_size=self.image_size,
            distortion_model=self.distortion_model,
            source=self.source,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StereoCalibration):
            return NotImplemented
        return self.to_dict(include_source=False) == other.to_dict(include_source=False)

    def __hash__(self) -> int:
        return hash(self.to_json(include_source=False))

    # -- serialisation (exact: float64 values survive JSON through repr) ---------------

    def to_dict(self, include_source: bool = True) -> dict[str, Any]:
        d: dict[str, Any] = {
            "K_left": self.K_left.tolist(),
            "D_left": self.D_left.tolist(),
            "K_right": self.K_right.tolist(),
            "D_right": self.D_right.tolist(),
            "R_right_left": self.R_right_left.tolist(),
            "T_right_left": self.T_right_left.tolist(),
            "image_size": list(self.image_size),
            "distortion_model": self.distortion_model,
        }
        if include_source:
            d["source"] = self.source
        return d

    def to_json(self, include_source: bool = True, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(include_source), indent=indent, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str | None = None) -> StereoCalibration:
        required = (
            "K_left",
            "D_left",
            "K_right",
            "D_right",
            "R_right_left",
            "T_right_left",
            "image_size",
        )
        for key in required:
            if key not in d:
                raise CalibrationError("missing key", source, key)
        arrays = {}
        for key in required[:-1]:
            try:
                arrays[key] = np.asarray(d[key], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"expected numbers, got {d[key]!r}", source, key) from exc
        size = d["image_size"]
        if not isinstance(size, list | tuple):
            raise CalibrationError(f"expected [width, height], got {size!r}", source, "image_size")
        return cls(
            **arrays,
            image_size=tuple(size),
            distortion_model=d.get("distortion_model", "radtan"),
            source=d.get("source", source or ""),
        )

    @classmethod
    def from_json(cls, text: str, source: str | None = None) -> StereoCalibration:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(
                f"not valid JSON ({exc.msg}, line {exc.lineno})", source
            ) from exc
        if not isinstance(d, dict):
            raise CalibrationError("expected a JSON object", source)
        return cls.from_dict(d, source=source)
