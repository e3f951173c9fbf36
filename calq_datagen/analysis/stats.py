"""Looking at a dataset: statistics and histograms of every label (``inspect`` is in
:mod:`.sample_view`; ``verify`` in :mod:`calq_datagen.shards.verify`).

Works on a dataset folder (``OUT`` with ``manifest.json``) or a single shard file. Only labels
are read for statistics (images are not touched), so it is cheap on large datasets. Plots use
matplotlib's Agg canvas directly (no display, no global backend switch).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_path
from calq_common.errors import ShardError
from calq_datagen.analysis.flatness import Flatness, label_flatness, label_high_of
from calq_datagen.geometry.disturbance import DOF_NAMES
from calq_datagen.shards import (
    LABEL_NAMES,
    SPLITS,
    ShardReader,
    shard_paths,
)

PERCENTILES = (5, 25, 50, 75, 95)
HIST_BIN = 0.1  # WODE histogram bin width
_BAR = 40  # characters of the longest text-histogram bar
DOF_UNITS = ("mm", "mm", "mm", "mrad", "mrad", "mrad")

LABEL_UNITS = {
    "wode": "delta / delta_thr",
    "misalignment_px": "px",
    "depth_error": "relative",
    "e_epi": "px",
    "misalignment_px_exact": "px",
    "depth_error_exact": "relative",
}


def label_names(labels: Mapping[str, np.ndarray], declared: Iterable[str] = ()) -> list[str]:
    """The labels present in ``labels`` (a shard's label arrays): those of
    :data:`LABEL_NAMES`, then any other 1-D one named in ``declared`` (the shard's ``labels``
    attribute), in that order."""
    names = [k for k in LABEL_NAMES if k in labels]
    extra = [k for k in declared if k not in names and k in labels and labels[k].ndim == 1]
    return names + extra


def _label_summary(values: np.ndarray, threshold: float | None) -> dict[str, Any]:
    """Range, percentiles, mean and the NaN and infinite shares of one label (n,) (a harm
    label is infinite where stereo has no positive disparity left); with ``threshold``, also
    the share above it."""
    finite = values[np.isfinite(values)]
    n = max(1, values.size)
    out: dict[str, Any] = {
        "nan_share": float(np.isnan(values).sum() / n),
        "inf_share": float(np.isinf(values).sum() / n),
    }
    if not finite.size:
        return out | {"min": None, "mean": None, "max": None}
    out |= {
        "min": float(finite.min()),
        **{f"p{p}": float(np.percentile(finite, p)) for p in PERCENTILES},
        "mean": float(finite.mean()),
        "max": float(finite.max()),
    }
    if threshold is not None:
        out["threshold"] = threshold
        out["share_above_threshold"] = float(np.mean(finite > threshold))
    return out


@dataclass(frozen=True)
class SplitStats:
    """Statistics of one split.

    Attributes:
        n: samples.
        image_shape: ``(H, W, C)``.
        wode: (n,) float64 labels.
        disturbance: (n, 6) float64, metres and radians.
        labels: every other label present (:data:`LABEL_NAMES` order), (n,) float64 each:
            ``e_epi`` and ``misalignment_px`` pixels, ``depth_error`` relative; NaN where a
            shard lacks it or the value is undefined.
        thresholds: {label: its value at ``d_thr``} where the shards state it.
        flatness: the primary label's histogram on ``[0, L_hi]`` (:mod:`.flatness`), where
            ``L_hi`` is known.
    """

    split: str
    n: int
    image_shape: tuple[int, int, int]
    wode: np.ndarray
    disturbance: np.ndarray
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    thresholds: dict[str, float] = field(default_factory=dict)
    flatness: Flatness | None = None

    @property
    def e_epi(self) -> np.ndarray | None:
        """(n,) float64 epipolar error in pixels when stored, else None."""
        return self.labels.get("e_epi")

    def summary(self) -> dict[str, Any]:
        w = self.wode
        d: dict[str, Any] = {"n": self.n, "image_shape": list(self.image_shape)}
        if self.n:
            d["wode"] = {
                "min": float(w.min()),
                **{f"p{p}": float(np.percentile(w, p)) for p in PERCENTILES},
                "mean": float(w.mean()),
                "max": float(w.max()),
                "share_above_1": float(np.mean(w > 1.0)),
            }
            d["disturbance_abs_max"] = dict(
                zip(DOF_NAMES, np.abs(self.disturbance).max(axis=0).tolist(), strict=True)
            )
            for name, values in self.labels.items():
                d[name] = _label_summary(values, self.thresholds.get(name))
            if self.e_epi is not None:
                finite = self.e_epi[np.isfinite(self.e_epi)]
                d["e_epi"]["median"] = float(np.median(finite)) if finite.size else None
            if self.flatness is not None:
                d["flatness"] = self.flatness.to_dict()
        return d


@dataclass(frozen=True)
class DatasetStats:
    """Statistics of a dataset folder or shard, per split (splits without samples left out)."""

    path: Path
    splits: dict[str, SplitStats]
    d_thr: tuple[float, ...] = ()
    range_factor: float = 1.5
    sampling: str = "uniform"

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "sampling": self.sampling,
            "d_thr": list(self.d_thr),
            "range_factor": self.range_factor,
            "total": sum(s.n for s in self.splits.values()),
            "splits": {k: s.summary() for k, s in self.splits.items()},
        }


def _split_stats(
    split: str,
    shape: tuple[int, int, int],
    parts: list[dict[str, np.ndarray]],
    thresholds: dict[str, float],
    primary: tuple[str, float | None],
) -> SplitStats:
    """One split's statistics from its shards' label arrays (a label missing from a shard is
    NaN there); ``primary`` is the primary label and its ``L_hi`` (None: unknown)."""
    wode = np.concatenate([p["wode"].astype(np.float64) for p in parts])
    dist = np.concatenate([p["disturbance"] for p in parts]).reshape(-1, 6)
    present = {k: np.zeros(1) for p in parts for k in p if k not in ("wode", "disturbance")}
    names = label_names(present) + [k for k in present if k not in LABEL_NAMES]
    labels = {
        k: np.concatenate(
            [
                np.asarray(p[k], np.float64) if k in p else np.full(len(p["wode"]), np.nan)
                for p in parts
            ]
        )
        for k in names
    }
    name, high = primary
    values = wode if name == "wode" else labels.get(name)
    flat = None if high is None or values is None else label_flatness(name, values, high)
    return SplitStats(split, int(wode.size), shape, wode, dist, labels, thresholds, flat)


def dataset_stats(path: str | Path) -> DatasetStats:
    """Read every shard's labels under ``path`` (a dataset folder or one shard file)."""
    p = Path(path)
    paths = shard_paths(p)
    if not paths:
        raise ShardError(f"{p}: no shards found")
    parts: dict[str, list[dict[str, np.ndarray]]] = {}
    shapes: dict[str, tuple[int, int, int]] = {}
    thresholds: dict[str, float] = {}
    d_thr: tuple[float, ...] = ()
    rf = 1.5
    primary: tuple[str, float | None] | None = None
    sampling = "uniform"
    for sp in paths:
        with ShardReader(sp) as r:
            info = r.info
            if primary is None:  # one recipe per dataset: the first shard's
                name = info.primary
                primary, sampling = (name, label_high_of(info)), info.sampling
            split = r.split or sp.parent.name
            labels = r.labels()
            keep = ["disturbance", *label_names(labels, info.labels)]
            parts.setdefault(split, []).append({k: labels[k] for k in keep})
            shapes.setdefault(split, r.image_shape)
            thresholds |= info.label_thresholds
            d_thr, rf = info.d_thr, info.range_factor
    order = [s for s in SPLITS if s in parts] + sorted(set(parts) - set(SPLITS))
    assert primary is not None
    splits = {s: _split_stats(s, shapes[s], parts[s], thresholds, primary) for s in order}
    return DatasetStats(p, splits, d_thr, rf, str(sampling))


def nice_bin_width(values: np.ndarray, bins: int = 20) -> float:
    """A bin width of 1, 2 or 5 times a power of ten that splits ``[0, max(values)]`` into
    about ``bins`` bins (:data:`HIST_BIN` when no value is finite and positive)."""
    v = np.asarray(values, dtype=np.float64)
    top = float(v[np.isfinite(v)].max()) if np.isfinite(v).any() else 0.0
    if top <= 0:
        return HIST_BIN
    raw = top / bins
    power = 10.0 ** np.floor(np.log10(raw))
    return float(next(m * power for m in (1, 2, 5, 10) if m * power >= raw))


def text_histogram(values: np.ndarray, bin_width: float = HIST_BIN, width: int = _BAR) -> str:
    """A terminal histogram of ``values`` (bins of ``bin_width`` from 0), one line per bin.

    Bin edges get as many decimals as ``bin_width`` needs (one for 0.1 and above)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "  (no values)"
    top = max(bin_width, float(np.ceil(v.max() / bin_width + 1e-9)) * bin_width)
    edges = np.arange(0.0, top + bin_width / 2, bin_width)
    counts, _ = np.histogram(np.clip(v, 0, None), bins=edges)
    peak = max(1, int(counts.max()))
    dec = max(1, int(np.ceil(-np.log10(bin_width) - 1e-9)))
    wide = max(4, len(f"{top:.{dec}f}"))
    lines = []
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        bar = "#" * round(width * c / peak)
        lines.append(f"  {lo:{wide}.{dec}f}-{hi:{wide}.{dec}f} {c:7d} {bar}")
    return "\n".join(lines)


def _format_label(name: str, values: np.ndarray, m: dict[str, Any]) -> list[str]:
    """Text rows of one label other than wode: range, percentiles, shares; its histogram."""
    unit = LABEL_UNITS.get(name, "")
    head = f"  {name}" + (f" ({unit})" if unit else "")
    if m["min"] is None:
        return [f"{head}: no finite values"]
    pct = " ".join(f"p{p} {m[f'p{p}']:.4g}" for p in PERCENTILES)
    line = f"{head} min {m['min']:.4g} {pct} mean {m['mean']:.4g} max {m['max']:.4g}"
    if "threshold" in m:
        line += f"; above {m['threshold']:.4g} (d_thr): {100 * m['share_above_threshold']:.1f} %"
    if m["nan_share"]:
        line += f"; NaN {100 * m['nan_share']:.1f} %"
    if m.get("inf_share"):
        line += f"; infinite {100 * m['inf_share']:.1f} %"
    return [line, text_histogram(values, nice_bin_width(values))]


def _summary_row(name: str, m: dict[str, Any]) -> str:
    """One label of the short report: median, 5-95 % range, max, the share above its threshold
    (WODE: above 1.0, every DoF at d_thr)."""
    unit = LABEL_UNITS.get(name, "")
    unit = "" if name == "wode" or not unit else f" {unit}"
    if m.get("min") is None:
        return f"  {name:<21} no finite values"
    row = (
        f"  {name:<21} median {m['p50']:.3g}{unit}, p5-p95 {m['p5']:.3g} .. {m['p95']:.3g}, "
        f"max {m['max']:.3g}"
    )
    if "share_above_1" in m:
        row += f", above 1.0: {100 * m['share_above_1']:.1f} %"
    elif "share_above_threshold" in m:
        row += f", above {m['threshold']:.3g} (d_thr): {100 * m['share_above_threshold']:.1f} %"
    return row


def format_summary(stats: DatasetStats) -> str:
    """The short report of ``calq-datagen stats``: per split its size, one row per label and
    the primary label's flatness (:func:`format_stats` has the full tables)."""
    total = sum(s.n for s in stats.splits.values())
    out = [f"{stats.path}: {total} samples, {stats.sampling} sampling (--full: every table)"]
    for name, s in stats.splits.items():
        H, W, C = s.image_shape
        out.append(f"[{name}] {s.n} samples, images {W}x{H}x{C}")
        if not s.n:
            continue
        summary = s.summary()
        out.append(_summary_row("wode", summary["wode"]))
        out += [_summary_row(label, summary[label]) for label in s.labels]
        if s.flatness is not None:
            out.append(s.flatness.line())
    return "\n".join(out)


def format_stats(stats: DatasetStats) -> str:
    """The full report of ``calq-datagen stats --full``: percentiles and a histogram of every
    label per split."""
    out = [
        f"{stats.path}: {sum(s.n for s in stats.splits.values())} samples, "
        f"{stats.sampling} sampling"
    ]
    for name, s in stats.splits.items():
        H, W, C = s.image_shape
        out.append(f"[{name}] {s.n} samples, images {W}x{H}x{C}")
        if not s.n:
            continue
        summary = s.summary()
        m = summary["wode"]
        pct = " ".join(f"p{p} {m[f'p{p}']:.3f}" for p in PERCENTILES)
        out.append(
            f"  wode min {m['min']:.3f} {pct} mean {m['mean']:.3f} max {m['max']:.3f}; "
            f"above 1.0: {100 * m['share_above_1']:.1f} %"
        )
        out.append(text_histogram(s.wode))
        if s.flatness is not None:
            out.append(s.flatness.line())
        if s.e_epi is not None:
            e = summary["e_epi"]
            med = "n/a" if e["median"] is None else f"{e['median']:.2f} px"
            out.append(f"  e_epi median {med}, NaN (too few matches) {100 * e['nan_share']:.1f} %")
        for label, values in s.labels.items():
            out += _format_label(label, values, summary[label])
    return "\n".join(out)


def agg_figure(nrows: int, ncols: int, size: tuple[float, float]) -> tuple[Any, np.ndarray]:
    """A matplotlib figure on its own Agg canvas (no display, no global backend switch) and
    its (nrows, ncols) array of axes; ``size`` (width, height) in inches."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _plot_wode(row: np.ndarray, splits: list[SplitStats]) -> None:
    wmax = max([float(s.wode.max()) for s in splits if s.n] + [1.0])
    bins = np.arange(0.0, wmax + HIST_BIN, HIST_BIN / 2)
    for ax in row:
        ax.set_visible(False)
    for ax, s in zip(row, splits[:3], strict=False):
        ax.set_visible(True)
        ax.hist(s.wode, bins=bins, color="tab:blue")
        ax.axvline(1.0, color="tab:red", ls="--", lw=1, label="wode = 1 (d_thr)")
        ax.set_title(f"WODE, {s.split} (n = {s.n})")
        ax.set_xlabel("wode (delta / delta_thr)")
        ax.set_ylabel("samples")
        ax.legend(loc="upper right", fontsize=8)


def _plot_label(ax: Any, name: str, splits: list[SplitStats]) -> None:
    """One label's histogram, the splits overlaid, its d_thr value dashed when known."""
    values = [s.labels[name] for s in splits if name in s.labels]
    finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
    top = float(finite.max()) if finite.size else 1.0
    edges = np.linspace(min(0.0, float(finite.min()) if finite.size else 0.0), top, 41)
    for s in splits:
        v = s.labels.get(name)
        if v is not None and np.isfinite(v).any():
            ax.hist(v[np.isfinite(v)], bins=edges, histtype="step", lw=1.5, label=s.split)
    threshold = next((s.thresholds[name] for s in splits if name in s.thresholds), None)
    if threshold is not None:
        ax.axvline(threshold, color="tab:red", ls="--", lw=1, label=f"at d_thr {threshold:.3g}")
    unit = LABEL_UNITS.get(name, "")
    ax.set_title(name)
    ax.set_xlabel(f"{name} ({unit})" if unit else name)
    ax.set_ylabel("samples")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.6)


