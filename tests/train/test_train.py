"""Training: config validation, over-fitting a tiny set, checkpoints, exact resume, throughput."""

from __future__ import annotations

import csv

import pytest
import torch
from train_support import write_shards

from calq_common.errors import CheckpointError, ConfigError
from calq_train.archs.base import ModelSpec
from calq_train.archs.calqnet import CalQNet
from calq_train.checkpoint import load_checkpoint, model_from_checkpoint
from calq_train.config import AugmentConfig, TrainConfig, load_config
from calq_train.data import ShardDataset, compute_normalisation
from calq_train.distributed import Runtime
from calq_train.fit import fit
from calq_train.loader import LoaderSpec, make_loader
from calq_train.loop import StepWorkload, TrainStep, augment_images, benchmark_steps, train_epoch

QUICK = {"batch_size": 4, "workers": 0, "eval_batch_size": 8}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return write_shards(tmp_path_factory.mktemp("tiny"), {"train": 8, "test": 4}, seed=1)


# -- config ---------------------------------------------------------------------------------


def test_config_defaults_follow_the_method():
    c = TrainConfig()
    assert (c.lr, c.lr_step_epochs, c.lr_gamma, c.dropout) == (1e-4, 20, 0.5, 0.5)


def test_config_from_yaml_with_overrides(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("epochs: 3\ninput_size: 348x128\naugment: {noise_std: 0}\ngrayscale: true\n")
    c = load_config(path, {"epochs": 5, "lr": None, "batch_size": 2})
    assert (c.epochs, c.batch_size, c.input_size, c.grayscale) == (5, 2, (348, 128), True)
    assert c.augment == AugmentConfig(noise_std=0.0)
    assert TrainConfig.from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("epochs: 3\nepoch: 4\n", "unknown key 'epoch'"),
        ("augment: {blur: 1}\n", "unknown key 'augment.blur'"),
        ("lr: -1\n", "lr: expected a positive number, got -1"),
        ("batch_size: 2.5\n", "batch_size: expected an integer >= 1"),
        ("input_size: 64x64\n", "input_size 64x64 is too small for CalQNet"),
        ("input_size: big\n", "input_size: expected WxH"),
        ("device: tpu\n", "device: expected auto, cpu, cuda"),
        ("- 1\n", "expected a YAML mapping"),
    ],
)
def test_config_errors_name_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="training config not found"):
        load_config(tmp_path / "nope.yaml")


# -- learning -------------------------------------------------------------------------------


def test_overfits_a_tiny_fixed_dataset(tiny_root):
    """20 steps on 4 fixed pairs: the loss ends far below where it started."""
    ds = ShardDataset(tiny_root, "train", positions=[0, 1, 2, 3])
    norm = compute_normalisation(ds)
    torch.manual_seed(0)
    model = CalQNet(ModelSpec((128, 128), 1, dropout=0.0), norm.mean, norm.std)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    loader = make_loader(ds, LoaderSpec(batch_size=4, workers=0, shuffle=True))
    rt = Runtime(torch.device("cpu"), 0, 1, amp=False, pin_memory=False)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    step = TrainStep(model, optimizer, scaler, rt, channels_last=True)
    batches: list[int] = []
    losses = [
        train_epoch(step, loader, AugmentConfig(enabled=False), torch.Generator(), batches.append)[
            0
        ]
        for _ in range(20)
    ]
    assert batches == [1] * 20, "one progress report per batch"
    assert losses[0] > 0.3
    assert sum(losses[-5:]) / 5 < 0.25 * losses[0], losses


