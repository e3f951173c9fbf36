"""Label-balanced draws (geometry.balance): determinism, flatness against uniform draws, the
box, the bisection's accuracy, the WODE tables and a harm label of the drift rig. Pure: no
images."""

from __future__ import annotations

import numpy as np
import pytest

from calq_common.errors import ConfigError
from calq_datagen.geometry.balance import (
    RELATIVE_TOLERANCE,
    draw_balanced,
    drift_harm_label_function,
    label_balance,
    wode_label_function,
)
from calq_datagen.geometry.disturbance import sample_disturbance
from calq_datagen.geometry.drift_sample import drift_rig, plan_drift
from calq_datagen.geometry.harm import harm_labels
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.wode import wode_label
from calq_datagen.synthetic.render import default_calibration, scale_calibration

D_THR = np.full(6, 0.05)
F = 1.5
N = 2000


@pytest.fixture(scope="module")
def wode_balance():
    calib = default_calibration()
    return calib, label_balance(wode_label_function(calib, D_THR, F), D_THR, F, "wode")


@pytest.fixture(scope="module")
def draws(wode_balance):
    _, balance = wode_balance
    return [draw_balanced(np.random.default_rng([0, k]), balance) for k in range(N)]


def flatness(values: np.ndarray, high: float, bins: int = 10) -> float:
    """max / min bin count over [0, high] (a min of 0 counts as 1)."""
    counts, _ = np.histogram(values, bins=bins, range=(0.0, high))
    return counts.max() / max(1, counts.min())


def test_the_flat_range_ends_at_the_all_positive_corner(wode_balance):
    calib, balance = wode_balance
    np.testing.assert_allclose(balance.box, F * D_THR)
    assert balance.high == pytest.approx(wode_label(calib, F * D_THR, D_THR).wode, rel=1e-12)


def test_a_draw_is_deterministic_per_generator_seed(wode_balance):
    _, balance = wode_balance
    a = draw_balanced(np.random.default_rng([3, 17]), balance).disturbance
    b = draw_balanced(np.random.default_rng([3, 17]), balance).disturbance
    c = draw_balanced(np.random.default_rng([3, 18]), balance).disturbance
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_balanced_labels_are_much_flatter_than_uniform_ones(wode_balance, draws):
    _, balance = wode_balance
    balanced = np.array([d.label for d in draws])
    uniform = np.array(
        [
            balance.label_of(sample_disturbance(np.random.default_rng([0, k]), D_THR, F))
            for k in range(N)
        ]
    )
    flat_b, flat_u = flatness(balanced, balance.high), flatness(uniform, balance.high)
    assert flat_b < 1.5  # 2000 draws in 10 bins: 200 +- 14 each
    assert flat_u > 20 * flat_b  # uniform draws pile up in the middle, few near 0 or L_hi
    assert balanced.max() <= balance.high * (1 + 1e-9)


def test_every_draw_lies_in_the_box_and_reaches_its_target(wode_balance, draws):
    calib, balance = wode_balance
    d = np.array([x.disturbance for x in draws])
    assert np.all(np.abs(d) <= balance.box * (1 + 1e-12))
    err = np.array([abs(x.label - x.target) for x in draws])
    assert err.max() <= RELATIVE_TOLERANCE * balance.high * (1 + 1e-9)
    # the tables agree with the exact label the generator stores
    exact = np.array([wode_label(calib, x.disturbance, D_THR).wode for x in draws[:100]])
    np.testing.assert_allclose(exact, [x.target for x in draws[:100]], atol=1e-4)


def test_wode_tables_match_the_exact_label(wode_balance):
    calib, balance = wode_balance
    rng = np.random.default_rng(5)
    for _ in range(20):
        d = sample_disturbance(rng, D_THR, F)
        assert balance.label_of(d) == pytest.approx(wode_label(calib, d, D_THR).wode, abs=1e-4)
    assert balance.label_of(np.zeros(6)) == 0.0


def test_a_harm_label_of_the_drift_rig_balances_too():
    size = (348, 128)
    calib = scale_calibration(default_calibration(), size)
    dplan = plan_drift(calib, RectificationSpec(size, 0.0, "fast"), D_THR, F)
    label_of = drift_harm_label_function(
        "misalignment_px", calib, dplan.rectification, dplan.crop, dplan.disparities_px
    )
    balance = label_balance(label_of, D_THR, F, "misalignment_px")
    for k in range(20):
        x = draw_balanced(np.random.default_rng([1, k]), balance)
        rig = drift_rig(calib, dplan.rectification, x.disturbance)
        value = harm_labels(rig, dplan.crop, dplan.disparities_px).misalignment_px
        assert value == pytest.approx(x.target, abs=RELATIVE_TOLERANCE * balance.high * 1.01)


def test_an_unreachable_target_takes_the_best_corner():
    box = F * D_THR

    def positive_part(d):  # the all-positive corner 1, every other corner at most 5/6
        return float(np.mean(np.clip(d / box, 0.0, None)))

    balance = label_balance(positive_part, D_THR, F)
    missed = 0
    for k in range(40):
        x = draw_balanced(np.random.default_rng([0, k]), balance)
        if abs(x.label - x.target) <= balance.tolerance:
            continue
        missed += 1  # no direction of 16 reached the target: the best corner found
        assert np.all(np.abs(np.abs(x.disturbance) - box) < 1e-12)
        assert x.label == positive_part(x.disturbance) < x.target
    assert missed > 0


@pytest.mark.parametrize("value", [0.0, float("nan"), float("inf")])
def test_a_label_without_a_positive_top_is_a_one_line_error(value):
    with pytest.raises(ConfigError) as info:
        label_balance(lambda d: value, D_THR, F, "depth_error")
    message = str(info.value)
    assert "\n" not in message and "depth_error" in message and "sampling" in message
