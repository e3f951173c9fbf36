"""Evaluation: error statistics and the 2-sigma rule (golden numbers), files, stored sigma."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from train_support import trained_run

from calq_check.verdict import paper_verdict
from calq_common.errors import ConfigError
from calq_train.checkpoint import load_checkpoint
from calq_train.evaluate import (
    EvalOptions,
    decision_metrics,
    evaluate,
    regression_metrics,
)

PRED = np.array([0.1, 0.4, 1.2, 2.0])
TRUTH = np.array([0.0, 0.5, 1.0, 1.6])


def test_regression_metrics_golden():
    m = regression_metrics(PRED, TRUTH)
    assert m["n"] == 4
    assert m["mse"] == pytest.approx(0.055)
    assert m["mae"] == pytest.approx(0.2)
    assert m["bias"] == pytest.approx(0.15)
    assert m["sigma"] == pytest.approx(math.sqrt(0.0325))
    assert m["spearman"] == pytest.approx(1.0)
    bins = m["by_bin"]
    assert [b["from"] for b in bins] == [0.0, 0.5, 1.0, 1.5]
    assert [b["n"] for b in bins] == [1, 1, 1, 1]
    assert bins[3]["mae"] == pytest.approx(0.4) and bins[1]["bias"] == pytest.approx(-0.1)


def test_spearman_is_rank_based():
    m = regression_metrics(np.array([0.1, 0.3, 0.2, 5.0]), np.array([0.0, 1.0, 2.0, 3.0]))
    assert m["spearman"] == pytest.approx(0.8)
    assert math.isnan(regression_metrics(np.ones(3), np.arange(3.0))["spearman"])


def test_decision_rule_golden():
    d = decision_metrics(PRED, TRUTH, sigma=0.3)
    assert d["threshold"] == pytest.approx(0.6)
    assert d["confusion_matrix"]["counts"] == [[2, 1], [0, 1]]  # rows works/fails
    assert d["accuracy"] == pytest.approx(0.75)
    assert d["precision"] == pytest.approx(1.0)
    assert d["recall"] == pytest.approx(2 / 3)
    strict = decision_metrics(PRED, TRUTH, sigma=0.3, works_below=0.25)
    assert strict["confusion_matrix"]["counts"] == [[1, 0], [1, 2]]
    assert paper_verdict(0.59, 0.3) == "valid" and paper_verdict(0.6, 0.3) == "recalibrate"


def test_evaluate_writes_files_and_stores_sigma(tmp_path_factory, tmp_path):
    run = trained_run(tmp_path_factory)
    ckpt_path = tmp_path / "best.pt"
    shutil.copy(run / "best.pt", ckpt_path)
    shards = run.parent / "shards"
    before = load_checkpoint(ckpt_path)

    on_cpu = EvalOptions(workers=0, device="cpu", store_sigma=True)
    r = evaluate(ckpt_path, shards, tmp_path / "eval", on_cpu)
    saved = json.loads(r.metrics_path.read_text())
    assert saved["n"] == 6 and saved["split"] == "test" and saved["scene"] == "new"
    assert saved["same_data_as_training"] is True
    assert {"mse", "mae", "sigma", "spearman", "by_bin", "decision", "labels"} <= set(saved)
    assert r.scatter_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    after = load_checkpoint(ckpt_path)
    assert after["sigma"] == {"wode": pytest.approx(saved["sigma"])}
    # The fit-time sigma of the same model on the same split is the same number.
    assert before["sigma"]["wode"] == pytest.approx(saved["sigma"], rel=1e-5)
    assert after["sigma_source"].startswith("eval: test")
    assert after["model"].keys() == before["model"].keys()

    seen_options = EvalOptions("seen", workers=0, device="cpu")
    seen = evaluate(ckpt_path, shards, tmp_path / "seen", seen_options)
    assert seen.metrics["n"] == 4 and seen.metrics["scene"] == "seen"
    assert seen.metrics["decision"]["sigma"] == pytest.approx(saved["sigma"])
    final = load_checkpoint(ckpt_path)
    assert final["sigma"] == after["sigma"]  # a seen evaluation does not move the rule
    assert set(final["sigma_by_split"]) == {"test"}  # only the test split is stored
    with pytest.raises(ConfigError, match="works_below"):
        evaluate(ckpt_path, shards, tmp_path / "x", EvalOptions(works_below=0))
