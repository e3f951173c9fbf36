"""Figures of the odometry evaluation (method section 8).

- ``ate_vs_wode.png``: ATE RMSE against WODE; runs that lost track are marked on a band
  above the axis (their ATE is not comparable); the ATE limit as a dashed line.
- ``ate_vs_e_epi.png``: the same against ``e_epi`` (runs where SIFT matching failed, so
  ``e_epi`` is undefined, are counted in the title).
- ``ate_vs_predicted_wode.png``: against CalQNet's prediction, when there is one.
- ``success_by_wode.png``: the fraction of runs where odometry still works, per WODE bin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from calq_common.atomic import atomic_path

N_BINS = 6


def _save(fig, path: Path) -> Path:
    """Save a figure as PNG through a temporary name, then close it."""
    import matplotlib.pyplot as plt  # matplotlib is heavy: imported when plotting

    path = Path(path)
    try:
        with atomic_path(path, fsync=False) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path


def _scatter(ax, x: np.ndarray, results: Sequence, ate_limit_m: float, xlabel: str) -> None:
    ate = np.array([r.ate_rmse for r in results])
    tracked = np.array([r.tracked for r in results])
    ok = tracked & np.isfinite(ate) & np.isfinite(x)
    failed = ~tracked & np.isfinite(x)
    works = np.array([r.works(ate_limit_m) for r in results])
    top = max(float(np.nanmax(ate[ok])) if ok.any() else ate_limit_m, ate_limit_m) * 1.6
    ax.scatter(x[ok & works], ate[ok & works], c="tab:blue", s=22, label="tracked, ATE < limit")
    ax.scatter(
        x[ok & ~works], ate[ok & ~works], c="tab:orange", s=22, label="tracked, ATE >= limit"
    )
    ax.scatter(
        x[failed],
        np.full(failed.sum(), top),
        marker="x",
        c="tab:red",
        s=30,
        label=f"lost track ({int(failed.sum())})",
    )
    if results and results[0].trial == 0 and math.isfinite(x[0]) and ok[0]:
        ax.scatter(x[:1], ate[:1], facecolors="none", edgecolors="k", s=90, label="undisturbed")
    ax.axhline(ate_limit_m, ls="--", c="grey", lw=1, label=f"ATE limit {ate_limit_m:.2f} m")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("ATE RMSE after SE(3) alignment [m]")
    ax.set_ylim(0, top * 1.08)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")


def plot_ate(results: Sequence, ate_limit_m: float, metric: str, path: Path) -> Path:
    """ATE RMSE of each trial against ``metric`` (``wode``, ``e_epi``, ``predicted_wode``)."""
    import matplotlib  # matplotlib is heavy: imported when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {
        "wode": "WODE (normalised, 1 = every DoF at d_thr)",
        "e_epi": "e_epi: RMS row error of SIFT matches [px]",
        "predicted_wode": "CalQNet predicted WODE",
    }
    x = np.array([getattr(r, metric) for r in results], dtype=np.float64)
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    _scatter(ax, x, results, ate_limit_m, labels[metric])
    missing = int((~np.isfinite(x)).sum())
    title = f"Stereo ORB-SLAM3 ATE vs {metric} ({len(results)} trials"
    title += f", {missing} without {metric})" if missing else ")"
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_success(results: Sequence, ate_limit_m: float, path: Path, n_bins: int = N_BINS) -> Path:
    """Fraction of trials where odometry still works, per WODE bin (counts on the bars)."""
    import matplotlib  # matplotlib is heavy: imported when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wode = np.array([r.wode for r in results])
    works = np.array([r.works(ate_limit_m) for r in results])
    hi = float(wode.max()) if len(wode) and wode.max() > 0 else 1.0
    edges = np.linspace(0.0, hi * (1 + 1e-9), n_bins + 1)
    which = np.clip(np.digitize(wode, edges) - 1, 0, n_bins - 1)
    rate = np.full(n_bins, np.nan)
    counts = np.bincount(which, minlength=n_bins)
    for b in range(n_bins):
        if counts[b]:
            rate[b] = works[which == b].mean()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    centres = 0.5 * (edges[:-1] + edges[1:])
    ax.bar(centres, np.nan_to_num(rate), width=np.diff(edges) * 0.9, color="tab:green")
    for c, r, n in zip(centres, rate, counts, strict=True):
        ax.text(c, (0 if np.isnan(r) else r) + 0.02, f"n={n}", ha="center", fontsize=8)
    ax.set_xlabel("WODE (normalised)")
    ax.set_ylabel("fraction of runs where odometry works")
    ax.set_ylim(0, 1.1)
    ax.set_title(f"Tracked to the end with ATE < {ate_limit_m:.2f} m, per WODE bin", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def plot_trials(results: Sequence, ate_limit_m: float, out: Path) -> tuple[Path, ...]:
    """All figures of a run into ``out``; returns their paths."""
    out = Path(out)
    paths = [
        plot_ate(results, ate_limit_m, "wode", out / "ate_vs_wode.png"),
        plot_ate(results, ate_limit_m, "e_epi", out / "ate_vs_e_epi.png"),
    ]
    if any(math.isfinite(r.predicted_wode) for r in results):
        paths.append(
            plot_ate(results, ate_limit_m, "predicted_wode", out / "ate_vs_predicted_wode.png")
        )
    paths.append(plot_success(results, ate_limit_m, out / "success_by_wode.png"))
    return tuple(paths)
