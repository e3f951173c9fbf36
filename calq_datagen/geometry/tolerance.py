"""Harm labels of a calibration and a disturbance in either geometry, and the disturbance at
which one degree of freedom reaches a user's tolerance (method section 10).

- :func:`labels_for`: ``misalignment_px`` and ``depth_error`` of a stored calibration ``C`` and
  a disturbance ``d``. Paper geometry: the images are rectified with ``S = C + d`` and were
  formed by ``T = C``; drift geometry (what a deployed rig sees): rectified with ``S = C``,
  formed by ``T = C + d``. The grid lies over a crop, by default the crop of ``S``'s own
  rectification (the one :func:`~calq_datagen.geometry.rectify.plan_rectification` gives with
  the default ``"fast"`` method), so that in paper geometry it is the sample's own crop.
- :func:`tolerance_thresholds`: per degree of freedom, the smallest ``|d_i|`` (either sign) at
  which that DoF alone makes either label reach its tolerance, found by a geometric scan for
  the first crossing and a bisection; the per-DoF ``d_thr`` vector of ``calq-datagen
  threshold``. Its grid is fixed to the stored calibration's own crop, so that each label is a
  continuous function of ``d`` (a paper-geometry sample's crop moves by a pixel or two with
  ``d``).

Pure computation; no file I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import CalqError, ConfigError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import DOF_NAMES, apply_disturbance, unit_disturbance
from calq_datagen.geometry.harm import (
    DEFAULT_DISPARITIES_PX,
    HarmLabels,
    RectifiedRig,
    harm_labels,
)
from calq_datagen.geometry.mask import fast_crop
from calq_datagen.geometry.transforms import DEFAULT_ALPHA, Rectification, stereo_rectify

F64 = NDArray[np.float64]

GEOMETRIES = ("paper", "drift")
LABEL_TEXT = {"misalignment_px": "vertical misalignment", "depth_error": "depth error"}
TRANSLATION_LIMIT_M = 1.0
ROTATION_LIMIT_RAD = 0.5
_SCAN_START = 1e-6  # first |d_i| of the scan, as a fraction of the DoF's limit
_SCAN_FACTOR = 1.1  # step of the geometric scan for the first crossing
_BISECTIONS = 60


def validate_geometry(geometry: str) -> str:
    """``geometry`` unless it is not one of :data:`GEOMETRIES` (:class:`ConfigError`)."""
    if geometry not in GEOMETRIES:
        raise ConfigError(f"geometry: expected one of {', '.join(GEOMETRIES)}, got {geometry!r}")
    return geometry


def validate_disparities(disparities_px: tuple[float, ...] | list[float]) -> tuple[float, ...]:
    """The disparity set as a tuple of floats; :class:`ConfigError` unless all are > 0."""
    values = tuple(float(v) for v in disparities_px)
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise ConfigError(
            f"disparities_px: expected one or more positive pixel values, got {disparities_px!r}"
        )
    return values


def _rectified(
    calib: StereoCalibration, d: F64, geometry: str, alpha: float
) -> tuple[StereoCalibration, Rectification, RectifiedRig]:
    """``S``, ``S``'s rectification and the rig of ``(calib, d)`` in ``geometry``."""
    disturbed = apply_disturbance(calib, d)
    rectify_with, formed_by = (
        (disturbed, calib) if validate_geometry(geometry) == "paper" else (calib, disturbed)
    )
    rect = stereo_rectify(rectify_with, alpha)
    rig = RectifiedRig.of(rect, formed_by)
    return rectify_with, rect, rig


def harm_rig(
    calib: StereoCalibration, d: F64, geometry: str, alpha: float = DEFAULT_ALPHA
) -> RectifiedRig:
    """The rectification ``S`` and the true extrinsics ``T`` of a stored calibration ``calib``
    and a disturbance ``d`` (6,) (metres, radians) in ``geometry`` (module docstring)."""
    return _rectified(calib, np.asarray(d, dtype=np.float64), geometry, alpha)[2]


def own_crop(calib: StereoCalibration, d: F64, geometry: str, alpha: float = DEFAULT_ALPHA) -> Crop:
    """``(x, y, w, h)`` crop of ``S``'s own rectification, full-size rectified pixels."""
    S, rect, _ = _rectified(calib, np.asarray(d, dtype=np.float64), geometry, alpha)
    return fast_crop(S, rect)


