"""Deciding over k frames: windows, the sigma of a median of k frames (independent errors
shrink like 1.2533 sigma / sqrt(k), a shared bias does not), the running verdict and its stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calq_check.aggregate import (
    MEDIAN_EFFICIENCY,
    FrameSigmas,
    Rule,
    RunningVerdict,
    Sequences,
    StreamOptions,
    frames_table,
    independent_sigma,
    parse_sigma_frames,
    run_stream,
    windows,
)
from calq_common.errors import ConfigError

G, K = 2000, 25  # groups (drifts) of K frames


def _groups(rng: np.random.Generator, bias_sigma: float, noise_sigma: float):
    """Predictions (n, 1) of G groups of K frames: truth per group, plus a bias per group
    (shared by its frames), plus independent noise per frame."""
    truth = np.repeat(rng.uniform(0.0, 2.0, G), K)
    bias = np.repeat(rng.normal(0.0, bias_sigma, G), K)
    pred = truth + bias + rng.normal(0.0, noise_sigma, G * K)
    seq = Sequences(np.repeat(np.arange(G), K), np.tile(np.arange(K), G))
    return pred[:, None], truth[:, None], seq


def test_independent_sigma():
    assert abs(MEDIAN_EFFICIENCY - 1.2533) < 1e-4
    assert independent_sigma(0.2, 1) == 0.2  # one frame is its own median
    assert independent_sigma(0.2, 4) == pytest.approx(1.2533 * 0.2 / 2, rel=1e-4)
    with pytest.raises(ValueError):
        independent_sigma(0.2, 0)


def test_windows_are_consecutive_runs_per_group_in_position_order():
    # group 7: positions 0..4 in shuffled order; group 3: 0..1; split order mixes them
    ids = np.array([7, 3, 7, 7, 3, 7, 7])
    pos = np.array([2, 1, 0, 4, 0, 1, 3])
    seq = Sequences(ids, pos)
    np.testing.assert_array_equal(windows(seq, 2), [[2, 5], [0, 6], [4, 1]])
    np.testing.assert_array_equal(windows(seq, 5), [[2, 5, 0, 6, 3]])  # group 3 too short
    assert windows(seq, 1).shape == (7, 1)
    assert windows(seq, 6).shape == (0, 6)
    with pytest.raises(ConfigError, match="positive"):
        windows(seq, 0)


def test_median_of_independent_frames_shrinks_like_1_2533_over_sqrt_k():
    pred, truth, seq = _groups(np.random.default_rng(0), 0.0, 0.1)
    rows = frames_table(pred, truth, seq, [25, 1, 9, 9], ["wode"], {"wode": 1.0})
    assert [r["k"] for r in rows] == [1, 9, 25]
    assert [r["n"] for r in rows] == [G * K, G * 2, G]
    s1, s9, s25 = (r["sigma"] for r in rows)
    assert s1 == pytest.approx(0.1, rel=0.02)
    # the median of k normal errors: close to 1.2533 sigma / sqrt(k) (0.97 and 0.99 of it at
    # k = 9 and 25), far from the mean's sigma / sqrt(k) (0.80 of it) or no gain at all
    for r in rows[1:]:
        assert r["sigma"] == pytest.approx(MEDIAN_EFFICIENCY * s1 / math.sqrt(r["k"]), rel=0.06)
        assert r["sigma"] == pytest.approx(r["sigma_if_independent"], rel=0.06)
        assert r["sigma"] > 1.12 * s1 / math.sqrt(r["k"])
    assert s9 > s25


def test_a_bias_shared_by_the_frames_of_a_drift_does_not_shrink():
    pred, truth, seq = _groups(np.random.default_rng(1), 0.1, 0.1)
    rows = frames_table(pred, truth, seq, [1, 25], ["wode"], {"wode": 1.0})
    s1, s25 = rows[0]["sigma"], rows[1]["sigma"]
    assert s1 == pytest.approx(math.hypot(0.1, 0.1), rel=0.03)
    expected = math.hypot(0.1, MEDIAN_EFFICIENCY * 0.1 / math.sqrt(25))  # the bias stays
    assert s25 == pytest.approx(expected, rel=0.06)
    assert s25 > 0.095 and s25 > 2.5 * rows[1]["sigma_if_independent"]


def test_frames_table_rule_on_the_median_with_sigma_k():
    # group A (truth 0.5) and B (truth 2.0), three frames each, tolerance 1.0
    pred = np.array([[0.4], [0.6], [0.5], [2.1], [1.9], [2.3]])
    truth = np.array([[0.5]] * 3 + [[2.0]] * 3)
    seq = Sequences(np.array([0, 0, 0, 1, 1, 1]), np.array([0, 1, 2, 0, 1, 2]))
    (r,) = frames_table(pred, truth, seq, [3], ["wode"], {"wode": 1.0})
    assert (r["k"], r["n"], r["groups"]) == (3, 2, 2)
    assert r["sigma"] == pytest.approx(0.05)  # errors of the medians: 0.0 and 0.1
    wode = r["labels"]["wode"]
    assert wode["bias"] == pytest.approx(0.05) and wode["mae"] == pytest.approx(0.05)
    # A: 0.5 + 0.1 < 1 valid (truth valid); B: 2.1 - 0.1 > 1 recalibrate (truth too)
    assert wode["confusion_matrix"]["counts"] == [[1, 0], [0, 1]]
    assert r["decided_share"] == 1.0 and r["accuracy"] == 1.0 and r["uncertain"] == 0
    assert wode["sigma_if_independent"] == pytest.approx(
        MEDIAN_EFFICIENCY * float(np.std(pred - truth)) / math.sqrt(3)
    )
    with pytest.raises(
        ConfigError, match=r"no group of the split has 4 frames \(the longest has 3\)"
    ):
        frames_table(pred, truth, seq, [4], ["wode"], {"wode": 1.0})


def test_frame_sigmas_take_the_largest_stored_k_at_most_n():
    stored = parse_sigma_frames(
        {"wode": {"3": 0.15, 1: 0.2, 10: 0.12, 5: float("nan")}, "other": {1: 1.0}}, ("wode",)
    )
    assert stored == {"wode": {1: 0.2, 3: 0.15, 10: 0.12}}
    s = FrameSigmas({"wode": 0.3}, stored)
    assert [s.at("wode", n) for n in (1, 2, 5, 50)] == [
        (0.2, False),
        (0.2, False),
        (0.15, False),
        (0.12, False),
    ]
    assert "measured" in s.basis()
    bare = FrameSigmas({"wode": 0.3})
    assert bare.at("wode", 1) == (0.3, False)
    assert bare.at("wode", 4) == (pytest.approx(MEDIAN_EFFICIENCY * 0.3 / 2), True)
    assert "independent" in bare.basis()
    assert parse_sigma_frames(None, ("wode",)) == {}


def _items(values, consumed):
    for i, v in enumerate(values):
        consumed.append(i)
        yield f"f{i}", np.array([v])


VALUES = [0.2, 0.25, 0.1]  # with sigma_1 0.5 and tolerance 1: uncertain, uncertain, valid


def _running(rule: Rule | None = None) -> RunningVerdict:
    return RunningVerdict(["wode"], FrameSigmas({"wode": 0.5}), {"wode": 1.0}, rule or Rule())


def test_running_verdict_stops_at_the_first_decision_and_reads_no_further():
    consumed: list[int] = []
    steps = list(run_stream(_items(VALUES * 3, consumed), _running(), StreamOptions()))
    assert consumed == [0, 1, 2]
    assert [s.estimate.verdict for s in steps] == ["uncertain", "uncertain", "valid"]
    assert [s.decided for s in steps] == [False, False, True]
    last = steps[-1].estimate
    assert last.n == 3 and last.independent
    (j,) = last.judgements
    assert j.median == pytest.approx(0.2) and j.sigma == pytest.approx(
        MEDIAN_EFFICIENCY * 0.5 / 3**0.5
    )
    assert not steps[0].estimate.independent  # one frame assumes nothing


def test_running_verdict_continuous_all_and_max_frames():
    steps = list(run_stream(_items(VALUES * 2, []), _running(), StreamOptions(continuous=True)))
    assert [s.index for s in steps if s.decided] == [2, 5]
    assert [s.window_start for s in steps] == [0, 0, 0, 3, 3, 3]
    assert [s.estimate.n for s in steps] == [1, 2, 3, 1, 2, 3]
    every = list(run_stream(_items(VALUES * 2, []), _running(), StreamOptions(False)))
    assert len(every) == 6 and every[-1].estimate.n == 6
    consumed: list[int] = []
    two = list(run_stream(_items(VALUES, consumed), _running(), StreamOptions(max_frames=2)))
    assert len(two) == 2 and consumed == [0, 1] and not two[-1].decided
    with pytest.raises(ConfigError, match="max frames"):
        StreamOptions(max_frames=0)


def test_the_papers_rule_never_decides_early_and_keeps_one_frame_sigma():
    steps = list(run_stream(_items(VALUES, []), _running(Rule("paper")), StreamOptions()))
    assert len(steps) == 3 and not any(s.decided for s in steps)
    (j,) = steps[-1].estimate.judgements
    assert j.sigma == 0.5 and j.tolerance is None and steps[-1].estimate.verdict == "valid"


def test_rule_resolves_tolerances():
    r = Rule(tolerances={"wode": None, "depth_error": 0.01})
    assert r.resolve({"wode": 1.0, "depth_error": 0.02}) == {"wode": 1.0, "depth_error": 0.01}
