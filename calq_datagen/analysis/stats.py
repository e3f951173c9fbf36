"""Looking at a dataset: statistics, histograms, ``verify`` and ``inspect``.

Works on a dataset folder (``OUT`` with ``manifest.json``) or a single shard file. Only labels
are read for statistics (images are not touched), so it is cheap on large datasets. Plots use
matplotlib's Agg canvas directly (no display, no global backend switch).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_path
from calq_common.errors import ShardError
from calq_datagen.geometry.disturbance import DOF_NAMES
from calq_datagen.shards import (
    MANIFEST_NAME,
    SPLITS,
    ShardReader,
    check_shard,
    read_manifest,
    sha256_file,
    shard_paths,
)

PERCENTILES = (5, 25, 50, 75, 95)
HIST_BIN = 0.1  # WODE histogram bin width
_BAR = 40  # characters of the longest text-histogram bar
_DOF_UNITS = ("mm", "mm", "mm", "mrad", "mrad", "mrad")

LABEL_NAMES = (
    "wode",
    "misalignment_px",
    "depth_error",
    "e_epi",
    "misalignment_px_exact",
    "depth_error_exact",
)
"""The per-sample label datasets a shard may hold, in report order (wode first)."""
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


def declared_labels(attrs: Mapping[str, Any]) -> list[str]:
    """The ``labels`` attribute of a shard (schema 2: a JSON list or a list; absent: [])."""
    value = attrs.get("labels", [])
    if isinstance(value, str):
        value = json.loads(value) if value.strip().startswith("[") else [value]
    return [str(v) for v in value]


@dataclass(frozen=True)
class SplitStats:
    """Statistics of one split.

    Attributes:
        n: samples.
        image_shape: ``(H, W, C)``.
        wode: (n,) float64 labels.
        disturbance: (n, 6) float64, metres and radians.
        e_epi: (n,) float64 pixels when stored, else None.
    """

    split: str
    n: int
    image_shape: tuple[int, int, int]
    wode: np.ndarray
    disturbance: np.ndarray
    e_epi: np.ndarray | None = None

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
            if self.e_epi is not None:
                finite = self.e_epi[np.isfinite(self.e_epi)]
                d["e_epi"] = {
                    "median": float(np.median(finite)) if finite.size else None,
                    "nan_share": float(1.0 - finite.size / self.n),
                }
        return d


@dataclass(frozen=True)
class DatasetStats:
    """Statistics of a dataset folder or shard, per split (splits without samples left out)."""

    path: Path
    splits: dict[str, SplitStats]
    d_thr: tuple[float, ...] = ()
    range_factor: float = 1.5

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "d_thr": list(self.d_thr),
            "range_factor": self.range_factor,
            "total": sum(s.n for s in self.splits.values()),
            "splits": {k: s.summary() for k, s in self.splits.items()},
        }


def dataset_stats(path: str | Path) -> DatasetStats:
    """Read every shard's labels under ``path`` (a dataset folder or one shard file)."""
    p = Path(path)
    paths = shard_paths(p)
    if not paths:
        raise ShardError(f"{p}: no shards found")
    parts: dict[str, dict[str, list[np.ndarray]]] = {}
    shapes: dict[str, tuple[int, int, int]] = {}
    d_thr: tuple[float, ...] = ()
    rf = 1.5
    for sp in paths:
        with ShardReader(sp) as r:
            split = r.split or sp.parent.name
            labels = r.labels()
            acc = parts.setdefault(split, {"wode": [], "disturbance": [], "e_epi": []})
            acc["wode"].append(labels["wode"].astype(np.float64))
            acc["disturbance"].append(labels["disturbance"])
            if "e_epi" in labels:
                acc["e_epi"].append(labels["e_epi"])
            shapes.setdefault(split, r.image_shape)
            d_thr = tuple(r.attrs.get("d_thr", d_thr))
            rf = float(r.attrs.get("range_factor", rf))
    order = [s for s in SPLITS if s in parts] + sorted(set(parts) - set(SPLITS))
    splits = {}
    for s in order:
        acc = parts[s]
        wode = np.concatenate(acc["wode"])
        dist = np.concatenate(acc["disturbance"]).reshape(-1, 6)
        e_epi = np.concatenate(acc["e_epi"]) if acc["e_epi"] else None
        splits[s] = SplitStats(s, int(wode.size), shapes[s], wode, dist, e_epi)
    return DatasetStats(p, splits, d_thr, rf)


