"""The odometry summary's statistics, on made-up trial results (no SLAM, no files)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import spearmanr

from calq_datagen.odometry.settings import TrialResult, nan_to_none
from calq_datagen.odometry.summary import (
    BOOTSTRAP_MIN_N,
    CSV_COLUMNS,
    ate_limit_for,
    bootstrap_interval,
    by_dof,
    compare,
    csv_text,
    spearman,
    summarize,
    two_sigma_rule,
)


def _result(
    trial: int,
    wode: float,
    e_epi: float,
    ate: float,
    tracked: bool = True,
    disturbance: tuple[float, ...] = (0.0,) * 6,
):
    return TrialResult(
        trial=trial,
        disturbance=disturbance,
        wode=wode,
        delta=wode * 0.1,
        e_epi=e_epi,
        e_epi_matches=100.0,
        predicted_wode=float("nan"),
        tracked=tracked,
        tracked_fraction=1.0 if tracked else 0.4,
        first_lost=50 if tracked else 20,
        ate_rmse=ate,
        rpe=0.1,
        path_length=100.0,
        status="ok",
        slam_seconds=3.0,
    )


def test_summarize_spearman_and_rule():
    results = [_result(0, 0.0, 0.1, 0.2)]
    results += [
        _result(i, 0.1 * i, [0.5, 0.2, 0.9, 0.4, 0.3][i - 1], 0.2 + 0.3 * i) for i in range(1, 6)
    ]
    results.append(_result(6, 1.5, float("nan"), float("nan"), tracked=False))
    s = summarize(results)
    assert s["ate_limit_m"] == 1.0 and "1 % of the path length" in s["ate_limit_source"]
    assert s["spearman"]["wode"] == {
        "r": 1.0,
        "p": pytest.approx(0.0, abs=1e-6),
        "n": 6,
        "ci95": None,  # too few runs for a bootstrap interval
    }
    assert s["spearman"]["e_epi"]["n"] == 6 and s["spearman"]["e_epi"]["r"] < 0.7
    assert s["spearman_all_runs"]["wode"]["n"] == 7 and s["spearman_all_runs"]["wode"]["r"] == 1.0
    rule = s["rule"]  # valid when wode <= 2 * 0.13: trials 0, 1, 2; works: ATE < 1 m: 0, 1, 2
    assert rule["score"] == "wode" and rule["threshold"] == pytest.approx(0.26)
    assert (rule["tp"], rule["fp"], rule["tn"], rule["fn"]) == (3, 0, 4, 0)
    assert rule["accuracy"] == 1.0 and rule["precision"] == 1.0
    s2 = summarize(results, ate_limit_m=0.6, sigma=1.0, sigma_source="--sigma")
    assert s2["works"] == 2 and s2["rule"]["fp"] == 5 and s2["rule"]["sigma_source"] == "--sigma"
    json.dumps(s, allow_nan=False)


def test_summarize_relates_ate_to_each_dof():
    """ATE driven by |beta| alone: its per-DoF Spearman is 1, the others' are not."""
    rng = np.random.default_rng(3)
    d = rng.uniform(-1, 1, (12, 6)) * 0.003
    d[0] = 0.0
    ate = 0.05 + 2000.0 * np.abs(d[:, 4])
    results = [
        _result(i, float(np.abs(d[i]).sum()), 0.5, float(ate[i]), disturbance=tuple(d[i]))
        for i in range(12)
    ]
    by_dof = summarize(results)["spearman_by_dof"]
    assert list(by_dof) == ["x", "y", "z", "alpha", "beta", "gamma"]
    assert by_dof["beta"]["r"] == pytest.approx(1.0) and by_dof["beta"]["n"] == 12
    assert all(abs(by_dof[k]["r"]) < 0.9 for k in ("x", "y", "z", "alpha", "gamma"))
    # the runs with the largest |alpha| lost track: ranked worst, alpha leads the all-runs table
    lost = np.argsort(np.abs(d[:, 3]))[-4:]
    results = [replace(r, tracked=False) if r.trial in lost else r for r in results]
    s = summarize(results)
    assert s["spearman_by_dof"]["beta"]["n"] == 8
    every = s["spearman_by_dof_all_runs"]
    assert every["alpha"]["n"] == 12 and max(every, key=lambda k: every[k]["r"]) == "alpha"


