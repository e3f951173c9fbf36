"""Several labels (issue 15): multi-output training on normalised targets, per-label
checkpoints and evaluation, the verdict at the user's tolerance and its scores."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch
from train_support import THRESHOLDS, harm_values, trained_run, write_shards

from calq_check.check import Predictor
from calq_check.result import judge
from calq_check.text import format_check
from calq_check.verdict import (
    overall_verdict,
    rule_metrics,
    tolerance_rule_metrics,
    tolerance_verdict,
    verdict_line,
)
from calq_common.errors import ConfigError, ShardError
from calq_datagen.shards import DatasetInfo
from calq_datagen.synthetic.render import default_calibration
from calq_train.archs.base import ModelSpec
from calq_train.archs.calqnet import CalQNet
from calq_train.checkpoint import (
    labels_of,
    load_checkpoint,
    model_from_checkpoint,
    per_label,
    thresholds_of,
    tolerances_of,
    update_checkpoint,
)
from calq_train.config import load_config
from calq_train.data import ShardDataset
from calq_train.evaluate import EvalOptions, evaluate
from calq_train.fit import fit
from calq_train.targets import Targets

LABELS = ["wode", "misalignment_px", "depth_error"]
QUICK = {"batch_size": 4, "workers": 0, "eval_batch_size": 8, "labels": LABELS}


@pytest.fixture(scope="module")
def harm_root(tmp_path_factory):
    return write_shards(
        tmp_path_factory.mktemp("harm"), {"train": 8, "test": 4}, seed=2, harm_labels=True
    )


@pytest.fixture(scope="module")
def harm_run(harm_root, tmp_path_factory):
    config = load_config(None, {**QUICK, "epochs": 3, "label_weights": {"depth_error": 2.0}})
    out = tmp_path_factory.mktemp("harm_run") / "run"
    return fit(harm_root, out, config, log=lambda s: None)


# -- data and targets -----------------------------------------------------------------------


def test_dataset_reads_the_labels_and_thresholds(harm_root):
    ds = ShardDataset(harm_root, "train", labels=LABELS)
    y = ds.labels()
    assert y.shape == (8, 3) and ds.thresholds == THRESHOLDS
    shift = y[:, 0] * 2
    expected = np.array([list(harm_values(int(s)).values()) for s in shift])
    np.testing.assert_allclose(y[:, 1:], expected, rtol=1e-6)
    assert ds.__getitems__([2, 5])["target"].shape == (2, 3)


def test_missing_label_and_threshold_are_one_line(tmp_path, harm_root):
    plain = write_shards(tmp_path / "plain", {"train": 4})
    with pytest.raises(ShardError, match=r"shard-00000.h5: shard has no label 'depth_error'"):
        ShardDataset(plain, "train", labels=["wode", "depth_error"])
    v1 = {"calibration": default_calibration().to_json(), "delta_thr": 1.0}  # version-1 shards
    assert DatasetInfo.from_attrs(v1, (4, 8, 3), "x").thresholds_of(["wode"]) == {"wode": 1.0}
    v2 = DatasetInfo.from_attrs({**v1, "label_thresholds": '{"wode": 1.0}'}, (4, 8, 3), "x")
    with pytest.raises(ShardError, match="x: label_thresholds has no positive value for 'depth"):
        v2.thresholds_of(["depth_error"], "x")
    with pytest.raises(ShardError, match="x: label_thresholds is not valid JSON"):
        DatasetInfo.from_attrs({**v1, "label_thresholds": "{"}, (4, 8, 3), "x")
    with pytest.raises(ConfigError, match="labels: expected a non-empty list"):
        load_config(None, {"labels": ["wode", "e_epi"]})
    with pytest.raises(ConfigError, match=r"unknown key 'label_weights\.depth_error'"):
        load_config(None, {"label_weights": {"depth_error": 1.0}})


def test_weighted_mse_over_normalised_targets():
    t = Targets(scale=(1.0, 2.0), weights=(1.0, 3.0))
    y = t.normalise(torch.tensor([[1.0, 4.0], [0.0, 2.0]]))
    assert y.tolist() == [[1.0, 2.0], [0.0, 1.0]]
    pred = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    # per-label MSE 0.5 and 0.5 -> (0.5 + 3 * 0.5) / 4
    assert float(t.loss(pred, y)) == pytest.approx(0.5)
    t2 = Targets(scale=(1.0, 1.0), weights=(1.0, 3.0))
    p2 = torch.tensor([[0.0, 0.0]])
    assert float(t2.loss(p2, torch.tensor([[1.0, 2.0]]))) == pytest.approx((1 + 3 * 4) / 4)


def test_one_output_model_keeps_the_paper_weights():
    torch.manual_seed(3)
    one = CalQNet(ModelSpec((128, 128), 1))
    torch.manual_seed(3)
    three = CalQNet(ModelSpec((128, 128), 1, n_outputs=3))
    a, b = one.state_dict(), three.state_dict()
    assert [k for k in a if a[k].shape != b[k].shape] == ["head.5.weight", "head.5.bias"]
    x = torch.rand(2, 1, 128, 128) * 255
    assert one(x, x).shape == (2, 1) and three(x, x).shape == (2, 3)  # (B, n_outputs)


# -- training and checkpoints ---------------------------------------------------------------


def test_multi_label_training_learns_and_stores_per_label(harm_run):
    rows = list(csv.DictReader((harm_run.run_dir / "metrics.csv").open()))
    assert {f"test_sigma_{k}" for k in LABELS} <= set(rows[0]) and "test_sigma" not in rows[0]
    losses = [float(r["train_loss"]) for r in rows]
    assert losses[-1] < losses[0], losses
    ckpt = load_checkpoint(harm_run.run_dir / "last.pt")
    assert ckpt["labels"] == LABELS and ckpt["label_thresholds"] == THRESHOLDS
    assert set(ckpt["sigma"]) == set(LABELS) and ckpt["model_spec"]["n_outputs"] == 3
    assert ckpt["tolerances"] == {"wode": 1.0, "misalignment_px": 1.0, "depth_error": 0.02}
    assert ckpt["config"]["label_weights"] == {"depth_error": 2.0}
    assert ckpt["sigma"]["misalignment_px"] == pytest.approx(
        float(rows[-1]["test_sigma_misalignment_px"])
    )
    model = model_from_checkpoint(ckpt)
    assert model.spec.n_outputs == 3 and set(harm_run.best_sigma) == set(LABELS)


def test_old_wode_checkpoint_still_reads(tmp_path_factory, tmp_path):
    run = trained_run(tmp_path_factory)
    old = tmp_path / "old.pt"
    shutil.copy(run / "best.pt", old)
    ckpt = load_checkpoint(old)
    for key in ("labels", "label_thresholds", "tolerances"):
        ckpt.pop(key)
    ckpt["sigma"] = 0.25
    ckpt["model_spec"].pop("n_outputs")
    torch.save(ckpt, old)
    ckpt = load_checkpoint(old)
    assert labels_of(ckpt) == ("wode",) and thresholds_of(ckpt) == {"wode": 1.0}
    assert per_label(ckpt["sigma"], labels_of(ckpt)) == {"wode": 0.25}
    assert tolerances_of(ckpt, {"wode": 0.5}) == {"wode": 0.5}
    p = Predictor.load(old)
    assert p.sigmas == {"wode": 0.25} and p.sigma == 0.25 and p.model.spec.n_outputs == 1


# -- evaluation -----------------------------------------------------------------------------


def test_eval_reports_every_label(harm_run, harm_root, tmp_path):
    ckpt = tmp_path / "best.pt"
    shutil.copy(harm_run.run_dir / "best.pt", ckpt)
    tol = {"misalignment_px": 1.5}
    r = evaluate(
        ckpt, harm_root, tmp_path / "eval", EvalOptions(workers=0, device="cpu", tolerances=tol)
    )
    saved = json.loads(r.metrics_path.read_text())
    assert list(saved["labels"]) == LABELS
    for k in LABELS:
        m = saved["labels"][k]
        assert m["n"] == 4 and {"mse", "mae", "sigma", "spearman", "by_bin"} <= set(m)
    b = saved["labels"]["misalignment_px"]["by_bin"][0]
    assert b["to"] - b["from"] == pytest.approx(0.25 * THRESHOLDS["misalignment_px"])
    rule = saved["tolerance_rule"]
    assert rule["labels"]["misalignment_px"]["tolerance"] == 1.5
    assert rule["overall"]["positive"] == "positive = recalibrate" and rule["overall"]["n"] == 4
    assert "decision" in saved  # wode is among the labels: the paper's rule too
    rows = list(csv.DictReader(r.csv_path.open()))
    assert [x["label"] for x in rows if x["bin_from"] == "all"] == LABELS
    assert r.scatter_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    width = matplotlib.image.imread(r.scatter_path).shape[1]
    assert width >= 3 * 500  # three panels of 5 in at 120 dpi
    stored = load_checkpoint(ckpt)["sigma"]
    assert stored == {k: pytest.approx(saved["labels"][k]["sigma"]) for k in LABELS}


# -- the verdict ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("pred", "sigma", "verdict"),
    [
        (1.7, 0.3, "recalibrate"),  # 1.1 > 1.0
        (0.3, 0.3, "valid"),  # 0.9 < 1.0
        (1.0, 0.3, "uncertain"),
        (1.6, 0.3, "uncertain"),  # 1.0 is not above 1.0
        (0.4, 0.3, "uncertain"),  # 1.0 is not below 1.0
    ],
)
def test_tolerance_verdict(pred, sigma, verdict):
    assert tolerance_verdict(pred, sigma, 1.0) == verdict


def test_overall_verdict():
    assert overall_verdict(["valid", "recalibrate", "uncertain"]) == "recalibrate"
    assert overall_verdict(["valid", "uncertain"]) == "uncertain"
    assert overall_verdict(["valid", "valid"]) == "valid"


def test_verdict_line_names_the_quantity_and_unit():
    line = verdict_line("misalignment_px", 1.4, 0.3, 1.0, "recalibrate")
    assert line == "vertical misalignment 1.40 px +- 0.30 (1 sigma), tolerance 1.00 px: recalibrate"
    depth = verdict_line("depth_error", 0.031, 0.004, 0.02, "uncertain")
    assert depth == (
        "depth error 3.10 % +- 0.40 (1 sigma), tolerance 2.00 %: uncertain (look at more frames)"
    )


def test_check_output_per_label(harm_run):
    p = Predictor.load(harm_run.run_dir / "best.pt")
    p = type(p)(
        **{**p.__dict__, "sigmas": {"wode": 0.1, "misalignment_px": 0.3, "depth_error": 0.002}}
    )
    from calq_check.aggregate import Rule
    from calq_check.result import CheckResult

    values = np.array([[0.5, 1.4, 0.01], [0.6, 1.6, 0.012], [0.7, 1.5, 0.011]])
    judgements, overall = judge(p, values, Rule())
    assert [j.verdict for j in judgements] == ["valid", "uncertain", "valid"]
    assert overall == "uncertain"
    judgements, overall = judge(p, values, Rule(tolerances={"misalignment_px": 0.8}))
    assert judgements[1].verdict == overall == "recalibrate"
    result = CheckResult(
        frames=tuple((f"f{i}", tuple(v)) for i, v in enumerate(values)),
        labels=p.labels,
        judgements=judgements,
        verdict=overall,
    )
    text = format_check(result, as_json=False).splitlines()
    assert "vertical misalignment 1.50 px +- 0.30 (1 sigma), tolerance 0.80 px: recalibrate" in text
    assert any("prediction +- its error sigma" in t for t in text)
    assert text[-1] == "overall: recalibrate"


def test_rule_metrics_against_hand_counts():
    verdicts = np.array(["recalibrate", "recalibrate", "valid", "valid", "uncertain", "valid"])
    needed = np.array([True, False, True, False, True, False])
    m = rule_metrics(verdicts, needed)
    # decided 5: tp 1, fp 1, fn 1, tn 2
    assert m["confusion_matrix"]["counts"] == [[1, 1], [1, 2]]
    assert (m["n"], m["decided"], m["uncertain"]) == (6, 5, 1)
    assert m["decided_share"] == pytest.approx(5 / 6)
    assert m["accuracy"] == pytest.approx(3 / 5)
    assert m["precision"] == pytest.approx(1 / 2) and m["recall"] == pytest.approx(1 / 2)
    assert m["positive"] == "positive = recalibrate"


def test_tolerance_rule_metrics_overall():
    pred = np.array([[2.0, 0.01], [0.1, 0.05], [0.2, 0.001]])
    truth = np.array([[2.1, 0.01], [0.2, 0.04], [0.1, 0.03]])
    sigma = {"misalignment_px": 0.1, "depth_error": 0.001}
    tol = {"misalignment_px": 1.0, "depth_error": 0.02}
    m = tolerance_rule_metrics(["misalignment_px", "depth_error"], pred, truth, sigma, tol)
    assert m["labels"]["misalignment_px"]["confusion_matrix"]["counts"] == [[1, 0], [0, 2]]
    # depth_error: recalibrate (truth 0.04 > 0.02: tp), valid twice (truth 0.01: tn; 0.03: fn)
    assert m["labels"]["depth_error"]["confusion_matrix"]["counts"] == [[1, 1], [0, 1]]
    # overall verdicts recalibrate, recalibrate, valid; truth needed, needed, needed
    assert m["overall"]["confusion_matrix"]["counts"] == [[2, 1], [0, 0]]
    assert m["overall"]["recall"] == pytest.approx(2 / 3)


def test_sigma_none_means_no_decision(harm_run, tmp_path):
    ckpt = tmp_path / "x.pt"
    shutil.copy(harm_run.run_dir / "best.pt", ckpt)
    update_checkpoint(ckpt, sigma={"wode": 0.1})
    from calq_common.errors import CheckpointError

    with pytest.raises(CheckpointError, match="no decision sigma"):
        Predictor.load(ckpt)
