"""The printed table and the figure of the leak audit (:mod:`.audit` computes them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calq_common.atomic import atomic_path
from calq_datagen.analysis.audit import NUISANCES, AuditReport, RankCorrelation
from calq_datagen.analysis.stats import agg_figure

_NAME = 24  # width of the nuisance column


def _num(v: float) -> str:
    return f"{v:.4g}" if np.isfinite(v) else "nan"


def _r(c: RankCorrelation | None) -> str:
    return "n/a" if c is None else f"{c.r:+.2f}"


def format_audit(report: AuditReport) -> str:
    """The human-readable report of ``calq-datagen audit``: first a one-line verdict per label
    (its trigger first), then one row per nuisance (range and Spearman r with each label) and
    one row per label (spread, nuisance-only sigma, the better model)."""
    data = report.data
    where = f"split {data.split}" if data.split else "all splits"
    labels = list(report.labels)
    out = [f"audit {data.path}: {data.n} samples ({where}), geometry {data.geometry}"]
    out += [f"{k}: {a.verdict}" for k, a in report.labels.items()]
    out.append("")
    widths = [max(8, len(k) + 3) for k in labels]
    head = f"{'nuisance':<{_NAME}} {'unit':>5} {'min':>10} {'median':>10} {'max':>10}"
    out.append(head + "".join(f"{'r ' + k:>{w}}" for k, w in zip(labels, widths, strict=True)))
    for s in report.nuisances:
        row = (
            f"{s.name:<{_NAME}} {s.unit:>5} {_num(s.minimum):>10} {_num(s.median):>10} "
            f"{_num(s.maximum):>10}"
        )
        rs = (f"{_r(s.spearman[k]):>{w}}" for k, w in zip(labels, widths, strict=True))
        out.append(row + "".join(rs))
    out.append("")
    out.append(
        f"{'label':<{_NAME}} {'n':>5} {'spread':>10} {'sigma':>10} {'model':>10}"
        f" {'ridge':>10} {'knn':>10}"
    )
    for k, a in report.labels.items():
        f = a.fit
        out.append(
            f"{k:<{_NAME}} {f.n:>5} {_num(f.spread):>10} {_num(f.sigma):>10} {f.best:>10}"
            f" {_num(f.ridge_sigma):>10} {_num(f.knn_sigma):>10}"
        )
    return "\n".join(out)


def plot_audit(report: AuditReport, png: str | Path) -> Path:
    """PNG: one scatter panel per nuisance against the first label, its r in the title."""
    data = report.data
    label = next(iter(report.labels), None)
    ncols = 4
    nrows = -(-len(NUISANCES) // ncols)
    fig, axes = agg_figure(nrows, ncols, (4.0 * ncols, 3.2 * nrows))
    for ax in axes.ravel()[len(NUISANCES) :]:
        ax.set_visible(False)
    for ax, s in zip(axes.ravel(), report.nuisances, strict=False):
        ax.set_xlabel(f"{s.name} ({s.unit})")
        if label is None:
            ax.hist(data.nuisances[s.name], bins=30, color="tab:blue")
            ax.set_title(s.name, fontsize=9)
            continue
        ax.scatter(data.nuisances[s.name], data.labels[label], s=4, alpha=0.5, color="tab:blue")
        ax.set_ylabel(label)
        ax.set_title(f"{s.name}: r {_r(s.spearman[label])}", fontsize=9)
    title = f"{data.path} ({data.n} samples, geometry {data.geometry})"
    if label is not None:
        title += f": {label}: {report.labels[label].verdict}"
    fig.suptitle(title, fontsize=9)
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    return out