def _plot_disturbance(axes: np.ndarray, stats: DatasetStats, splits: list[SplitStats]) -> None:
    scale = 1000.0  # metres -> mm, radians -> mrad
    for i, ax in enumerate(axes.ravel()):
        values = [s.disturbance[:, i] * scale for s in splits if s.n]
        if len(stats.d_thr) == 6:
            lim = stats.range_factor * stats.d_thr[i] * scale
        else:
            lim = max(float(np.abs(v).max()) for v in values) if values else 1.0
        edges = np.linspace(-lim, lim, 31)
        for s in splits:
            if s.n:
                ax.hist(
                    s.disturbance[:, i] * scale, bins=edges, histtype="step", lw=1.5, label=s.split
                )
        for x in (-lim, lim):
            ax.axvline(x, color="grey", ls=":", lw=1)
        ax.set_title(f"disturbance {DOF_NAMES[i]} (range +-{lim:.0f} {DOF_UNITS[i]})")
        ax.set_xlabel(f"{DOF_NAMES[i]} ({DOF_UNITS[i]})")
        ax.set_ylabel("samples")
        ax.legend(loc="upper right", fontsize=7, framealpha=0.6)


def plot_stats(stats: DatasetStats, png: str | Path) -> Path:
    """PNG: the WODE histogram per split (top row), one panel per other label present (splits
    overlaid; rows of three), and the six disturbance histograms."""
    splits = list(stats.splits.values())
    names = list(dict.fromkeys(k for s in splits for k in s.labels))
    label_rows = -(-len(names) // 3)
    fig, axes = agg_figure(3 + label_rows, 3, (13, 10 + 3.3 * label_rows))
    _plot_wode(axes[0], splits)
    panels = axes[1 : 1 + label_rows].ravel()
    for ax in panels[len(names) :]:
        ax.set_visible(False)
    for ax, name in zip(panels, names, strict=False):
        _plot_label(ax, name, splits)
    _plot_disturbance(axes[1 + label_rows :], stats, splits)
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=80)
    return out
