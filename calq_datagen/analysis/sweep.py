"""Per-DoF sweeps of WODE and ``e_epi``, their figures, and Spearman rank correlation.

Method sections 5, 6 and 8: to compare the label WODE with the classic epipolar error, disturb
one degree of freedom ``i`` at a time by ``d_i`` over ``[-f d_thr_i, f d_thr_i]`` (the others held
at 0), re-rectify a real raw pair with the disturbed calibration exactly as the generator does
(:func:`calq_datagen.geometry.rectify.rectify_pair`), and record at each step

- ``wode``: :func:`calq_datagen.geometry.wode.wode_label` of the true calibration and ``d``
  (dimensionless, 1 = every DoF at ``d_thr``);
- ``e_epi``: :func:`calq_datagen.geometry.epipolar.epipolar_error` of the rectified pair, in
  pixels of the rectified output images (NaN when SIFT finds too few matches);
- ``matches``: the number of SIFT matches behind ``e_epi``.

:func:`sweep` returns a :class:`SweepResult`; :func:`save_sweep` writes ``sweep.csv`` (columns
``dof, d, wode, e_epi, matches``) and the figures ``wode.png``, ``e_epi.png``, ``matches.png``
(:func:`sweep_figures` builds them). :func:`correlate` computes a Spearman rank correlation
between two columns of such a CSV (or any CSV, e.g. WODE against odometry drift).

Computation is pure apart from the reading and writing functions; matplotlib is imported only by
the figure functions.
"""

from __future__ import annotations

import csv
import io
import math
import textwrap
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import cv2
import numpy as np

from calq_common.atomic import atomic_path
from calq_common.errors import CalqError, ConfigError, ImageError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import DOF_NAMES, apply_disturbance, d_thr_vector
from calq_datagen.geometry.epipolar import DEFAULT_RATIO, MIN_MATCHES, epipolar_error
from calq_datagen.geometry.rectify import METHODS, RectificationSpec, rectify_pair
from calq_datagen.geometry.wode import wode_label

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DOF_UNITS: tuple[str, ...] = ("m", "m", "m", "rad", "rad", "rad")
_DOF_MEANING = ("along x", "along y", "along z", "about x", "about y", "about z")
CSV_COLUMNS: tuple[str, ...] = ("dof", "d", "wode", "e_epi", "matches")
DEFAULT_STEPS = 31
DEFAULT_RANGE = 1.5
MIN_CORRELATION_ROWS = 3


class TableError(CalqError, ValueError):
    """A CSV table given for analysis is missing, malformed, or lacks a column or rows."""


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
    output_size: tuple[int, int] | None,
    alpha: float,
    method: str,
    ratio: float,
    min_matches: int,
    single_thread: bool,
) -> _Point:
    """WODE, e_epi and match count of one disturbance ``d`` (6,) (runs in a worker)."""
    if single_thread:
        cv2.setNumThreads(1)  # one OpenCV thread per worker process: the workers fill the cores
    cpu_start = time.process_time()
    believed = apply_disturbance(calib_true, d)
    pair = rectify_pair(left, right, believed, RectificationSpec(output_size, alpha, method))
    err = epipolar_error(pair.left, pair.right, ratio=ratio, min_matches=min_matches)
    label = wode_label(calib_true, d, d_thr)
    return _Point(
        wode=float(label.wode),
        e_epi=float(err.e_epi),
        matches=int(err.matches),
        cpu_s=time.process_time() - cpu_start,
    )


def _check_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalibration) -> None:
    for name, img in (("left", left), ("right", right)):
        a = np.asarray(img)
        if a.dtype != np.uint8 or a.ndim not in (2, 3):
            raise ImageError(f"{name} image: expected (H, W) or (H, W, C) uint8, got {a.dtype}")
        if (a.shape[1], a.shape[0]) != tuple(calib.image_size):
            raise ImageError(
                f"{name} image: size {a.shape[1]}x{a.shape[0]} differs from the calibration's "
                f"image size {calib.image_size[0]}x{calib.image_size[1]}"
            )


def _check_output_size(
    calib: StereoCalibration, output_size: tuple[int, int] | None
) -> tuple[int, int]:
    if output_size is None:
        return calib.image_size
    try:
        w, h = (int(v) for v in output_size)
        ok = [w, h] == [float(v) for v in output_size]
    except (TypeError, ValueError):
        ok = False
    if not ok or w <= 0 or h <= 0:
        raise ConfigError(
            f"output_size: expected (width, height) as two positive integers, got {output_size!r}"
        )
    return w, h


