"""From row matches to a judgement: the drift, the harm labels with intervals, the verdict.

:func:`estimate` takes the matches of one or more frames (pairs rectified with the stored
calibration) and:

- with a reference (:class:`~calq_check.geometric.RowField` of frames the user declared good):
  subtracts it per match, fits the drift (method section 11) and derives ``misalignment_px``
  and ``depth_error`` over section 10's grid from the estimated drift (the harm labels of
  :mod:`calq_datagen.geometry.harm`, ``t_x = 0``: the rows do not see the baseline length);
- without one: the measured rows are the rig's whole row error. The same fit gives
  ``misalignment_px`` over section 10's grid (the drift model extrapolates as a drift does,
  where a free polynomial invented rows outside the matches:
  docs/experiments/estimator_vs_networks.md); the yaw
  (``beta``) and the depth error are "needs a reference" (a static lens pattern shapes the rows
  like a yaw, which the misalignment counts and the yaw must not).

Intervals are 95 % (2.5 and 97.5 percentiles of the labels of ``DRAWS`` parameter draws from
the fit's normal distribution); sigmas are 1 sigma. The tolerance rule: a label is *valid* when
its interval lies at or below its tolerance, *recalibrate* when it lies above, else *uncertain*;
the verdict is *recalibrate* if any label says so, *valid* if all say so, else *uncertain*. Too
few matches is *uncertain* with the count as the reason. Pure computation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calq_check.geometric import (
    PARAMETERS,
    RobustFit,
    RowData,
    RowField,
    RowRig,
    as_drift,
    fit_drift,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import rotation_xyz
from calq_datagen.geometry.harm import (
    DEFAULT_DISPARITIES_PX,
    grid_pixels,
)

F64 = NDArray[np.float64]
MIN_MATCHES = 40
DRAWS = 200
# The fit's covariance treats image cells as independent; the errors are correlated further
# (frame-wide: interpolation phase, scene), so the 1-sigma it gives is too small. Measured on a
# calibration set (the synthetic street of seed 1, 50 drifts within 1.5 d_thr, a reference of
# 10 of its frames, 696x256): the median |error| / sigma over the five parameters, divided by
# the normal's 0.6745; ``python -m bench.estimator --sigma-scale``. Applied to every sigma and
# interval; checked on seed 0 (tests/check) and on the real KITTI frames (BENCHMARKS 7). A
# reference recorded by calq-check reference measures its rig's own factor on its frames
# (geometric.reference_field), which replaces this one.
SIGMA_SCALE = 1.2  # measured 1.184 (BENCHMARKS 7)
VALID, UNCERTAIN, RECALIBRATE = "valid", "uncertain", "recalibrate"
DEFAULT_TOLERANCES = {"misalignment_px": 1.0, "depth_error": 0.02}
NEEDS_REFERENCE = "needs a reference (a static lens pattern reads like a yaw; record one)"


@dataclass(frozen=True)
class Interval:
    """A label's estimate and its 95 % interval."""

    value: float
    low: float
    high: float

    def to_dict(self) -> dict[str, float]:
        return {"value": self.value, "low": self.low, "high": self.high}


