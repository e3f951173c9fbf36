"""Extrinsic disturbances: the 6-DoF drift applied to a calibration (method section 3).

A disturbance ``d`` is an ``np.ndarray`` of shape (6,), float64: ``(x, y, z, alpha, beta,
gamma)``, metres for the translation part and radians for the rotation part, all expressed in
the right camera's frame. Applied to the extrinsics ``R_right_left, T_right_left``::

    T' = T + (x, y, z)
    R' = Rz(gamma) @ Ry(beta) @ Rx(alpha) @ R

Pure computation; no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError
from calq_datagen.geometry.calibration import StereoCalibration

DOF_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")
DEFAULT_RANGE_FACTOR = 1.5


def d_thr_vector(
    d_thr: float | NDArray[np.float64] | list[float] | tuple[float, ...],
) -> NDArray[np.float64]:
    """The per-DoF threshold ``d_thr`` as a (6,) float64 vector (metres, radians).

    Args:
        d_thr: a positive scalar (the same threshold for all six DoF) or six positive numbers
            in the order of :data:`DOF_NAMES`.

    Raises:
        ConfigError: when ``d_thr`` is not one or six finite positive numbers.
    """
    try:
        arr = np.asarray(d_thr, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"d_thr: expected one or six positive numbers, got {d_thr!r}") from exc
    if arr.size == 1:
        arr = np.full(6, arr[0])
    if arr.size != 6 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ConfigError(f"d_thr: expected one or six positive numbers, got {d_thr!r}")
    return arr


def as_disturbance(d: NDArray[np.float64] | list[float] | tuple[float, ...]) -> NDArray[np.float64]:
    """A (6,) float64 copy of ``d``, checked; :class:`ConfigError` otherwise."""
    try:
        arr = np.array(d, dtype=np.float64, copy=True).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ConfigError(
            f"disturbance: expected 6 numbers (x,y,z,alpha,beta,gamma), got {d!r}"
        ) from exc
    if arr.size != 6 or not np.all(np.isfinite(arr)):
        raise ConfigError(
            f"disturbance: expected 6 finite numbers (x,y,z,alpha,beta,gamma), got {d!r}"
        )
    return arr


def sample_disturbance(
    rng: np.random.Generator,
    d_thr: float | NDArray[np.float64],
    range_factor: float = DEFAULT_RANGE_FACTOR,
) -> NDArray[np.float64]:
    """A random disturbance, each component uniform in ``[-f d_thr_i, f d_thr_i]``.

    Drawn as ``rng.uniform(-1, 1, 6) * range_factor * d_thr_vector(d_thr)`` so that the draw
    consumes exactly six uniforms from ``rng`` (reproducible given the generator's state).

    Args:
        rng: the caller's generator.
        d_thr: scalar or (6,) threshold, metres / radians.
        range_factor: ``f`` > 0; 1.5 in the paper.

    Returns:
        (6,) float64 ``(x, y, z, alpha, beta, gamma)``.
    """
    if not np.isfinite(range_factor) or range_factor <= 0:
        raise ConfigError(f"range_factor: expected a positive number, got {range_factor!r}")
    return rng.uniform(-1.0, 1.0, 6) * float(range_factor) * d_thr_vector(d_thr)


def rotation_xyz(alpha: float, beta: float, gamma: float) -> NDArray[np.float64]:
    """``Rz(gamma) @ Ry(beta) @ Rx(alpha)``, (3, 3) float64; angles in radians."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    cb, sb = np.cos(beta), np.sin(beta)
    cg, sg = np.cos(gamma), np.sin(gamma)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    Ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    Rz = np.array([[cg, -sg, 0.0], [sg, cg, 0.0], [0.0, 0.0, 1.0]])
    R: NDArray[np.float64] = Rz @ Ry @ Rx
    return R


def apply_disturbance(calib: StereoCalibration, d: NDArray[np.float64]) -> StereoCalibration:
    """The calibration with disturbed extrinsics (a new object; ``calib`` is unchanged).

    Args:
        calib: the calibration to disturb.
        d: (6,) ``(x, y, z, alpha, beta, gamma)``, metres and radians.

    Returns:
        ``calib`` with ``T' = T + d[:3]`` and ``R' = Rz(d[5]) Ry(d[4]) Rx(d[3]) R``.
    """
    d = as_disturbance(d)
    dR = rotation_xyz(d[3], d[4], d[5])
    return calib.with_extrinsics(dR @ calib.R_right_left, calib.T_right_left + d[:3])


def unit_disturbance(i: int, value: float) -> NDArray[np.float64]:
    """(6,) disturbance with ``value`` in degree of freedom ``i`` (0..5) and zeros elsewhere."""
    d = np.zeros(6)
    d[i] = value
    return d
