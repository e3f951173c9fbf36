"""``eval --window``: the decision over k frames of one drift on a tiny sequence split, its
metrics.json table, predictions.csv, the per-k sigmas stored in the checkpoint, one-line errors."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from test_cli_train import assert_one_line_error, run_cli
from train_support import trained_run, write_shards

from calq_train.checkpoint import load_checkpoint

GROUPS, FRAMES = 4, 5


@pytest.fixture(scope="module")
def seq_run(tmp_path_factory):
    """A 1-epoch run on shards with a sequence split of 4 groups of 5 frames (3 shards of 8,
    8 and 4 samples: groups cross shard boundaries)."""
    from calq_train.config import load_config
    from calq_train.fit import fit

    base = tmp_path_factory.mktemp("sequence")
    counts = {"train": 8, "test": 4, "sequence": GROUPS * FRAMES}
    root = write_shards(base / "shards", counts, seed=3, sequence_frames=FRAMES)
    config = load_config(None, {"epochs": 1, "batch_size": 4, "workers": 0})
    fit(root, base / "run", config, log=lambda s: None)
    return base / "run", root


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_eval_frames_table_predictions_and_stored_sigmas(capsys, seq_run, tmp_path):
    run, shards = seq_run
    ckpt = tmp_path / "best.pt"
    shutil.copy(run / "best.pt", ckpt)
    before = load_checkpoint(ckpt)
    out = tmp_path / "eval"
    code, text, err = run_cli(
        capsys, "eval", "--checkpoint", ckpt, "--shards", shards, "--split", "sequence",
        "--out", out, "--workers", 0, "--device", "cpu", "--window", 5, "--window", 1,
        "--window", 3, "--store-sigma",
    )  # fmt: skip
    assert code == 0, err
    stored = f"sigma stored in {ckpt}: the sequence split's sigma and the sigma of the median"
    assert stored in text and "k frames for k = 1, 3, 5 (wode " in text
    metrics = json.loads((out / "metrics.json").read_text())
    frames = metrics["frames"]
    assert [r["k"] for r in frames] == [1, 3, 5]
    assert [r["n"] for r in frames] == [GROUPS * FRAMES, GROUPS, GROUPS]
    assert all(r["groups"] == GROUPS for r in frames)
    assert frames[0]["sigma"] == pytest.approx(metrics["labels"]["wode"]["sigma"])
    for r in frames:
        assert set(r) >= {"sigma", "decided_share", "accuracy", "precision", "recall", "labels"}
        assert set(r["labels"]["wode"]) >= {"sigma", "bias", "sigma_if_independent", "tolerance"}
    assert "median of k frames of one drift" in text and "if independent" in text

    rows = _rows(out / "predictions.csv")
    assert list(rows[0]) == [
        "index", "frame_id", "true_wode", "pred_wode", "sequence_id", "sequence_pos",
    ]  # fmt: skip
    assert [int(r["index"]) for r in rows] == list(range(GROUPS * FRAMES))
    assert [int(r["sequence_id"]) for r in rows] == [i // FRAMES for i in range(20)]
    assert rows[7]["frame_id"] == "sequence/0007" and int(rows[7]["sequence_pos"]) == 2
    # the k = 5 row from the csv by hand: one window per group, the median's error
    pred = np.array([float(r["pred_wode"]) for r in rows]).reshape(GROUPS, FRAMES)
    true = np.array([float(r["true_wode"]) for r in rows]).reshape(GROUPS, FRAMES)
    assert np.all(true == true[:, :1])  # a group shares its drift
    err = np.median(pred, axis=1) - true[:, 0]
    assert frames[2]["sigma"] == pytest.approx(float(np.std(err)), rel=1e-5)

    after = load_checkpoint(ckpt)
    assert after["sigma_frames"] == {
        "wode": {r["k"]: pytest.approx(r["labels"]["wode"]["sigma"]) for r in frames}
    }
    assert after["sigma"] == before["sigma"]  # the decision sigma stays the test split's
    assert after["sigma_frames_source"].startswith("eval: sequence split")
    assert set(after["sigma_by_split"]) == {"sequence"}


def test_eval_writes_predictions_without_sequence_columns(capsys, seq_run, tmp_path):
    run, shards = seq_run
    code, _, err = run_cli(
        capsys, "eval", "--checkpoint", run / "best.pt", "--shards", shards, "--out",
        tmp_path / "e", "--workers", 0, "--device", "cpu",
    )  # fmt: skip
    assert code == 0, err
    rows = _rows(tmp_path / "e" / "predictions.csv")
    assert list(rows[0]) == ["index", "frame_id", "true_wode", "pred_wode"] and len(rows) == 4
    assert "frames" not in json.loads((tmp_path / "e" / "metrics.json").read_text())


def test_eval_json_is_metrics_json(capsys, seq_run, tmp_path):
    run, shards = seq_run
    code, text, err = run_cli(
        capsys, "eval", "--checkpoint", run / "best.pt", "--shards", shards, "--out", tmp_path,
        "--workers", 0, "--device", "cpu", "--json",
    )  # fmt: skip
    assert code == 0, err
    doc = json.loads(text)
    assert doc["split"] == "test" and doc == json.loads((tmp_path / "metrics.json").read_text())


def test_a_split_the_dataset_lacks_names_its_pipeline_key(capsys, tmp_path_factory, tmp_path):
    run = trained_run(tmp_path_factory)  # shards without a sequence split
    common = ["eval", "--checkpoint", run / "best.pt", "--shards", run.parent / "shards"]
    code, _, err = run_cli(
        capsys, *common, "--out", tmp_path, "--workers", 0, "--split", "sequence", "--window", 2
    )
    assert_one_line_error(code, err, "split 'sequence' has no samples", "sequence_split:")


def test_eval_frames_errors_are_one_line(capsys, seq_run, tmp_path):
    run, shards = seq_run
    common = ["eval", "--checkpoint", run / "best.pt", "--shards", shards, "--out", tmp_path]
    common += ["--workers", 0, "--device", "cpu"]
    code, _, err = run_cli(capsys, *common, "--window", 3)
    assert_one_line_error(code, err, "--window", "'test'", "no sequence_id")
    code, _, err = run_cli(capsys, *common, "--split", "sequence", "--window", 6)
    assert_one_line_error(code, err, "no group of the split has 6 frames (the longest has 5)")
    code, _, err = run_cli(capsys, *common, "--split", "sequence", "--window", 0)
    assert_one_line_error(code, err, "--window", "positive")
    code, _, err = run_cli(capsys, *common, "--split", "sequence", "--store-sigma")
    assert_one_line_error(code, err, "--store-sigma", "--window K")
    code, _, err = run_cli(capsys, *common, "--split", "train", "--store-sigma")
    assert_one_line_error(code, err, "--store-sigma", "'train'")