def sweep(
    left: np.ndarray,
    right: np.ndarray,
    calib_true: StereoCalibration,
    d_thr: float | Sequence[float] | np.ndarray,
    *,
    steps: int = DEFAULT_STEPS,
    range_factor: float = DEFAULT_RANGE,
    output_size: tuple[int, int] | None = None,
    alpha: float = 0.0,
    method: str = "fast",
    workers: int = 1,
    ratio: float = DEFAULT_RATIO,
    min_matches: int = MIN_MATCHES,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Sweep each degree of freedom alone and record WODE, ``e_epi`` and the match count.

    Args:
        left, right: the raw (unrectified) pair, (H, W) or (H, W, 3) RGB uint8, of the size
            ``calib_true.image_size``.
        calib_true: the rig's valid calibration.
        d_thr: threshold, one number for all DoFs or (6,), metres (x, y, z) / radians.
        steps: odd number of grid points per DoF (the grid holds ``d = 0``).
        range_factor: the grid spans ``[-range_factor d_thr_i, +range_factor d_thr_i]``.
        output_size: ``(width, height)`` of the rectified images SIFT runs on (default: raw
            size); ``e_epi`` is in pixels of this size.
        alpha: ``cv2.stereoRectify`` free-scaling parameter (not the DoF), as in the generator.
        method: ``rectify_pair`` method, ``"fast"`` or ``"reference"``.
        workers: worker processes (joblib); each runs OpenCV single-threaded.
        ratio, min_matches: SIFT ratio test and fewest matches for a finite ``e_epi``.
        progress: called as ``progress(done, total)`` after each evaluated disturbance.

    Returns:
        A :class:`SweepResult` with ``6 * steps`` rows. The undisturbed point ``d = 0`` is
        evaluated once and shared by the six curves.

    Raises:
        ConfigError: a bad ``steps``, ``range_factor``, ``d_thr``, ``output_size``, ``method``
            or ``workers``.
        ImageError: an image is not 8-bit or its size differs from the calibration's.
    """
    grid = sweep_grid(steps, range_factor)
    d_thr_vec = d_thr_vector(d_thr)
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    if method not in METHODS:
        raise ConfigError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    _check_pair(left, right, calib_true)
    w, h = _check_output_size(calib_true, output_size)

    # Unique disturbances: d = 0 once, then every non-zero step of every DoF.
    disturbances = [np.zeros(6)]
    index: list[tuple[str, float, int]] = []  # (dof, d_i, position in `disturbances`)
    for i, name in enumerate(DOF_NAMES):
        for g in grid:
            if g == 0.0:
                index.append((name, 0.0, 0))
                continue
            d = np.zeros(6)
            d[i] = float(f"{g * d_thr_vec[i]:.12g}")  # -0.075, not -0.07500000000000001
            index.append((name, float(d[i]), len(disturbances)))
            disturbances.append(d)

    start = time.perf_counter()
    args = (d_thr_vec, output_size, float(alpha), method, float(ratio), int(min_matches))
    points = _run(left, right, calib_true, disturbances, args, int(workers), progress)
    seconds = time.perf_counter() - start

    return SweepResult(
        dof=tuple(name for name, _, _ in index),
        d=np.array([d for _, d, _ in index], dtype=np.float64),
        wode=np.array([points[k].wode for _, _, k in index], dtype=np.float64),
        e_epi=np.array([points[k].e_epi for _, _, k in index], dtype=np.float64),
        matches=np.array([points[k].matches for _, _, k in index], dtype=np.int64),
        d_thr=d_thr_vec,
        range_factor=float(range_factor),
        output_size=(int(w), int(h)),
        seconds=seconds,
        cpu_seconds=float(sum(p.cpu_s for p in points)),
    )


def _run(
    left: np.ndarray,
    right: np.ndarray,
    calib_true: StereoCalibration,
    disturbances: list[np.ndarray],
    args: tuple[Any, ...],
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> list[_Point]:
    total = len(disturbances)
    if workers == 1:
        results: Iterable[_Point] = (
            _evaluate(left, right, calib_true, d, *args, single_thread=False) for d in disturbances
        )
    else:
        from joblib import Parallel, delayed

        # loky processes; the images are memory-mapped into the workers once, not pickled per task.
        parallel = Parallel(n_jobs=workers, backend="loky", return_as="generator")
        results = parallel(
            delayed(_evaluate)(left, right, calib_true, d, *args, single_thread=True)
            for d in disturbances
        )
    points = []
    for k, point in enumerate(results, start=1):
        points.append(point)
        if progress is not None:
            progress(k, total)
    return points


# -- the CSV -----------------------------------------------------------------------------------


def _format_float(v: float) -> str:
    return "nan" if math.isnan(v) else repr(float(v))


def write_sweep_csv(result: SweepResult, out: str | Path | TextIO) -> None:
    """Write ``result`` as CSV with the header :data:`CSV_COLUMNS` (NaN written as ``nan``).

    ``out`` is a path (written to a temporary name, then renamed into place) or a text file.
    """
    if not isinstance(out, str | Path):
        _write_rows(result, out)
        return
    with atomic_path(out) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        _write_rows(result, f)


def _write_rows(result: SweepResult, f: TextIO) -> None:
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in result.rows():
        writer.writerow(
            [
                row["dof"],
                _format_float(row["d"]),
                _format_float(row["wode"]),
                _format_float(row["e_epi"]),
                row["matches"],
            ]
        )


# -- the figures -------------------------------------------------------------------------------

_STYLES = ("-o", "--s", ":^")


def sweep_figures(result: SweepResult, title: str = "") -> dict[str, Figure]:
    """The three figures of a sweep, keyed ``"wode"``, ``"e_epi"``, ``"matches"``.

    Each figure has two panels sharing the y-axis: translations x, y, z against ``d_i`` in
    metres and rotations alpha, beta, gamma against ``d_i`` in radians, each with a legend
    naming the DoFs, a secondary top axis ``d_i / d_thr`` (when the panel's three thresholds
    are equal) and dotted lines at ``+-d_thr``. ``e_epi`` uses a log scale; steps where it is
    NaN (too few matches) are marked with crosses on the bottom edge.
    """
    from matplotlib.figure import Figure

    w, h = result.output_size
    specs = {
        "wode": ("WODE (dimensionless; 1 = every DoF at d_thr)", "WODE"),
        "e_epi": (f"e_epi (px at {w}x{h}, log scale)", "Epipolar error e_epi"),
        "matches": ("SIFT matches (count)", "SIFT matches behind e_epi"),
    }
    figures: dict[str, Figure] = {}
    for key, (ylabel, what) in specs.items():
        fig = Figure(figsize=(11.0, 4.4), layout="constrained")
        axes = fig.subplots(1, 2, sharey=True)
        for panel, ax in enumerate(axes):
            dofs = range(3 * panel, 3 * panel + 3)
            _draw_panel(ax, result, key, dofs)
            ax.set_ylabel(ylabel if panel == 0 else "")
        if key == "e_epi" and np.any(np.isfinite(result.e_epi) & (result.e_epi > 0)):
            axes[0].set_yscale("log")
        heading = f"{what} against a disturbance of one DoF (others 0)"
        fig.suptitle(f"{heading}\n{textwrap.fill(title, 120)}" if title else heading)
        figures[key] = fig
    return figures


def _draw_panel(ax: Any, result: SweepResult, key: str, dofs: Iterable[int]) -> None:
    dofs = list(dofs)
    unit = DOF_UNITS[dofs[0]]
    kind = "translation" if unit == "m" else "rotation"
    curves = [result.curve(DOF_NAMES[i]) for i in dofs]
    for style, i, c in zip(_STYLES, dofs, curves, strict=True):
        ax.plot(
            c.d,
            getattr(c, key),
            style,
            color=f"C{i}",  # six distinct colours across both panels
            markersize=3.5,
            linewidth=1.4,
            label=f"{c.dof} ({_DOF_MEANING[i]})",
        )
    if key == "e_epi":  # after the curves, so that the legend lists the DoFs first
        label = "x marks: NaN (too few matches)"
        for i, c in zip(dofs, curves, strict=True):
            bad = ~np.isfinite(c.e_epi)
            if np.any(bad):
                ax.plot(
                    c.d[bad],
                    np.full(int(bad.sum()), 0.02),  # just above the bottom edge
                    "x",
                    color=f"C{i}",
                    markersize=7,
                    transform=ax.get_xaxis_transform(),
                    label=label,
                )
                label = "_nolegend_"
    thr = result.d_thr[dofs]
    if np.allclose(thr, thr[0]):
        t = float(thr[0])
        for s in (-t, t):
            ax.axvline(s, color="0.5", linestyle=":", linewidth=1.0)
        top = ax.secondary_xaxis("top", functions=(lambda v, t=t: v / t, lambda v, t=t: v * t))
        top.set_xlabel(f"d_i / d_thr  (d_thr = {t:g} {unit}; dotted: +-d_thr)")
    ax.set_xlabel(f"d_i, {kind} ({unit})")
    ax.grid(True, alpha=0.3)
    ax.legend(title="degree of freedom", fontsize=8, title_fontsize=8, loc="best")


def save_sweep(result: SweepResult, out_dir: str | Path, title: str = "") -> dict[str, Path]:
    """Write ``sweep.csv``, ``wode.png``, ``e_epi.png`` and ``matches.png`` into ``out_dir``.

    The folder is created if needed; each file is written to a temporary name and renamed into
    place. Returns the paths keyed ``"csv"``, ``"wode"``, ``"e_epi"``, ``"matches"``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: expected an output folder, found a file")
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "sweep.csv"}
    write_sweep_csv(result, paths["csv"])
    for key, fig in sweep_figures(result, title=title).items():
        path = out / f"{key}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        paths[key] = path
    return paths


