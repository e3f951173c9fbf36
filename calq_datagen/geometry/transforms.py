"""Rectifying transforms of a stereo calibration (method section 4), pinhole and fisheye.

Frames: ``R1`` (``R_rect_left``) takes a point from the unrectified left camera frame into the
rectified left frame, ``R2`` (``R_rect_right``) likewise for the right camera; ``P1, P2`` (3, 4)
project rectified-frame points to rectified pixels (``CALIB_ZERO_DISPARITY``: both share the
principal point). ``radtan`` calibrations go through ``cv2.stereoRectify``, ``equidistant`` ones
through ``cv2.fisheye.stereoRectify``.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError
from calq_datagen.geometry.calibration import StereoCalibration

DEFAULT_ALPHA = 0.0
"""Default free-scaling parameter: ``alpha`` of ``cv2.stereoRectify`` (radtan) or ``balance``
of ``cv2.fisheye.stereoRectify`` (equidistant). 0 zooms in so that (nearly) only valid pixels
remain; the validity crop removes the rest."""

SIDES = ("left", "right")

Matrix = NDArray[np.float64]
"""A float64 matrix or vector (shapes in each docstring)."""


@dataclass(frozen=True, eq=False)
class Rectification:
    """Output of ``stereoRectify`` for one calibration.

    Attributes:
        R1, R2: (3, 3) float64 rectifying rotations ``R_rect_left``, ``R_rect_right``
            (unrectified camera frame -> rectified frame). They depend only on the extrinsics.
        P1, P2: (3, 4) float64 projection matrices of the rectified cameras, pixels; ``P2[0, 3]
            = fx * Tx`` (Tx the rectified baseline, metres). ``CALIB_ZERO_DISPARITY``: both
            share the principal point.
        Q: (4, 4) float64 disparity-to-depth matrix.
        image_size: ``(width, height)`` of the rectified images (the raw size), pixels.
        alpha: the free-scaling parameter (``balance`` for fisheye) used.
    """

    R1: Matrix
    R2: Matrix
    P1: Matrix
    P2: Matrix
    Q: Matrix
    image_size: tuple[int, int]
    alpha: float

    def side(self, side: str) -> tuple[Matrix, Matrix]:
        """``(R_rect, P_rect)`` of the ``"left"`` (``R1, P1``) or ``"right"`` camera."""
        if side == "left":
            return self.R1, self.P1
        if side == "right":
            return self.R2, self.P2
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")


def check_alpha(alpha: float) -> float:
    """``alpha`` as a float; :class:`ConfigError` unless it is a number in [0, 1]."""
    a = float(alpha)
    if not np.isfinite(a) or not 0.0 <= a <= 1.0:
        raise ConfigError(f"alpha: expected a number in [0, 1], got {alpha!r}")
    return a


def _distortion(calib: StereoCalibration, D: Matrix) -> Matrix:
    if calib.distortion_model == "equidistant":
        return D.reshape(4, 1)
    return D if D.size else np.zeros(5)


def camera(calib: StereoCalibration, side: str) -> tuple[Matrix, Matrix]:
    """``(K, D)`` of the ``"left"`` or ``"right"`` camera: K (3, 3) pixels, D shaped for
    OpenCV ((4, 1) for fisheye, (n,) otherwise, five zeros for no distortion)."""
    if side == "left":
        return calib.K_left, _distortion(calib, calib.D_left)
    if side == "right":
        return calib.K_right, _distortion(calib, calib.D_right)
    raise ValueError(f"side: expected 'left' or 'right', got {side!r}")


def _stereo_rectify_cv(
    calib: StereoCalibration, R_right_left: Matrix, T_right_left: Matrix, alpha: float
) -> tuple[Matrix, Matrix, Matrix, Matrix, Matrix]:
    """``(R1, R2, P1, P2, Q)`` float64 of ``calib``'s intrinsics with the given extrinsics."""
    size = calib.image_size
    (K1, D1), (K2, D2) = camera(calib, "left"), camera(calib, "right")
    T = np.asarray(T_right_left, dtype=np.float64).reshape(3, 1)
    R = np.asarray(R_right_left, dtype=np.float64)
    if calib.distortion_model == "equidistant":
        R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(
            K1,
            D1,
            K2,
            D2,
            size,
            R,
            T,
            cv2.fisheye.CALIB_ZERO_DISPARITY,
            newImageSize=size,
            balance=alpha,
            fov_scale=1.0,
        )
    else:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            K1, D1, K2, D2, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
        )
    R1, R2, P1, P2, Q = (np.asarray(m, dtype=np.float64) for m in (R1, R2, P1, P2, Q))
    return R1, R2, P1, P2, Q


def stereo_rectify(calib: StereoCalibration, alpha: float = DEFAULT_ALPHA) -> Rectification:
    """Rectifying rotations and projections of ``calib`` (``CALIB_ZERO_DISPARITY``).

    ``radtan``: ``cv2.stereoRectify(..., alpha=alpha)``; ``equidistant``:
    ``cv2.fisheye.stereoRectify(..., balance=alpha, fov_scale=1)``. The rectified size is the
    raw size.

    Args:
        calib: the calibration (the one the rig believes).
        alpha: free scaling in [0, 1], default :data:`DEFAULT_ALPHA`.
    """
    alpha = check_alpha(alpha)
    R1, R2, P1, P2, Q = _stereo_rectify_cv(calib, calib.R_right_left, calib.T_right_left, alpha)
    return Rectification(R1=R1, R2=R2, P1=P1, P2=P2, Q=Q, image_size=calib.image_size, alpha=alpha)


def rectifying_rotations(
    calib: StereoCalibration, R_right_left: Matrix, T_right_left: Matrix
) -> tuple[Matrix, Matrix]:
    """``(R1, R2)`` (3, 3) of ``stereoRectify`` for ``calib``'s cameras with other extrinsics.

    Equal to ``stereo_rectify(calib.with_extrinsics(R, T)).R1, .R2`` without building a
    calibration; the rotations depend neither on ``alpha`` nor on the intrinsics.
    """
    R1, R2, *_ = _stereo_rectify_cv(calib, R_right_left, T_right_left, DEFAULT_ALPHA)
    return R1, R2
