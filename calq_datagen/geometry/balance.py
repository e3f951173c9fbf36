"""Label-balanced disturbances: draws whose label is close to uniform on ``[0, L_hi]``.

The paper draws every component of ``d`` uniformly in ``[-f d_thr_i, f d_thr_i]`` (method
section 3); the label of such draws piles up in the middle of its range and has few samples
near 0, where a decision threshold usually lies. A balanced draw instead picks the label
first:

1. ``L_hi = label_of(f d_thr)``, the label of the all-positive corner of the box (the value
   that ``label_thresholds`` report at ``d = +d_thr``, taken at ``+f d_thr``);
2. a target ``t`` uniform in ``[0, L_hi]``;
3. a direction ``u`` uniform on the unit sphere of the normalised coordinates
   ``d_i / (f d_thr_i)``;
4. the point ``d(s) = clip(s u, -1, 1) * f d_thr`` on that ray whose label is ``t``:
   ``g(s) = label_of(d(s))`` grows from ``g(0) = 0`` to the label of ``u``'s sign corner
   ``sign(u) * f d_thr``; it is bracketed at the clip breakpoints ``s = 1 / |u_i|`` (where
   a component reaches the face of the box) and solved by bisection inside the bracket.

The clipping keeps every draw inside the ``+-f d_thr`` box the paper samples, at the price of
some mass on the faces of the box at high targets (a ray's far end runs along the faces). When
the sign corner's label is below ``t`` (a label that is not symmetric: some corners lie below
``L_hi``) the direction is drawn again, up to :data:`DIRECTION_TRIES` times, then the best
corner found is taken (its label is then below the target).

Label functions: :func:`wode_label_function` (per-DoF tables of the WODE terms, any geometry)
and :func:`drift_harm_label_function` (a harm label of the drift rig). Each draw consumes its
generator only, so a draw is deterministic given the generator's seed. Pure computation; no
I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import d_thr_vector
from calq_datagen.geometry.drift_sample import drift_rig
from calq_datagen.geometry.harm import HARM_LABELS, harm_labels
from calq_datagen.geometry.transforms import Rectification, rectifying_rotations
from calq_datagen.geometry.wode import dof_weights, wode_threshold

F64 = NDArray[np.float64]
LabelFunction = Callable[[F64], float]
"""A label of a disturbance ``d`` (6,) (metres, radians), non-decreasing along rays from 0 in
practice; ``label_of(0) == 0``."""

TABLE_POINTS = 257
"""Nodes per DoF of the WODE tables over ``[-f d_thr_i, f d_thr_i]`` (0 is a node)."""
DIRECTION_TRIES = 16
"""Directions drawn for one target before the best corner is taken."""
RELATIVE_TOLERANCE = 1e-6
"""Bisection stops when the label is within this fraction of ``L_hi`` of the target."""
_MAX_STEPS = 80


@dataclass(frozen=True, eq=False)
class LabelBalance:
    """What the balanced draws of one dataset share (build with :func:`label_balance`).

    Attributes:
        label_of: the label function.
        box: (6,) float64 ``f d_thr``, the half-widths of the sampled box (metres, radians).
        high: ``L_hi = label_of(box)``, the top of the flat range.
        tolerance: absolute label tolerance of the bisection.
    """

    label_of: LabelFunction
    box: F64
    high: float
    tolerance: float


@dataclass(frozen=True)
class BalancedDraw:
    """One balanced draw: the disturbance (6,), its target label and the label it reached."""

    disturbance: F64
    target: float
    label: float


def label_balance(
    label_of: LabelFunction, d_thr: float | F64, range_factor: float, name: str = "label"
) -> LabelBalance:
    """The :class:`LabelBalance` of ``label_of`` over the box ``+-range_factor d_thr``.

    Raises:
        ConfigError: naming ``name`` when ``label_of(f d_thr)`` is not finite and positive.
    """
    if not np.isfinite(range_factor) or range_factor <= 0:
        raise ConfigError(f"range_factor: expected a positive number, got {range_factor!r}")
    box = float(range_factor) * d_thr_vector(d_thr)
    high = float(label_of(box))
    if not np.isfinite(high) or high <= 0:
        raise ConfigError(
            f"sampling: balanced needs a finite positive {name} at d = +{range_factor:g} d_thr, "
            f"got {high!r}"
        )
    return LabelBalance(label_of, box, high, RELATIVE_TOLERANCE * high)


def _direction(rng: np.random.Generator) -> F64:
    """A direction uniform on the unit sphere in 6-D (normalised coordinates)."""
    while True:
        v = rng.standard_normal(6)
        n = float(np.linalg.norm(v))
        if n > 1e-12:
            return v / n


def _point(balance: LabelBalance, u: F64, s: float) -> F64:
    return np.clip(s * u, -1.0, 1.0) * balance.box


def _on_ray(balance: LabelBalance, u: F64, t: float) -> BalancedDraw:
    """The point of the ray ``u`` whose label is ``t`` (the corner's label is at least ``t``):
    the first clip breakpoint reaching ``t`` closes the bracket, bisection solves inside it."""
    label_of = balance.label_of
    a = np.abs(u)
    breaks = np.sort(1.0 / a[a > 0])
    lo, hi, g_hi = 0.0, float(breaks[-1]), float("nan")
    for b in breaks:
        g_hi = float(label_of(_point(balance, u, float(b))))
        if g_hi >= t:
            hi = float(b)
            break
        lo = float(b)
    best_s, best_g = hi, g_hi
    for _ in range(_MAX_STEPS):
        if abs(best_g - t) <= balance.tolerance:
            break
        mid = 0.5 * (lo + hi)
        g = float(label_of(_point(balance, u, mid)))
        if g >= t:
            hi = mid
        else:
            lo = mid
        best_s, best_g = mid, g
    return BalancedDraw(_point(balance, u, best_s), t, best_g)


def draw_balanced(rng: np.random.Generator, balance: LabelBalance) -> BalancedDraw:
    """One balanced draw (module docstring): the target from ``rng``, then directions from
    ``rng`` until one reaches it.

    Returns:
        :class:`BalancedDraw`; ``disturbance`` lies in the box ``+-balance.box`` and its label
        is within ``balance.tolerance`` of the target unless no direction reached the target
        (then it is the best corner found).
    """
    t = float(rng.uniform(0.0, balance.high))
    best: tuple[F64, float] | None = None
    for _ in range(DIRECTION_TRIES):
        u = _direction(rng)
        corner = np.sign(u) * balance.box
        reach = float(balance.label_of(corner))
        if reach >= t:
            return _on_ray(balance, u, t)
        if best is None or reach > best[1]:
            best = (corner, reach)
    assert best is not None
    return BalancedDraw(best[0], t, best[1])


def wode_label_function(
    calib: StereoCalibration,
    d_thr: float | F64,
    range_factor: float,
    points: int = TABLE_POINTS,
) -> LabelFunction:
    """WODE of ``calib`` as a sum of per-DoF tables (method section 5).

    WODE is ``sum_i |w_i(d_i) d_i| / delta_thr``, a sum of one-DoF terms; each term is tabulated
    at ``points`` nodes over ``[-f d_thr_i, f d_thr_i]`` (``points`` odd: 0 and both ends are
    nodes, so the corners are exact) and linearly interpolated: about 10 us a label, against a
    few milliseconds for :func:`~calq_datagen.geometry.wode.wode_label`. The interpolation error
    is about 1e-5 of ``L_hi`` at 257 nodes (3e-5 in WODE at most over 200 draws on the KITTI
    02/03 rig); the generator still stores the exact label of each draw.

    Returns:
        ``label_of(d)`` for ``d`` (6,) inside the box (outside, the end values are held).
    """
    if points < 3 or points % 2 == 0:
        raise ConfigError(f"points: expected an odd number >= 3, got {points!r}")
    thr = d_thr_vector(d_thr)
    box = float(range_factor) * thr
    ref = rectifying_rotations(calib, calib.R_right_left, calib.T_right_left)
    delta_thr, _ = wode_threshold(calib, thr, ref)
    grid = np.linspace(-1.0, 1.0, points)
    nodes = grid[:, None] * box[None, :]  # (points, 6): one disturbance per row, each DoF alone
    terms = np.stack([np.abs(dof_weights(calib, row, ref) * row) for row in nodes]) / delta_thr
    step = box * (2.0 / (points - 1))
    dofs = np.arange(6)

    def label_of(d: F64) -> float:
        pos = np.clip((np.asarray(d, dtype=np.float64) + box) / step, 0.0, points - 1.0)
        i0 = np.minimum(pos.astype(np.int64), points - 2)
        frac = pos - i0
        values = terms[i0, dofs] * (1.0 - frac) + terms[i0 + 1, dofs] * frac
        return float(values.sum())

    return label_of


def drift_harm_label_function(
    name: str,
    calib: StereoCalibration,
    rect: Rectification,
    crop: Crop,
    disparities_px: tuple[float, ...],
) -> LabelFunction:
    """A harm label (``misalignment_px`` or ``depth_error``, method section 10) of the drift
    rig: images rectified with the stored ``rect`` and formed with ``C + d``, over ``crop``
    (the dataset's fixed crop), at ``disparities_px``; a few hundred microseconds a label."""
    if name not in HARM_LABELS:
        raise ConfigError(f"label: expected one of {', '.join(HARM_LABELS)}, got {name!r}")

    def label_of(d: F64) -> float:
        rig = drift_rig(calib, rect, np.asarray(d, dtype=np.float64))
        return float(getattr(harm_labels(rig, crop, disparities_px), name))

    return label_of