# -- correlation -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Correlation:
    """Spearman rank correlation of two CSV columns over the rows where both are finite.

    Attributes:
        x, y: the column names; ``rho``: Spearman's rank correlation in [-1, 1];
        ``p_value``: two-sided p-value of ``rho = 0`` (scipy); ``n``: rows used;
        ``dropped``: rows ignored because a value was NaN, empty or infinite.
    """

    x: str
    y: str
    rho: float
    p_value: float
    n: int
    dropped: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "x": self.x,
            "y": self.y,
            "rho": self.rho,
            "p_value": self.p_value,
            "n": self.n,
            "dropped": self.dropped,
        }


def read_table(source: str | Path | TextIO) -> dict[str, list[str]]:
    """The columns of a CSV with a header row, as ``{name: [cell, ...]}`` (strings).

    Raises:
        TableError: the file is missing, unreadable or empty, a column name repeats, or a row
            has the wrong number of fields.
    """
    name = str(source) if isinstance(source, str | Path) else getattr(source, "name", "<stream>")
    if isinstance(source, str | Path):
        path = Path(source)
        if path.is_dir():
            raise TableError(f"{path}: expected a CSV file, found a folder")
        if not path.is_file():
            raise TableError(f"{path}: CSV file not found")
        try:
            text = path.read_text(encoding="utf-8-sig")  # tolerate a byte-order mark
        except (OSError, UnicodeDecodeError) as exc:
            raise TableError(f"{path}: not a readable UTF-8 text file ({exc})") from exc
        stream: TextIO = io.StringIO(text)
    else:
        stream = source
    try:
        rows = list(csv.reader(stream))
    except csv.Error as exc:
        raise TableError(f"{name}: not a valid CSV file ({exc})") from exc
    rows = [r for r in rows if r]
    if not rows:
        raise TableError(f"{name}: empty CSV file, expected a header row")
    header = [c.strip() for c in rows[0]]
    repeated = sorted({c for c in header if header.count(c) > 1})
    if repeated:
        raise TableError(f"{name}: repeated column name(s) {', '.join(map(repr, repeated))}")
    columns: dict[str, list[str]] = {c: [] for c in header}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise TableError(
                f"{name}: row {line} has {len(row)} fields, expected {len(header)} as in the header"
            )
        for c, cell in zip(header, row, strict=True):
            columns[c].append(cell.strip())
    return columns