def text_histogram(values: np.ndarray, bin_width: float = HIST_BIN, width: int = _BAR) -> str:
    """A terminal histogram of ``values`` (bins of ``bin_width`` from 0), one line per bin."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "  (no values)"
    top = max(bin_width, float(np.ceil(v.max() / bin_width + 1e-9)) * bin_width)
    edges = np.arange(0.0, top + bin_width / 2, bin_width)
    counts, _ = np.histogram(np.clip(v, 0, None), bins=edges)
    peak = max(1, int(counts.max()))
    lines = []
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        bar = "#" * round(width * c / peak)
        lines.append(f"  {lo:4.1f}-{hi:4.1f} {c:7d} {bar}")
    return "\n".join(lines)


def format_stats(stats: DatasetStats) -> str:
    """The human-readable report of ``calq-datagen stats``."""
    out = [f"{stats.path}: {sum(s.n for s in stats.splits.values())} samples"]
    for name, s in stats.splits.items():
        H, W, C = s.image_shape
        out.append(f"[{name}] {s.n} samples, images {W}x{H}x{C}")
        if not s.n:
            continue
        m = s.summary()["wode"]
        pct = " ".join(f"p{p} {m[f'p{p}']:.3f}" for p in PERCENTILES)
        out.append(
            f"  wode min {m['min']:.3f} {pct} mean {m['mean']:.3f} max {m['max']:.3f}; "
            f"above 1.0: {100 * m['share_above_1']:.1f} %"
        )
        out.append(text_histogram(s.wode))
        if s.e_epi is not None:
            e = s.summary()["e_epi"]
            med = "n/a" if e["median"] is None else f"{e['median']:.2f} px"
            out.append(f"  e_epi median {med}, NaN (too few matches) {100 * e['nan_share']:.1f} %")
    return "\n".join(out)


def agg_figure(nrows: int, ncols: int, size: tuple[float, float]) -> tuple[Any, np.ndarray]:
    """A matplotlib figure on its own Agg canvas (no display, no global backend switch) and
    its (nrows, ncols) array of axes; ``size`` (width, height) in inches."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def plot_stats(stats: DatasetStats, png: str | Path) -> Path:
    """PNG: the WODE histogram per split (top row) and the six disturbance histograms."""
    splits = list(stats.splits.values())
    fig, axes = agg_figure(3, 3, (13, 10))
    top = axes[0]
    wmax = max([float(s.wode.max()) for s in splits if s.n] + [1.0])
    bins = np.arange(0.0, wmax + HIST_BIN, HIST_BIN / 2)
    for ax in top:
        ax.set_visible(False)
    for ax, s in zip(top, splits[:3], strict=False):
        ax.set_visible(True)
        ax.hist(s.wode, bins=bins, color="tab:blue")
        ax.axvline(1.0, color="tab:red", ls="--", lw=1, label="wode = 1 (d_thr)")
        ax.set_title(f"WODE, {s.split} (n = {s.n})")
        ax.set_xlabel("wode (delta / delta_thr)")
        ax.set_ylabel("samples")
        ax.legend(loc="upper right", fontsize=8)
    scale = 1000.0  # metres -> mm, radians -> mrad
    for i, ax in enumerate(axes[1:].ravel()):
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
        ax.set_title(f"disturbance {DOF_NAMES[i]} (range +-{lim:.0f} {_DOF_UNITS[i]})")
        ax.set_xlabel(f"{DOF_NAMES[i]} ({_DOF_UNITS[i]})")
        ax.set_ylabel("samples")
        ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=80)
    return out


# -- verify ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify_dataset`: ``bad`` maps a shard path to its problems."""

    path: Path
    checked: int
    bad: dict[str, list[str]] = field(default_factory=dict)
    checksums: bool = True

    @property
    def ok(self) -> bool:
        return not self.bad


