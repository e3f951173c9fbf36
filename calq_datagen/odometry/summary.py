"""The summary of a run's trials (method section 8): pure functions of the results.

Spearman rank correlations of ATE RMSE with WODE, ``e_epi``, the harm labels
``misalignment_px`` and ``depth_error`` and the predicted WODE (with bootstrap intervals), the
paired WODE-against-``e_epi`` comparison, the per-DoF tables, the 2 sigma rule, and
``trials.csv``. Nothing here runs SLAM or touches files.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from calq_common.errors import ConfigError
from calq_datagen.geometry.disturbance import DOF_NAMES
from calq_datagen.geometry.harm import HARM_LABELS
from calq_datagen.odometry.settings import TrialResult

DEFAULT_ATE_LIMIT_FRACTION = 0.01
PAPER_SIGMA_KITTI = 0.130
"""Standard deviation of CalQNet's WODE error on new KITTI scenes reported by the paper."""
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_MIN_N = 8  # below this, most resamples are degenerate: no interval


def _rank_corr(*arrays: np.ndarray, axis: int = -1) -> np.ndarray:
    """Spearman's r of each array with the last one along ``axis`` (vectorised for the
    bootstrap); with three arrays, the difference r(a, c) - r(b, c). NaN where undefined."""
    from scipy.stats import rankdata  # scipy.stats costs 0.6 s to import: not at CLI start-up

    ranks = [rankdata(a, axis=axis) for a in arrays]
    ranks = [r - r.mean(axis=axis, keepdims=True) for r in ranks]
    target = ranks[-1]

    def corr(r: np.ndarray) -> np.ndarray:
        den = np.sqrt((r * r).sum(axis=axis) * (target * target).sum(axis=axis))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, (r * target).sum(axis=axis) / den, np.nan)

    values = [corr(r) for r in ranks[:-1]]
    return values[0] if len(values) == 1 else values[0] - values[1]


