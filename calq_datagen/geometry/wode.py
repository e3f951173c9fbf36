"""The label: WODE, the weighted overall disturbance effect (method section 5).

For a true calibration with rectifying rotations ``R1*, R2*`` (``stereoRectify`` outputs) and
the same calibration disturbed in degree of freedom ``i`` alone by ``d_i`` (rotations
``R1(d_i e_i), R2(d_i e_i)``), the weight of that degree of freedom is the rotation angle
between disturbed and true rectifying rotations, left plus right::

    w_i(d_i) = |rodrigues(R1(d_i e_i)^-1 @ R1*)| + |rodrigues(R2(d_i e_i)^-1 @ R2*)|   (radians)

and::

    delta     = sum_i |w_i(d_i) * d_i|
    delta_thr = sum_i |w_i(d_thr_i) * d_thr_i|      (every DoF disturbed by +d_thr_i)
    wode      = delta / delta_thr

``R1, R2`` depend on the extrinsics only (not on intrinsics, distortion or ``alpha``), so the
label does not depend on how the images are rectified or resized. Pure computation; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration, rotation_angle_rad
from calq_datagen.geometry.disturbance import (
    as_disturbance,
    d_thr_vector,
    rotation_xyz,
    unit_disturbance,
)
from calq_datagen.geometry.transforms import rectifying_rotations


@dataclass(frozen=True, eq=False)
class WodeLabel:
    """The WODE label of one disturbance.

    Attributes:
        delta: ``sum_i |w_i(d_i) d_i|`` (radians times metres or radians).
        wode: ``delta / delta_thr``, dimensionless; 1 means "every DoF at the threshold".
        weights: (6,) float64 ``w_i(d_i)``, radians.
        delta_thr: the normalisation ``sum_i |w_i(d_thr_i) d_thr_i|``.
        weights_thr: (6,) float64 ``w_i(d_thr_i)``, radians.
    """

    delta: float
    wode: float
    weights: NDArray[np.float64]
    delta_thr: float
    weights_thr: NDArray[np.float64]


def dof_weights(
    calib_true: StereoCalibration,
    d: NDArray[np.float64],
    reference: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64]:
    """(6,) float64 per-DoF weights ``w_i(d_i)`` in radians (see the module docstring).

    Args:
        calib_true: the true calibration.
        d: (6,) disturbance ``(x, y, z, alpha, beta, gamma)``, metres and radians; each
            component is applied alone, with the convention of
            :func:`~calq_datagen.geometry.disturbance.apply_disturbance`.
        reference: ``(R1*, R2*)`` of ``calib_true`` if already computed.
    """
    d = as_disturbance(d)
    R, T = calib_true.R_right_left, calib_true.T_right_left
    if reference is None:
        reference = rectifying_rotations(calib_true, R, T)
    R1_true, R2_true = reference
    weights = np.zeros(6)
    active = np.flatnonzero(d != 0.0)  # w_i(0) = 0 exactly, without round-off
    if active.size == 0:
        return weights
    between = []
    for i in active:
        di = unit_disturbance(int(i), d[i])
        R1, R2 = rectifying_rotations(calib_true, rotation_xyz(*di[3:]) @ R, T + di[:3])
        between += [R1.T @ R1_true, R2.T @ R2_true]
    angles = rotation_angle_rad(np.stack(between)).reshape(-1, 2)
    weights[active] = angles.sum(axis=1)
    return weights


def wode_threshold(
    calib_true: StereoCalibration,
    d_thr: float | NDArray[np.float64],
    reference: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> tuple[float, NDArray[np.float64]]:
    """``(delta_thr, weights_thr)``: the normalisation with every DoF at ``+d_thr_i``."""
    thr = d_thr_vector(d_thr)
    weights_thr = dof_weights(calib_true, thr, reference)
    return float(np.sum(np.abs(weights_thr * thr))), weights_thr


def wode_label(
    calib_true: StereoCalibration,
    d: NDArray[np.float64],
    d_thr: float | NDArray[np.float64],
) -> WodeLabel:
    """The WODE label of disturbance ``d`` for the rig ``calib_true``.

    Args:
        calib_true: the true (undisturbed) calibration.
        d: (6,) disturbance, metres and radians.
        d_thr: threshold, a positive scalar or (6,) vector, metres and radians.

    Returns:
        :class:`WodeLabel`; ``wode(0) == 0`` exactly.
    """
    d = as_disturbance(d)
    ref = rectifying_rotations(calib_true, calib_true.R_right_left, calib_true.T_right_left)
    delta_thr, weights_thr = wode_threshold(calib_true, d_thr, ref)
    weights = dof_weights(calib_true, d, ref)
    delta = float(np.sum(np.abs(weights * d)))
    return WodeLabel(
        delta=delta,
        wode=delta / delta_thr,
        weights=weights,
        delta_thr=delta_thr,
        weights_thr=weights_thr,
    )
