"""Per-DoF sweeps of WODE and ``e_epi`` (pure computation; files in :mod:`.sweep_io`).

Method sections 5, 6 and 8: to compare the label WODE with the classic epipolar error, disturb
one degree of freedom ``i`` at a time by ``d_i`` over ``[-f d_thr_i, f d_thr_i]`` (the others held
at 0), re-rectify a real raw pair with the disturbed calibration exactly as the generator does
(:func:`calq_datagen.geometry.rectify.rectify_pair`), and record at each step

- ``wode``: :func:`calq_datagen.geometry.wode.wode_label` of the true calibration and ``d``
  (dimensionless, 1 = every DoF at ``d_thr``);
- ``e_epi``: :func:`calq_datagen.geometry.epipolar.epipolar_error` of the rectified pair, in
  pixels of the rectified output images (NaN when SIFT finds too few matches);
- ``matches``: the number of SIFT matches behind ``e_epi``.

:func:`sweep` evaluates a :class:`SweepSpec` and returns a :class:`SweepResult`;
:func:`calq_datagen.analysis.sweep_io.save_sweep` writes its CSV and figures, and
:func:`calq_datagen.analysis.correlation.correlate` ranks two columns of such a CSV.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calq_common.errors import ConfigError, ImageError
from calq_common.progress import Progress
from calq_common.workers import init_worker
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import DOF_NAMES, apply_disturbance, d_thr_vector
from calq_datagen.geometry.epipolar import DEFAULT_RATIO, MIN_MATCHES, epipolar_error
from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair
from calq_datagen.geometry.wode import wode_label

DOF_UNITS: tuple[str, ...] = ("m", "m", "m", "rad", "rad", "rad")
CSV_COLUMNS: tuple[str, ...] = ("dof", "d", "wode", "e_epi", "matches")
DEFAULT_STEPS = 31
DEFAULT_RANGE = 1.5


# -- the sweep ---------------------------------------------------------------------------------


def sweep_grid(steps: int = DEFAULT_STEPS, range_factor: float = DEFAULT_RANGE) -> np.ndarray:
    """(steps,) float64 multiples of ``d_thr`` from ``-range_factor`` to ``+range_factor``.

    ``steps`` must be odd (at least 3) so that the grid holds ``0`` exactly, at its centre.

    Raises:
        ConfigError: ``steps`` even or below 3, ``range_factor`` not positive and finite.
    """
    if isinstance(steps, bool) or int(steps) != steps or steps < 3 or steps % 2 == 0:
        raise ConfigError(
            f"steps: expected an odd integer >= 3 (so that the grid includes d = 0), got {steps!r}"
        )
    if not (math.isfinite(range_factor) and range_factor > 0):
        raise ConfigError(f"range: expected a positive number, got {range_factor!r}")
    grid = np.linspace(-range_factor, range_factor, int(steps))
    grid[int(steps) // 2] = 0.0
    return grid


@dataclass(frozen=True, eq=False)
class SweepCurve:
    """One degree of freedom of a sweep, ordered by ``d``.

    Attributes:
        dof: the DoF name (one of :data:`DOF_NAMES`); ``unit``: ``"m"`` or ``"rad"``.
        d: (S,) disturbance of that DoF, metres or radians; ``d_norm``: (S,) ``d / d_thr_i``.
        wode, e_epi: (S,) as in :class:`SweepResult`; ``matches``: (S,) int64.
    """

    dof: str
    unit: str
    d: np.ndarray
    d_norm: np.ndarray
    wode: np.ndarray
    e_epi: np.ndarray
    matches: np.ndarray


@dataclass(frozen=True, eq=False)
class SweepResult:
    """A per-DoF sweep: one row per (DoF, step), DoFs in :data:`DOF_NAMES` order, ``d`` rising.

    Attributes:
        dof: (N,) DoF name of each row.
        d: (N,) float64 disturbance of that DoF alone, metres (x, y, z) or radians.
        wode: (N,) float64 WODE label of the disturbance (dimensionless).
        e_epi: (N,) float64 RMS row difference of SIFT matches, pixels of the rectified output
            (``output_size``); NaN where fewer than ``min_matches`` matches were found.
        matches: (N,) int64 number of SIFT matches.
        d_thr: (6,) float64 thresholds, metres / radians.
        range_factor: the sweep covers ``[-range_factor d_thr_i, range_factor d_thr_i]``.
        output_size: ``(width, height)`` of the rectified images SIFT ran on, pixels.
        seconds: wall time of the sweep (informational).
        cpu_seconds: CPU time of the evaluations summed over the workers (informational; on
            a shared machine it tells the work apart from the waiting).
    """

    dof: tuple[str, ...]
    d: np.ndarray
    wode: np.ndarray
    e_epi: np.ndarray
    matches: np.ndarray
    d_thr: np.ndarray
    range_factor: float
    output_size: tuple[int, int]
    seconds: float = float("nan")
    cpu_seconds: float = float("nan")

    def __post_init__(self) -> None:
        n = len(self.dof)
        for name in ("d", "wode", "e_epi", "matches", "d_thr"):
            a = np.array(getattr(self, name), copy=True)
            if name != "d_thr" and a.shape != (n,):
                raise ValueError(f"SweepResult.{name}: expected shape ({n},), got {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "dof", tuple(self.dof))

    def __len__(self) -> int:
        return len(self.dof)

    @property
    def steps(self) -> int:
        """Steps per degree of freedom."""
        return len(self) // len(DOF_NAMES)

    def curve(self, dof: str) -> SweepCurve:
        """The rows of one degree of freedom (a name of :data:`DOF_NAMES`)."""
        if dof not in DOF_NAMES:
            raise KeyError(f"unknown degree of freedom {dof!r}, expected one of {DOF_NAMES}")
        i = DOF_NAMES.index(dof)
        rows = np.array([k for k, name in enumerate(self.dof) if name == dof], dtype=np.int64)
        order = rows[np.argsort(self.d[rows], kind="stable")]
        return SweepCurve(
            dof=dof,
            unit=DOF_UNITS[i],
            d=self.d[order],
            d_norm=self.d[order] / self.d_thr[i],
            wode=self.wode[order],
            e_epi=self.e_epi[order],
            matches=self.matches[order],
        )

    def rows(self) -> list[dict[str, Any]]:
        """The CSV rows, one dict per (DoF, step) with the keys of :data:`CSV_COLUMNS`."""
        return [
            {
                "dof": self.dof[k],
                "d": float(self.d[k]),
                "wode": float(self.wode[k]),
                "e_epi": float(self.e_epi[k]),
                "matches": int(self.matches[k]),
            }
            for k in range(len(self))
        ]


@dataclass(frozen=True)
class SweepSpec:
    """How a sweep samples and measures (everything but the pair, the rig and ``d_thr``).

    Attributes:
        steps: odd number of grid points per DoF (the grid holds ``d = 0``).
        range_factor: the grid spans ``[-range_factor d_thr_i, +range_factor d_thr_i]``.
        output_size: ``(width, height)`` of the rectified images SIFT runs on, pixels (default
            ``None``: the raw size); ``e_epi`` is in pixels of this size.
        alpha: ``cv2.stereoRectify`` free-scaling parameter (not the DoF), as in the generator.
        method: ``rectify_pair`` method, ``"fast"`` or ``"reference"``.
        ratio, min_matches: SIFT ratio test and fewest matches for a finite ``e_epi``.
    """

    steps: int = DEFAULT_STEPS
    range_factor: float = DEFAULT_RANGE
    output_size: tuple[int, int] | None = None
    alpha: float = 0.0
    method: str = "fast"
    ratio: float = DEFAULT_RATIO
    min_matches: int = MIN_MATCHES

    @property
    def rectification(self) -> RectificationSpec:
        """Output size, alpha and method as the spec of :func:`rectify_pair` (ConfigError
        naming a bad value)."""
        return RectificationSpec(self.output_size, float(self.alpha), self.method)

    @property
    def evaluations(self) -> int:
        """The number of distinct disturbances a sweep evaluates: ``d = 0`` once, then every
        non-zero step of the six DoFs (what its :data:`Progress` counts up to)."""
        return 1 + len(DOF_NAMES) * (len(sweep_grid(self.steps, self.range_factor)) - 1)


@dataclass(frozen=True)
class _Measure:
    """How every disturbance of a sweep is measured, built once: the rectification and the
    SIFT settings (plain numbers)."""

    rectification: RectificationSpec
    ratio: float
    min_matches: int


@dataclass(frozen=True)
class _Point:
    wode: float
    e_epi: float
    matches: int
    cpu_s: float


def _evaluate(
    left: np.ndarray,
    right: np.ndarray,
    calib_true: StereoCalibration,
    d: np.ndarray,
    d_thr: np.ndarray,
    measure: _Measure,
    single_thread: bool,
) -> _Point:
    """WODE, e_epi and match count of one disturbance ``d`` (6,) (runs in a worker)."""
    if single_thread:
        cv2.setNumThreads(1)  # one OpenCV thread per worker process: the workers fill the cores
    cpu_start = time.process_time()
    believed = apply_disturbance(calib_true, d)
    pair = rectify_pair(left, right, believed, measure.rectification)
    err = epipolar_error(
        pair.left, pair.right, ratio=measure.ratio, min_matches=measure.min_matches
    )
    label = wode_label(calib_true, d, d_thr)
    return _Point(
        wode=float(label.wode),
        e_epi=float(err.e_epi),
        matches=int(err.matches),
        cpu_s=time.process_time() - cpu_start,
    )


def _validate_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalibration) -> None:
    for name, img in (("left", left), ("right", right)):
        a = np.asarray(img)
        if a.dtype != np.uint8 or a.ndim not in (2, 3):
            raise ImageError(f"{name} image: expected (H, W) or (H, W, C) uint8, got {a.dtype}")
        if (a.shape[1], a.shape[0]) != tuple(calib.image_size):
            raise ImageError(
                f"{name} image: size {a.shape[1]}x{a.shape[0]} differs from the calibration's "
                f"image size {calib.image_size[0]}x{calib.image_size[1]}"
            )


def _disturbances(
    grid: np.ndarray, d_thr: np.ndarray
) -> tuple[list[np.ndarray], list[tuple[str, float, int]]]:
    """The distinct disturbances (6,) of a sweep, ``d = 0`` first, and its rows in order as
    ``(dof, d_i, position in the disturbances)``; ``grid`` in multiples of ``d_thr`` (6,)."""
    disturbances = [np.zeros(6)]
    index: list[tuple[str, float, int]] = []
    for i, name in enumerate(DOF_NAMES):
        for g in grid:
            if g == 0.0:
                index.append((name, 0.0, 0))
                continue
            d = np.zeros(6)
            d[i] = float(f"{g * d_thr[i]:.12g}")  # -0.075, not -0.07500000000000001
            index.append((name, float(d[i]), len(disturbances)))
            disturbances.append(d)
    return disturbances, index


def sweep(
    left: np.ndarray,
    right: np.ndarray,
    calib_true: StereoCalibration,
    d_thr: float | list[float] | tuple[float, ...] | np.ndarray,
    spec: SweepSpec | None = None,
    *,
    workers: int = 1,
    progress: Progress | None = None,
) -> SweepResult:
    """Sweep each degree of freedom alone and record WODE, ``e_epi`` and the match count.

    Args:
        left, right: the raw (unrectified) pair, (H, W) or (H, W, 3) RGB uint8, of the size
            ``calib_true.image_size``.
        calib_true: the rig's valid calibration.
        d_thr: threshold, one number for all DoFs or (6,), metres (x, y, z) / radians.
        spec: the grid and the measurement (default :class:`SweepSpec`).
        workers: worker processes (joblib); each runs OpenCV single-threaded.
        progress: called with 1 after each evaluated disturbance (``spec.evaluations`` in all).

    Returns:
        A :class:`SweepResult` with ``6 * spec.steps`` rows. The undisturbed point ``d = 0`` is
        evaluated once and shared by the six curves.

    Raises:
        ConfigError: a bad ``steps``, ``range_factor``, ``d_thr``, ``output_size``, ``method``
            or ``workers``.
        ImageError: an image is not 8-bit or its size differs from the calibration's.
    """
    spec = spec or SweepSpec()
    grid = sweep_grid(spec.steps, spec.range_factor)
    d_thr_vec = d_thr_vector(d_thr)
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    rectification = spec.rectification  # checks output_size, alpha and method
    _validate_pair(left, right, calib_true)
    w, h = rectification.size_for(calib_true)
    disturbances, index = _disturbances(grid, d_thr_vec)

    start = time.perf_counter()
    measure = _Measure(rectification, float(spec.ratio), int(spec.min_matches))
    task = _Task(left, right, calib_true, d_thr_vec, measure)
    points = _run(task, disturbances, int(workers), progress)
    seconds = time.perf_counter() - start

    return SweepResult(
        dof=tuple(name for name, _, _ in index),
        d=np.array([d for _, d, _ in index], dtype=np.float64),
        wode=np.array([points[k].wode for _, _, k in index], dtype=np.float64),
        e_epi=np.array([points[k].e_epi for _, _, k in index], dtype=np.float64),
        matches=np.array([points[k].matches for _, _, k in index], dtype=np.int64),
        d_thr=d_thr_vec,
        range_factor=float(spec.range_factor),
        output_size=(int(w), int(h)),
        seconds=seconds,
        cpu_seconds=float(sum(p.cpu_s for p in points)),
    )


@dataclass(frozen=True)
class _Task:
    """What every evaluation of one sweep shares: the raw pair, the true rig, ``d_thr`` (6,)
    and how each disturbance is measured."""

    left: np.ndarray
    right: np.ndarray
    calib_true: StereoCalibration
    d_thr: np.ndarray
    measure: _Measure


def _run(
    task: _Task, disturbances: list[np.ndarray], workers: int, progress: Progress | None
) -> list[_Point]:
    t = task
    if workers == 1:
        results: Iterable[_Point] = (
            _evaluate(t.left, t.right, t.calib_true, d, t.d_thr, t.measure, single_thread=False)
            for d in disturbances
        )
    else:
        from joblib import Parallel, delayed

        # loky processes; the images are memory-mapped into the workers once, not pickled per task.
        parallel = Parallel(
            n_jobs=workers,
            backend="loky",
            return_as="generator",
            initializer=init_worker,
            initargs=(os.getpid(),),
        )
        results = parallel(
            delayed(_evaluate)(t.left, t.right, t.calib_true, d, t.d_thr, t.measure, True)
            for d in disturbances
        )
    points = []
    for point in results:
        points.append(point)
        if progress is not None:
            progress(1)
    return points