def labels_for(
    calib: StereoCalibration,
    d: F64,
    geometry: str = "drift",
    crop: Crop | None = None,
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
    alpha: float = DEFAULT_ALPHA,
) -> HarmLabels:
    """``misalignment_px`` (px) and ``depth_error`` (fraction) of ``calib`` disturbed by ``d``.

    Args:
        calib: the stored (undisturbed) calibration ``C``.
        d: (6,) disturbance ``(x, y, z, alpha, beta, gamma)``, metres and radians.
        geometry: ``"paper"`` (rectified with ``C + d``, formed by ``C``) or ``"drift"``
            (rectified with ``C``, formed by ``C + d``).
        crop: the grid's crop in the full-size rectified left image (None: ``S``'s own crop).
        disparities_px: disparities of the scene points, full-size rectified pixels.
        alpha: the rectification free scaling.
    """
    S, rect, rig = _rectified(calib, np.asarray(d, dtype=np.float64), geometry, alpha)
    grid_crop = fast_crop(S, rect) if crop is None else crop
    return harm_labels(rig, grid_crop, validate_disparities(disparities_px))


# -- the disturbance at a tolerance ------------------------------------------------------------


def _validate_tolerance(name: str, value: float | None) -> float | None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: expected a positive number, got {value!r}")
    return None if value is None else float(value)


@dataclass(frozen=True)
class Tolerance:
    """What a user can tolerate; either may be None (not limited), not both.

    Attributes:
        max_misalignment_px: largest tolerated ``misalignment_px``, full-size rectified pixels.
        max_depth_error: largest tolerated ``depth_error`` (0.02 = 2 %).
    """

    max_misalignment_px: float | None = None
    max_depth_error: float | None = None

    def __post_init__(self) -> None:
        mis = _validate_tolerance("max_misalignment_px", self.max_misalignment_px)
        depth = _validate_tolerance("max_depth_error", self.max_depth_error)
        if mis is None and depth is None:
            raise ConfigError(
                "tolerance: expected a maximum misalignment (px) or a maximum depth error, "
                "got neither"
            )
        object.__setattr__(self, "max_misalignment_px", mis)
        object.__setattr__(self, "max_depth_error", depth)

    def limits(self) -> dict[str, float]:
        """``{label: tolerated value}`` of the limited labels."""
        pairs = (
            ("misalignment_px", self.max_misalignment_px),
            ("depth_error", self.max_depth_error),
        )
        return {name: v for name, v in pairs if v is not None}

    def ratios(self, labels: HarmLabels) -> dict[str, float]:
        """``{label: value / tolerated value}``: 1 where a label reaches its tolerance."""
        return {name: getattr(labels, name) / v for name, v in self.limits().items()}


@dataclass(frozen=True)
class DofBound:
    """Where one degree of freedom alone reaches the tolerance.

    Attributes:
        dof: its name (:data:`~calq_datagen.geometry.disturbance.DOF_NAMES`); unit: "m" / "rad".
        limit: the largest ``|d_i|`` searched (metres / radians).
        bound: the smallest ``|d_i|`` of either sign at which a label reaches its tolerance
            (None: not reached within ``limit``).
        sign: the sign of ``d_i`` at ``bound`` (+1 / -1; 0 when not reached).
        binds: the label that reaches its tolerance there (None when not reached).
        labels: both labels at ``sign * bound`` (at ``limit``, positive, when not reached).
    """

    dof: str
    unit: str
    limit: float
    bound: float | None
    sign: int
    binds: str | None
    labels: HarmLabels

    @property
    def d_thr(self) -> float:
        """``bound``, or ``limit`` for a DoF that never reaches the tolerance."""
        return self.limit if self.bound is None else self.bound


@dataclass(frozen=True)
class ToleranceThresholds:
    """The per-DoF bounds of one calibration at one tolerance.

    Attributes:
        geometry: ``"paper"`` or ``"drift"``; crop: the grid's crop (the stored calibration's
            own, full-size rectified pixels); disparities_px: the disparity set.
        tolerance: the tolerance; dofs: one :class:`DofBound` per DoF, in DoF order.
    """

    geometry: str
    crop: Crop
    disparities_px: tuple[float, ...]
    tolerance: Tolerance
    dofs: tuple[DofBound, ...]

    @property
    def d_thr(self) -> F64:
        """(6,) per-DoF ``d_thr`` (metres, radians): each DoF's bound, or its search limit."""
        return np.array([b.d_thr for b in self.dofs])