def test_spearman_bootstrap_interval_and_comparison():
    """The interval holds r, is [1, 1] for a monotone relation, is reproducible, and the
    paired comparison says which metric ranks ATE better."""
    rng = np.random.default_rng(5)
    n = 60
    good = rng.uniform(0, 2, n)
    noise = rng.uniform(0, 2, n)
    ate = np.exp(good) + 0.5 * rng.normal(size=n)
    results = [_result(i, float(good[i]), float(noise[i]), float(ate[i]) + 10.0) for i in range(n)]
    s = summarize(results)
    w, e = s["spearman"]["wode"], s["spearman"]["e_epi"]
    assert w["ci95"][0] < w["r"] < w["ci95"][1] and w["ci95"][0] > 0.5
    assert e["ci95"][0] < 0.0 < e["ci95"][1]  # unrelated: the interval holds 0
    assert summarize(results)["spearman"] == s["spearman"]  # seeded
    ok = s["wode_vs_e_epi"]["successful_runs"]
    assert ok["r_difference"] == pytest.approx(w["r"] - e["r"]) and ok["n"] == n
    assert ok["ci95"][0] > 0.0  # WODE ranks the ATE better than e_epi, clearly
    monotone = [_result(i, float(i), 1.0, float(i) ** 2) for i in range(10)]
    assert summarize(monotone)["spearman"]["wode"]["ci95"] == [1.0, 1.0]
    assert summarize(monotone)["spearman"]["e_epi"]["r"] is None  # constant e_epi
    json.dumps(s, allow_nan=False)


def test_csv_rows_in_trial_order():
    results = [_result(0, 0.0, 0.1, 0.2), _result(1, 0.7, float("nan"), 0.4, tracked=False)]
    text = csv_text(results, ate_limit_m=1.0)
    rows = [r.split(",") for r in text.splitlines()]
    assert tuple(rows[0]) == CSV_COLUMNS
    col = {c: i for i, c in enumerate(rows[0])}
    assert rows[1][col["trial"]] == "0" and rows[2][col["trial"]] == "1"
    assert rows[1][col["tracked"]] == "1" and rows[2][col["tracked"]] == "0"
    assert rows[2][col["e_epi"]] == "" and rows[1][col["works"]] == "1"
    with_pred = [replace(results[0], predicted_wode=0.05)]
    assert csv_text(with_pred, 1.0).splitlines()[0].split(",")[3] == "predicted_wode"


def test_spearman_skips_undefined_rows_and_ranks_inf_worst():
    x = np.array([0.1, 0.2, np.nan, 0.4, 0.5, 0.6])
    y = np.array([1.0, 2.0, 3.0, np.inf, np.nan, 4.0])
    s = spearman(x, y)
    keep = np.array([True, True, False, True, False, True])
    ref = spearmanr(x[keep], np.where(np.isinf(y), 1e9, y)[keep])
    assert s["n"] == 4 and s["r"] == pytest.approx(ref.statistic) and s["ci95"] is None
    assert spearman(np.ones(5), np.arange(5.0)) == {"r": None, "p": None, "n": 5, "ci95": None}


def test_bootstrap_interval_needs_enough_rows_and_is_seeded():
    rng = np.random.default_rng(1)
    x = rng.normal(size=BOOTSTRAP_MIN_N - 1)
    assert bootstrap_interval(x, x) is None
    x, noise = rng.normal(size=40), rng.normal(size=40)
    y = x + 0.5 * noise
    ci = bootstrap_interval(x, y)
    assert ci is not None and ci[0] < spearmanr(x, y).statistic < ci[1]
    assert bootstrap_interval(x, y) == ci and bootstrap_interval(x, y, seed=1) != ci
    diff = bootstrap_interval(x, noise, y)  # r(x, y) - r(noise, y): clearly positive
    assert diff is not None and diff[0] > 0


def test_compare_is_the_difference_of_the_correlations():
    rng = np.random.default_rng(2)
    a, b = rng.uniform(size=30), rng.uniform(size=30)
    y = a + 0.3 * rng.uniform(size=30)
    c = compare(a, b, y)
    expected = spearmanr(a, y).statistic - spearmanr(b, y).statistic
    assert c["n"] == 30 and c["r_difference"] == pytest.approx(expected)
    assert compare(a[:2], b[:2], y[:2]) == {"r_difference": None, "n": 2, "ci95": None}