def bootstrap_interval(*arrays: np.ndarray, seed: int = 0) -> list[float] | None:
    """95 % percentile bootstrap interval (``scipy.stats.bootstrap``, the rows resampled as
    pairs) of Spearman's r of the first array with the last, or, given three arrays, of the
    difference ``r(a, c) - r(b, c)``; None below ``BOOTSTRAP_MIN_N`` rows. Resamples on which r
    is undefined (a constant column) are left out. Seeded, so a summary is reproducible."""
    if len(arrays[0]) < BOOTSTRAP_MIN_N:
        return None
    from scipy.stats import DegenerateDataWarning, bootstrap  # heavy: see _rank_corr

    with warnings.catch_warnings():
        # scipy's own interval is NaN when some resamples are degenerate; the percentiles
        # below leave those out instead
        warnings.simplefilter("ignore", DegenerateDataWarning)
        res = bootstrap(
            arrays,
            _rank_corr,
            paired=True,
            vectorized=True,
            n_resamples=BOOTSTRAP_RESAMPLES,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    dist = res.bootstrap_distribution
    dist = dist[np.isfinite(dist)]
    if dist.size < BOOTSTRAP_RESAMPLES // 2:
        return None
    lo, hi = np.percentile(dist, [2.5, 97.5])
    return [float(lo), float(hi)]


def spearman(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Spearman's r, its p-value (``scipy.stats.spearmanr``), n and a 95 % bootstrap interval
    of r over the rows where both (N,) arrays are defined (``y`` may hold +inf: a failed run
    ranked worst; so may ``x``: a depth error with no positive disparity left)."""
    keep = ~np.isnan(x) & ~np.isnan(y)
    n = int(keep.sum())
    constant = np.unique(x[keep]).size < 2 or np.unique(y[keep]).size < 2  # every run failed too
    if n < 3 or constant:
        return {"r": None, "p": None, "n": n, "ci95": None}
    from scipy.stats import spearmanr  # heavy: see _rank_corr

    res = spearmanr(x[keep], y[keep])
    ci = bootstrap_interval(x[keep], y[keep])
    return {"r": float(res.statistic), "p": float(res.pvalue), "n": n, "ci95": ci}


def compare(a: np.ndarray, b: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """How much better ``a`` ranks ``y`` than ``b`` does (all (N,)): r(a, y) - r(b, y) over
    the rows where all three are defined, with its paired 95 % bootstrap interval (0 outside
    it: a real difference at that level)."""
    keep = np.isfinite(a) & np.isfinite(b) & ~np.isnan(y)
    n = int(keep.sum())
    if n < 3:
        return {"r_difference": None, "n": n, "ci95": None}
    diff = float(_rank_corr(a[keep], b[keep], y[keep]))
    ci = bootstrap_interval(a[keep], b[keep], y[keep])
    return {"r_difference": None if math.isnan(diff) else diff, "n": n, "ci95": ci}


def by_dof(disturbances: np.ndarray, y: np.ndarray) -> dict[str, dict[str, Any]]:
    """:func:`spearman` of ``y`` (N,) with each degree of freedom's disturbance size
    ``|d_i|`` (``disturbances`` (N, 6), metres / radians), keyed by DoF name."""
    size = np.abs(np.asarray(disturbances, dtype=np.float64).reshape(-1, 6))
    return {name: spearman(size[:, i], y) for i, name in enumerate(DOF_NAMES)}


def ate_limit_for(results: Sequence[TrialResult], ate_limit_m: float | None) -> tuple[float, str]:
    """The ATE limit (m) of "odometry still works" and where it comes from."""
    if ate_limit_m is not None:
        if not ate_limit_m > 0:
            raise ConfigError(
                f"--ate-limit: expected a positive number of metres, got {ate_limit_m}"
            )
        return float(ate_limit_m), "--ate-limit"
    length = results[0].path_length
    return DEFAULT_ATE_LIMIT_FRACTION * length, f"1 % of the path length ({length:.1f} m)"


def two_sigma_rule(
    score: np.ndarray, works: np.ndarray, sigma: float, sigma_source: str | None
) -> dict[str, Any]:
    """ "Calibration still valid" (``|score| <= 2 sigma``) against "odometry still works"
    (``works``, (N,) bool): the confusion counts, accuracy and precision (of "valid")."""
    valid = np.abs(score) <= 2.0 * sigma
    tp = int(np.sum(valid & works))
    fp = int(np.sum(valid & ~works))
    tn = int(np.sum(~valid & ~works))
    fn = int(np.sum(~valid & works))
    n = len(score)
    return {
        "sigma": float(sigma),
        "sigma_source": sigma_source,
        "threshold": 2.0 * float(sigma),
        "accuracy": (tp + tn) / n if n else None,
        "precision": tp / (tp + fp) if tp + fp else None,
        "tp": tp,
        "fp": fp,
        "tn": tn,
        "fn": fn,
    }


def summarize(
    results: Sequence[TrialResult],
    ate_limit_m: float | None = None,
    sigma: float | None = None,
    sigma_source: str | None = None,
) -> dict[str, Any]:
    """Spearman correlations and the 2 sigma rule over the trials (method section 8).

    - ``spearman``: rank correlation (r, p, n) of ATE RMSE with WODE, ``e_epi``, the harm
      labels ``misalignment_px`` and ``depth_error`` and (when present) the predicted WODE,
      over the successful runs (tracked to the end, finite ATE); ``spearman_all_runs`` ranks
      the failed runs above every ATE; each has a 95 % bootstrap interval of r (``ci95``);
      ``wode_vs_e_epi`` is r(WODE) - r(e_epi) on the same runs, with its paired bootstrap
      interval; ``spearman_by_dof`` relates ATE to each degree of freedom's disturbance size
      ``|d_i|`` (successful runs), which shows the DoF the odometry is most sensitive to, for
      choosing a per-DoF ``d_thr`` (``spearman_by_dof_all_runs``: the same with a failed run
      ranked worst, which shows the DoF that breaks tracking).
    - ``rule``: "calibration still valid" when the score (the predicted WODE with a checkpoint,
      else the true WODE) is within ``2 sigma`` of zero, against "odometry still works"
      (tracked to the end with ATE RMSE under the limit); accuracy and precision (of "valid").
    """
    ate_limit, limit_source = ate_limit_for(results, ate_limit_m)
    ate = np.array([r.ate_rmse for r in results])
    tracked = np.array([r.tracked for r in results])
    ok = tracked & np.isfinite(ate)
    ate_all = np.where(ok, ate, np.inf)
    metrics = {
        "wode": np.array([r.wode for r in results]),
        "e_epi": np.array([r.e_epi for r in results]),
    }
    for name in HARM_LABELS:  # absent only from results made without them
        values = np.array([getattr(r, name) for r in results])
        if not np.isnan(values).all():
            metrics[name] = values
    predicted = np.array([r.predicted_wode for r in results])
    has_pred = bool(np.isfinite(predicted).any())
    if has_pred:
        metrics["predicted_wode"] = predicted
    # which degree of freedom the odometry is sensitive to: the diagnostic for choosing a
    # per-DoF d_thr (the threshold of each DoF is where odometry stops working)
    disturbances = np.array([r.disturbance for r in results], dtype=np.float64).reshape(-1, 6)
    works = np.array([r.works(ate_limit) for r in results])
    if sigma is None:
        sigma, sigma_source = PAPER_SIGMA_KITTI, "the paper's KITTI new-scene value (method §8)"
    score_name = "predicted_wode" if has_pred else "wode"
    return {
        "trials": len(results),
        "tracked_to_end": int(tracked.sum()),
        "works": int(works.sum()),
        "ate_limit_m": ate_limit,
        "ate_limit_source": limit_source,
        "path_length_m": results[0].path_length,
        "undisturbed": results[0].to_dict(),
        "spearman": {name: spearman(v[ok], ate[ok]) for name, v in metrics.items()},
        "spearman_all_runs": {name: spearman(v, ate_all) for name, v in metrics.items()},
        "spearman_by_dof": by_dof(disturbances[ok], ate[ok]),
        "spearman_by_dof_all_runs": by_dof(disturbances, ate_all),
        "wode_vs_e_epi": {
            "successful_runs": compare(metrics["wode"][ok], metrics["e_epi"][ok], ate[ok]),
            "all_runs": compare(metrics["wode"], metrics["e_epi"], ate_all),
        },
        "rule": {
            "score": score_name,
            **two_sigma_rule(metrics[score_name], works, sigma, sigma_source),
        },
    }


CSV_COLUMNS = (
    "trial",
    "wode",
    "e_epi",
    "misalignment_px",
    "depth_error",
    "tracked",
    "tracked_fraction",
    "ate_rmse",
    "rpe",
    "path_length",
    "works",
    "e_epi_matches",
    "delta",
    "first_lost",
    "x",
    "y",
    "z",
    "alpha",
    "beta",
    "gamma",
    "status",
    "slam_seconds",
)


def _cell(v: Any) -> Any:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


def csv_text(results: Sequence[TrialResult], ate_limit_m: float) -> str:
    """``trials.csv``: one row per trial in trial order (undisturbed first); NaN as empty."""
    with_pred = any(math.isfinite(r.predicted_wode) for r in results)
    cols = list(CSV_COLUMNS)
    if with_pred:
        cols.insert(3, "predicted_wode")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in results:
        row = {**asdict(r), "tracked": int(r.tracked), "works": int(r.works(ate_limit_m))}
        row.update(zip(("x", "y", "z", "alpha", "beta", "gamma"), r.disturbance, strict=True))
        w.writerow([_cell(row[c]) for c in cols])
    return buf.getvalue()