@dataclass(frozen=True)
class Estimate:
    """What the rows say about a rig.

    Attributes:
        frames, matches: how much was measured.
        reference: whether a reference field was subtracted.
        drift: ``alpha, beta, gamma`` (radians), ``t_y, t_z`` (metres): the value, or ``None``.
        sigma: the 1-sigma of each estimated parameter (``None`` with it).
        reasons_missing: why a parameter or label is ``None``.
        labels: ``misalignment_px``, ``depth_error``: an :class:`Interval` or ``None``.
        verdict: ``valid``, ``uncertain`` or ``recalibrate``; ``reasons``: one line each.
        d: (6,) the estimated drift of section 3 (``t_x = 0``; without a reference also
            ``beta = 0``), for a corrected calibration; ``None`` without enough matches.
        residual_px: the robust scale of the row residuals, pixels.
    """

    frames: int
    matches: int
    reference: bool
    drift: dict[str, float | None]
    sigma: dict[str, float | None]
    labels: dict[str, Interval | None]
    verdict: str
    reasons: list[str]
    reasons_missing: dict[str, str] = field(default_factory=dict)
    d: F64 | None = None
    residual_px: float | None = None

    def to_dict(self) -> dict[str, Any]:
        drift: dict[str, Any] = {}
        for name in PARAMETERS:
            drift[name] = self.drift.get(name)
            drift[f"{name}_sigma"] = self.sigma.get(name)
            if name in self.reasons_missing:
                drift[f"{name}_reason"] = self.reasons_missing[name]
        drift["t_x"] = None
        drift["t_x_reason"] = "not seen by the rows (the baseline length: a depth scale)"
        out: dict[str, Any] = {
            "frames": self.frames,
            "matches": self.matches,
            "reference": self.reference,
            "drift": drift,
            "sigma_convention": "1 sigma; label intervals are 95 %",
            "residual_px": self.residual_px,
        }
        for name in DEFAULT_TOLERANCES:
            label = self.labels.get(name)
            out[name] = label.to_dict() if label is not None else None
            if label is None:
                out[f"{name}_reason"] = self.reasons_missing.get(name, "not estimated")
        out["verdict"] = self.verdict
        out["reasons"] = list(self.reasons)
        return out


def _full_crop(rig: RowRig) -> Crop:
    w, h = rig.rect.image_size
    return Crop(0, 0, int(w), int(h))


def _drift_labels(ds: F64, rig: RowRig, disparities: tuple[float, ...]) -> tuple[F64, F64]:
    """``misalignment_px`` and ``depth_error`` (each (k,)) of the stored rig drifted by each of
    ``ds`` (k, 6): section 10 over the full image's grid (:func:`harm.point_errors` for many
    drifts at once: true extrinsics ``dR R``, ``T + t``)."""
    rect = rig.rect
    xy = grid_pixels(_full_crop(rig))
    disp = np.asarray(disparities, np.float64)
    x, y = np.repeat(xy[:, 0], len(disp)), np.repeat(xy[:, 1], len(disp))
    fB = -float(rect.P2[0, 3])
    Z = fB / np.tile(disp, len(xy))
    h = np.column_stack([x, y, np.ones_like(x)])
    left = rect.R1.T @ np.linalg.inv(rect.P1[:, :3])
    right = rect.P2[:, :3] @ rect.R2
    R_true = np.stack([rotation_xyz(float(d[3]), float(d[4]), float(d[5])) @ rig.R for d in ds])
    A = right[None] @ R_true @ left[None]  # (k, 3, 3)
    b = (right[None] @ (rig.T[None] + ds[:, :3])[..., None])[..., 0]  # (k, 3)
    p = Z[None, None, :] * (A @ h.T) + b[:, :, None]  # (k, 3, n)
    x_r, y_r = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    measured = x[None] - x_r
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.where(measured > 0, np.abs(fB / measured - Z[None]) / Z[None], np.inf)
    mis: F64 = np.sqrt(np.mean((y_r - y[None]) ** 2, axis=1))
    dep: F64 = np.median(e, axis=1)
    return mis, dep


def _interval(values: F64, value: float) -> Interval:
    lo, hi = np.percentile(values, [2.5, 97.5], method="nearest")  # draws may be inf: no mixing
    return Interval(float(value), float(min(lo, value)), float(max(hi, value)))


def _draws(fit: RobustFit, n: int = DRAWS) -> F64:
    rng = np.random.default_rng(0)
    cov = 0.5 * (fit.cov + fit.cov.T)
    out: F64 = rng.multivariate_normal(fit.coef, cov, size=n, method="eigh")
    return out