def test_by_dof_uses_the_disturbance_size():
    d = np.zeros((6, 6))
    d[:, 2] = [-0.5, 0.1, -0.2, 0.3, -0.4, 0.6]  # z's sign alternates; |z| orders y
    y = np.abs(d[:, 2]) * 10
    table = by_dof(d, y)
    assert list(table) == ["x", "y", "z", "alpha", "beta", "gamma"]
    assert table["z"]["r"] == pytest.approx(1.0) and table["x"]["r"] is None


def test_two_sigma_rule_counts():
    score = np.array([0.0, 0.1, 0.3, -0.05, 0.5])
    works = np.array([True, False, False, True, True])
    r = two_sigma_rule(score, works, 0.1, "--sigma")
    assert (r["tp"], r["fp"], r["tn"], r["fn"]) == (2, 1, 1, 1)
    assert r["threshold"] == pytest.approx(0.2) and r["accuracy"] == pytest.approx(0.6)
    assert r["precision"] == pytest.approx(2 / 3) and r["sigma_source"] == "--sigma"
    assert two_sigma_rule(score + 1.0, works, 0.1, None)["precision"] is None  # nothing valid


def test_ate_limit_from_the_path_or_the_option():
    results = [_result(0, 0.0, 0.1, 0.2)]
    assert ate_limit_for(results, None)[0] == pytest.approx(1.0)  # 1 % of 100 m
    assert ate_limit_for(results, 0.5) == (0.5, "--ate-limit")
    with pytest.raises(Exception, match="--ate-limit"):
        ate_limit_for(results, 0.0)


def test_nan_becomes_null_once():
    r = _result(0, 0.0, float("nan"), 0.2)
    d = r.to_dict()
    assert d["e_epi"] is None and d["predicted_wode"] is None and d["wode"] == 0.0
    assert nan_to_none({"a": math.nan, "b": 1.0, "c": "x"}) == {"a": None, "b": 1.0, "c": "x"}
    assert TrialResult.from_dict(json.loads(json.dumps(d))).to_dict() == d


def test_summary_and_csv_carry_the_harm_labels():
    """The harm labels join the Spearman tables when the results have them; an infinite depth
    error (no positive disparity left) ranks worst; results made before them leave them out."""
    n = 12
    results = [
        replace(
            _result(i, wode=float((7 * i) % n), e_epi=0.5, ate=0.1 + 0.05 * i),
            misalignment_px=0.1 * ((5 * i) % n),
            depth_error=0.01 * i,
        )
        for i in range(n)
    ]
    results[-1] = replace(results[-1], depth_error=math.inf)
    s = summarize(results)
    assert list(s["spearman"]) == ["wode", "e_epi", "misalignment_px", "depth_error"]
    assert (
        s["spearman"]["depth_error"]["r"] == pytest.approx(1.0)
        and s["spearman"]["depth_error"]["n"] == n
    )
    assert s["spearman"]["misalignment_px"]["r"] < 0.9
    assert s["spearman_all_runs"]["depth_error"]["r"] == pytest.approx(1.0)
    json.dumps(s, allow_nan=False)
    rows = [r.split(",") for r in csv_text(results, 1.0).splitlines()]
    col = {c: i for i, c in enumerate(rows[0])}
    assert rows[2][col["misalignment_px"]] == "0.5" and rows[3][col["depth_error"]] == "0.02"
    assert rows[-1][col["depth_error"]] == "inf"
    old = summarize([replace(r, misalignment_px=math.nan, depth_error=math.nan) for r in results])
    assert list(old["spearman"]) == ["wode", "e_epi"]


def test_trial_result_reads_records_without_harm_labels():
    r = replace(_result(3, 0.2, 0.5, 0.3), misalignment_px=0.4, depth_error=0.03)
    d = r.to_dict()
    assert d["misalignment_px"] == 0.4 and d["depth_error"] == 0.03
    assert TrialResult.from_dict(d).to_dict() == d
    old = {k: v for k, v in d.items() if k not in ("misalignment_px", "depth_error")}
    back = TrialResult.from_dict(old)
    assert math.isnan(back.misalignment_px) and math.isnan(back.depth_error)


def test_every_trial_failed_gives_no_correlation_and_a_writable_summary():
    """Issue 28: every run failed (no ATE; ranked worst, +inf): Spearman is undefined (None),
    not a NaN that summary.json cannot hold."""
    results = [_result(k, 0.1 * k, 0.2 * k, math.nan, tracked=False) for k in range(6)]
    summary = summarize(results)
    assert spearman(np.arange(6.0), np.full(6, np.inf))["r"] is None
    json.dumps(summary, allow_nan=False)  # as write_outputs does