def _numeric(name: str, column: str, cells: list[str]) -> np.ndarray:
    values = np.empty(len(cells))
    for k, cell in enumerate(cells):
        if cell == "":
            values[k] = np.nan
            continue
        try:
            values[k] = float(cell)
        except ValueError:
            raise TableError(
                f"{name}: column {column!r}, row {k + 2}: expected a number, got {cell!r}"
            ) from None
    return values


def correlate(source: str | Path | TextIO, x: str, y: str) -> Correlation:
    """Spearman rank correlation (``scipy.stats.spearmanr``) of columns ``x`` and ``y``.

    Rows where either value is empty, NaN or infinite are ignored and counted in
    ``Correlation.dropped``.

    Raises:
        TableError: a missing or malformed file, an unknown column (the message names the
            available ones), a non-numeric cell, fewer than 3 usable rows, or a constant column.
    """
    from scipy.stats import spearmanr

    name = str(source) if isinstance(source, str | Path) else getattr(source, "name", "<stream>")
    table = read_table(source)
    for column in (x, y):
        if column not in table:
            raise TableError(f"{name}: no column {column!r}; available columns: {', '.join(table)}")
    xs = _numeric(name, x, table[x])
    ys = _numeric(name, y, table[y])
    ok = np.isfinite(xs) & np.isfinite(ys)
    n = int(ok.sum())
    if n < MIN_CORRELATION_ROWS:
        raise TableError(
            f"{name}: {n} rows with finite {x!r} and {y!r}, expected at least "
            f"{MIN_CORRELATION_ROWS} for a rank correlation"
        )
    for column, values in ((x, xs[ok]), (y, ys[ok])):
        if np.all(values == values[0]):
            raise TableError(
                f"{name}: column {column!r} is constant over the {n} usable rows, "
                "so its rank correlation is undefined"
            )
    res = spearmanr(xs[ok], ys[ok])
    return Correlation(
        x=x,
        y=y,
        rho=float(res.statistic),
        p_value=float(res.pvalue),
        n=n,
        dropped=len(xs) - n,
    )