def judge(
    labels: dict[str, Interval | None], tolerances: dict[str, float]
) -> tuple[str, list[str]]:
    """The tolerance rule over the labels that have an interval (module docstring)."""
    states, reasons = [], []
    for name, tol in tolerances.items():
        label = labels.get(name)
        if label is None:
            continue
        if label.low > tol:
            state = RECALIBRATE
        elif label.high <= tol:
            state = VALID
        else:
            state = UNCERTAIN
        states.append(state)
        reasons.append(
            f"{name} {label.value:.4g} (95 % {label.low:.4g} to {label.high:.4g}) against "
            f"{tol:g}: {state}"
        )
    if not states:
        return UNCERTAIN, ["no label could be estimated"]
    if RECALIBRATE in states:
        return RECALIBRATE, reasons
    return (VALID if all(s == VALID for s in states) else UNCERTAIN), reasons


def _too_few(frames: int, n: int, reference: bool) -> Estimate:
    reason = f"only {n} matches (at least {MIN_MATCHES} needed: a blank, dark or textureless view)"
    none = dict.fromkeys(PARAMETERS)
    missing = dict.fromkeys([*PARAMETERS, *DEFAULT_TOLERANCES], reason)
    return Estimate(
        frames,
        n,
        reference,
        none,
        dict(none),
        dict.fromkeys(DEFAULT_TOLERANCES),
        UNCERTAIN,
        [reason],
        missing,
    )


def estimate(
    data: Sequence[RowData],
    calib: StereoCalibration,
    rig: RowRig,
    reference: RowField | None = None,
    tolerances: dict[str, float] | None = None,
    disparities: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
) -> Estimate:
    """The drift, labels and verdict from the matches of ``len(data)`` frames.

    Args:
        data: per frame, its matches in the row model's terms (:class:`RowData`).
        calib: the stored calibration (its extrinsics are the undrifted ones).
        rig: the stored rectified rig the matches were taken in.
        reference: the rig's static row field, or ``None``.
        tolerances: ``misalignment_px`` (px) and ``depth_error`` (fraction) limits
            (default :data:`DEFAULT_TOLERANCES`).
        disparities: section 10's disparities (full-size rectified pixels).
    """
    tol = {**DEFAULT_TOLERANCES, **(tolerances or {})}
    rows = RowData.concat(list(data))
    n = len(rows)
    if n < MIN_MATCHES:
        return _too_few(len(data), n, reference is not None)
    raw = fit_drift(rows, rig, reference)
    k = SIGMA_SCALE if reference is None or reference.sigma_scale is None else reference.sigma_scale
    fit = RobustFit(raw.coef, raw.cov * k**2, raw.scale, raw.weights)
    d = as_drift(fit.coef)
    drift: dict[str, float | None] = dict(zip(PARAMETERS, fit.coef.tolist(), strict=True))
    sigma: dict[str, float | None] = dict(
        zip(PARAMETERS, np.sqrt(np.diag(fit.cov)).tolist(), strict=True)
    )
    missing: dict[str, str] = {}
    labels: dict[str, Interval | None] = {}
    draws = np.stack([d, *(as_drift(c) for c in _draws(fit))])
    mis, dep = _drift_labels(draws, rig, disparities)
    labels["misalignment_px"] = _interval(mis[1:], float(mis[0]))
    labels["depth_error"] = None if reference is None else _interval(dep[1:], float(dep[0]))
    if reference is None:
        drift["beta"] = sigma["beta"] = None
        missing["beta"] = missing["depth_error"] = NEEDS_REFERENCE
    verdict, reasons = judge(labels, tol)
    return Estimate(
        frames=len(data),
        matches=n,
        reference=reference is not None,
        drift=drift,
        sigma=sigma,
        labels=labels,
        verdict=verdict,
        reasons=reasons,
        reasons_missing=missing,
        d=d if reference is not None else np.array([*d[:4], 0.0, d[5]]),
        residual_px=fit.scale * rig.f,
    )