def test_augmentation_is_photometric_and_seeded():
    x = torch.rand(3, 1, 128, 128) * 255
    aug = AugmentConfig(brightness=10, contrast=0.3, noise_std=2)
    a = augment_images(x.clone(), aug, torch.Generator().manual_seed(1))
    b = augment_images(x.clone(), aug, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and not torch.equal(a, x)
    assert a.shape == x.shape and float(a.min()) >= 0 and float(a.max()) <= 255
    # Photometric only: each image stays an affine function of itself plus small noise.
    for i in range(3):
        xi, ai = x[i].flatten(), a[i].flatten()
        corr = torch.corrcoef(torch.stack([xi, ai]))[0, 1]
        assert corr > 0.98
    assert torch.equal(augment_images(x.clone(), AugmentConfig(enabled=False), None), x)


# -- fit, checkpoints, resume ---------------------------------------------------------------


def _weights(path):
    return load_checkpoint(path)["model"]


def test_fit_writes_metrics_and_checkpoints(tiny_root, tmp_path):
    config = load_config(None, {**QUICK, "epochs": 2})
    result = fit(tiny_root, tmp_path / "run", config, log=lambda s: None)
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert {"train_loss", "test_loss", "test_sigma"} <= set(rows[0])
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert last["epoch"] == 2 and best["epoch"] == result.best_epoch
    assert best["test_loss"] == pytest.approx(result.best_test_loss)
    assert last["parameters"] == result.parameters == 1_111_137
    assert last["data"]["manifest_sha256"] and last["data"]["output_size"] == [128, 128]
    assert last["data"]["alpha"] == 0.0 and last["data"]["method"] == "fast"
    assert len(last["normalisation"]["mean"]) == 1
    assert last["sigma"] == {"wode": pytest.approx(float(rows[-1]["test_sigma"]))}
    assert last["labels"] == ["wode"] and last["label_thresholds"] == {"wode": 1.0}
    assert not list((tmp_path / "run").glob("*.tmp-*"))
    model = model_from_checkpoint(best)
    assert model.spec == ModelSpec((128, 128), 1, 0.5)


def test_resume_equals_uninterrupted_run(tiny_root, tmp_path):
    config = load_config(None, {**QUICK, "epochs": 2})
    quiet = {"log": lambda s: None}
    fit(tiny_root, tmp_path / "a", config, **quiet)
    fit(tiny_root, tmp_path / "b", config.replace(epochs=1), **quiet)
    fit(tiny_root, tmp_path / "b", config, resume=True, **quiet)
    wa, wb = _weights(tmp_path / "a" / "last.pt"), _weights(tmp_path / "b" / "last.pt")
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ha = load_checkpoint(tmp_path / "a" / "last.pt")["history"]
    hb = load_checkpoint(tmp_path / "b" / "last.pt")["history"]
    for key in ("train_loss", "test_loss", "test_sigma"):
        assert [r[key] for r in ha] == [r[key] for r in hb]
    # ...and training did something: epoch-1 weights differ from epoch-2 weights.
    fit(tiny_root, tmp_path / "c", config.replace(epochs=1), **quiet)
    wc = _weights(tmp_path / "c" / "last.pt")
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_resume_refuses_changes(tiny_root, tmp_path):
    config = load_config(None, {**QUICK, "epochs": 1})
    quiet = {"log": lambda s: None}
    with pytest.raises(CheckpointError, match="nothing to resume"):
        fit(tiny_root, tmp_path / "r", config, resume=True, **quiet)
    fit(tiny_root, tmp_path / "r", config, **quiet)
    with pytest.raises(ConfigError, match="differs in lr"):
        fit(tiny_root, tmp_path / "r", config.replace(lr=1e-3, epochs=2), resume=True, **quiet)
    other = write_shards(tmp_path / "other", {"train": 8, "test": 4}, seed=2)
    with pytest.raises(CheckpointError, match="manifest hash differs"):
        fit(other, tmp_path / "r", config.replace(epochs=2), resume=True, **quiet)


def test_not_a_checkpoint(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(CheckpointError, match="not a CalQNet checkpoint"):
        load_checkpoint(junk)
    plain = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="no 'calq-train-checkpoint' marker"):
        load_checkpoint(plain)
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_benchmark_steps_measures_throughput():
    workload = StepWorkload((128, 128), batch_size=2, channels=1)
    rate = benchmark_steps(workload, steps=2, device="cpu", warmup=1)
    assert 0 < rate < 1e4