@dataclass(frozen=True)
class _Search:
    """One DoF's scalar problem: the labels along ``d_i`` and their worst tolerance ratio."""

    labels_at: Callable[[float], HarmLabels | None]
    tolerance: Tolerance

    def score(self, value: float) -> float:
        """Largest ``label / tolerance`` at ``d_i = value``; inf where the rig degenerates."""
        labels = self.labels_at(value)
        if labels is None:
            return math.inf
        worst = max(self.tolerance.ratios(labels).values())
        return worst if math.isfinite(worst) else math.inf

    def first_crossing(self, sign: int, limit: float) -> float | None:
        """Smallest ``t`` in ``(0, limit]`` with ``score(sign t) >= 1`` (None: not reached)."""
        lo, t = 0.0, _SCAN_START * limit
        while True:
            if self.score(sign * t) >= 1.0:
                break
            if t >= limit:
                return None
            lo, t = t, min(t * _SCAN_FACTOR, limit)
        hi = t
        for _ in range(_BISECTIONS):
            mid = 0.5 * (lo + hi)
            if self.score(sign * mid) >= 1.0:
                hi = mid
            else:
                lo = mid
        return hi


def _dof_bound(search: _Search, i: int) -> DofBound:
    unit, limit = ("m", TRANSLATION_LIMIT_M) if i < 3 else ("rad", ROTATION_LIMIT_RAD)
    found = [(t, s) for s in (1, -1) if (t := search.first_crossing(s, limit)) is not None]
    if not found:
        labels = search.labels_at(limit)
        nan = HarmLabels(misalignment_px=math.nan, depth_error=math.nan)
        return DofBound(DOF_NAMES[i], unit, limit, None, 0, None, labels or nan)
    bound, sign = min(found)
    labels = search.labels_at(sign * bound)
    assert labels is not None  # score() was finite somewhere below: the rig exists here
    ratios = search.tolerance.ratios(labels)
    binds = max(ratios, key=lambda k: ratios[k])
    return DofBound(DOF_NAMES[i], unit, limit, bound, sign, binds, labels)


def tolerance_thresholds(
    calib: StereoCalibration,
    tolerance: Tolerance,
    geometry: str = "drift",
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
    alpha: float = DEFAULT_ALPHA,
) -> ToleranceThresholds:
    """Per degree of freedom, the disturbance at which it alone first reaches ``tolerance``.

    Each DoF is searched on ``|d_i|`` up to :data:`TRANSLATION_LIMIT_M` /
    :data:`ROTATION_LIMIT_RAD`, in both signs; the smaller magnitude is kept. The labels are
    those of :func:`labels_for` over the stored calibration's own crop; a disturbance that makes
    the rig degenerate (the cameras coincide) counts as beyond every tolerance.

    Args:
        calib: the stored calibration.
        tolerance: the tolerated labels.
        geometry: ``"drift"`` (default, what a deployed rig sees) or ``"paper"``.
        disparities_px: the label disparity set, full-size rectified pixels.
        alpha: the rectification free scaling.
    """
    validate_geometry(geometry)
    disparities = validate_disparities(disparities_px)
    crop = own_crop(calib, np.zeros(6), geometry, alpha)
    bounds = []
    for i in range(6):

        def labels_at(value: float, i: int = i) -> HarmLabels | None:
            try:
                rig = harm_rig(calib, unit_disturbance(i, value), geometry, alpha)
            except CalqError:  # a degenerate rig (e.g. the baseline cancelled out)
                return None
            return harm_labels(rig, crop, disparities)

        bounds.append(_dof_bound(_Search(labels_at, tolerance), i))
    return ToleranceThresholds(geometry, crop, disparities, tolerance, tuple(bounds))


def d_thr_yaml(thresholds: ToleranceThresholds, digits: int = 4) -> str:
    """The pipeline line ``d_thr: [x, y, z, alpha, beta, gamma]`` (``digits`` significant
    digits, rounded down so that each value stays within the tolerance), with a comment naming
    the DoF that never reach it (their search limit is used)."""
    values = []
    for v in thresholds.d_thr:
        scale = 10.0 ** (math.floor(math.log10(v)) - digits + 1)
        values.append(f"{math.floor(v / scale) * scale:.{digits}g}")
    line = f"d_thr: [{', '.join(values)}]"
    unreached = [b.dof for b in thresholds.dofs if b.bound is None]
    if unreached:
        line += f"  # {', '.join(unreached)}: tolerance not reached, the search limit is used"
    return line