def verify_dataset(path: str | Path) -> VerifyResult:
    """Check schema and checksums of every shard.

    For a folder with a manifest: every listed shard exists, conforms to the schema, has the
    listed count and SHA-256 and was made by the manifest's config; no unlisted shard lies in
    the split folders. For one shard file or a folder without a manifest: the schema only.
    """
    p = Path(path)
    if not p.exists():
        raise ShardError(f"{p}: no such dataset folder or shard")
    bad: dict[str, list[str]] = {}
    if p.is_dir() and (p / MANIFEST_NAME).is_file():
        manifest = read_manifest(p)
        listed = set()
        for e in manifest["shards"]:
            sp = p / e["path"]
            listed.add(sp.resolve())
            problems = _verify_listed(sp, e, manifest["config_hash"])
            if problems:
                bad[e["path"]] = problems
        for sp in shard_paths_on_disk(p):
            if sp.resolve() not in listed:
                bad[str(sp.relative_to(p))] = ["not listed in the manifest"]
        total = sum(int(e["count"]) for e in manifest["shards"])
        if manifest["totals"].get("all", total) != total:
            bad[MANIFEST_NAME] = [f"totals.all {manifest['totals'].get('all')} != {total}"]
        return VerifyResult(p, len(manifest["shards"]), bad, True)
    paths = shard_paths(p)
    if not paths:
        raise ShardError(f"{p}: no shards found")
    for sp in paths:
        problems = check_shard(sp)
        if problems:
            bad[str(sp)] = problems
    return VerifyResult(p, len(paths), bad, False)


def shard_paths_on_disk(root: Path) -> list[Path]:
    """Shard files in ``root/<split>/`` whatever the manifest says."""
    return [f for s in SPLITS if (root / s).is_dir() for f in sorted((root / s).glob("shard-*.h5"))]


def _verify_listed(path: Path, entry: dict[str, Any], config_hash: str) -> list[str]:
    if not path.is_file():
        return ["missing"]
    problems = []
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        problems.append(
            f"checksum {digest[:12]} differs from the manifest's {entry['sha256'][:12]}"
        )
    schema = check_shard(path)
    problems += [s.split(": ", 1)[-1] for s in schema]
    if not schema:
        with ShardReader(path) as r:
            if len(r) != int(entry["count"]):
                problems.append(f"{len(r)} samples, the manifest lists {entry['count']}")
            pipeline = r.attrs.get("pipeline", "")
            if hashlib.sha256(pipeline.encode("utf-8")).hexdigest() != config_hash:
                problems.append("made by another config than the manifest's")
            if r.split != entry["split"]:
                problems.append(f"split {r.split!r}, the manifest lists {entry['split']!r}")
    return problems


# -- inspect --------------------------------------------------------------------------------


def locate_sample(path: str | Path, index: int, split: str | None = None) -> tuple[Path, int]:
    """Shard and position of the ``index``-th sample (dataset order: train, test, seen)."""
    if index < 0:
        raise ShardError(f"--index {index}: expected a sample index >= 0")
    seen = 0
    paths = shard_paths(path, split)
    for sp in paths:
        with ShardReader(sp) as r:
            n = len(r)
        if index < seen + n:
            return sp, index - seen
        seen += n
    where = f" in split {split}" if split else ""
    raise ShardError(f"--index {index}: {path} has only {seen} samples{where}")


def inspect_sample(
    path: str | Path, index: int, out_png: str | Path, split: str | None = None, lines: int = 12
) -> dict[str, Any]:
    """PNG of sample ``index``: left and right side by side with horizontal guide lines.

    Returns the sample's labels (frame, sample_index, wode, delta, disturbance, crop).
    """
    shard, i = locate_sample(path, index, split)
    with ShardReader(shard) as r:
        left, right = r.pair(i)
        labels = r.labels()
    info = {
        "shard": str(shard),
        "position": i,
        "frame": str(labels["frame"][i]),
        "sample_index": int(labels["sample_index"][i]),
        "wode": float(labels["wode"][i]),
        "delta": float(labels["delta"][i]),
        "disturbance": labels["disturbance"][i].tolist(),
        "crop": labels["crop"][i].tolist(),
    }
    H, W, C = left.shape
    pair = np.concatenate([left, np.full((H, max(2, W // 100), C), 255, np.uint8), right], axis=1)
    fig, axes = agg_figure(1, 1, (min(16.0, 2 + pair.shape[1] / 100), 1.6 + pair.shape[0] / 100))
    ax = axes[0, 0]
    ax.imshow(pair[:, :, 0] if C == 1 else pair, cmap="gray" if C == 1 else None, vmin=0, vmax=255)
    for y in np.linspace(0, H - 1, lines + 2)[1:-1]:
        ax.axhline(y, color="lime", lw=0.6, alpha=0.8)
    d = info["disturbance"]
    dtext = ", ".join(
        f"{n} {1000 * v:+.1f} {u}" for n, v, u in zip(DOF_NAMES, d, _DOF_UNITS, strict=True)
    )
    ax.set_title(
        f"{info['frame']} (sample {info['sample_index']}): WODE {info['wode']:.3f}\n{dtext}",
        fontsize=9,
    )
    ax.set_axis_off()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=100)
    return info
