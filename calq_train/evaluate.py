"""Evaluating a CalQNet checkpoint on a split: error statistics, the decision rule, a scatter.

Method section 8. ``sigma`` is the standard deviation of the prediction error
``pred - truth`` (population, ddof 0). Decision rule: the calibration is "valid" when the
predicted WODE is below ``2 sigma``, else "recalibrate". Ground truth: the application "still
works" when the true WODE is at most ``works_below`` (1 by default: every degree of freedom at
its threshold). "Valid" is the positive class: precision is the share of "valid" verdicts
whose rig still works, recall the share of working rigs called "valid".

The decision sigma is the one measured on the ``test`` split (new scenes) of the training data:
``fit`` stores it in the checkpoint (``sigma``); an evaluation stores its own only when asked
(``store_sigma``), and only for that very split; evaluations apply the stored one otherwise.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.errors import CalqError, ConfigError
from calq_common.progress import Progress
from calq_datagen.shards.reader import verify_splits
from calq_train.checkpoint import load_checkpoint, model_from_checkpoint, update_checkpoint
from calq_train.data import LoaderSpec, ShardDataset, make_loader
from calq_train.distributed import resolve_device
from calq_train.loop import predict

VALID, RECALIBRATE = "valid", "recalibrate"
DEFAULT_WORKS_BELOW = 1.0
DEFAULT_BIN_WIDTH = 0.25
SCENES = {"test": "new", "seen": "seen", "train": "training samples of seen"}


def verdict(pred_wode: float, sigma: float) -> str:
    """``"valid"`` when ``pred_wode < 2 sigma``, else ``"recalibrate"``."""
    return VALID if pred_wode < 2.0 * sigma else RECALIBRATE


def regression_metrics(
    pred: np.ndarray, truth: np.ndarray, bin_width: float = DEFAULT_BIN_WIDTH
) -> dict[str, Any]:
    """n, mse, mae, bias, sigma, Spearman rho of ``pred`` (n,) against ``truth`` (n,), and
    the same per bin of true WODE (``[k w, (k + 1) w)``)."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    err = pred - truth
    n = int(err.size)
    rho = math.nan
    if n >= 2 and np.ptp(pred) > 0 and np.ptp(truth) > 0:
        rho = float(stats.spearmanr(pred, truth).statistic)
    out: dict[str, Any] = {
        "n": n,
        "mse": float(np.mean(err**2)) if n else math.nan,
        "mae": float(np.mean(np.abs(err))) if n else math.nan,
        "bias": float(np.mean(err)) if n else math.nan,
        "sigma": float(np.std(err)) if n else math.nan,
        "spearman": rho,
    }
    bins = []
    if n:
        k = np.floor(truth / bin_width).astype(np.int64)
        for b in np.unique(k):
            e = err[k == b]
            bins.append(
                {
                    "wode_from": float(b * bin_width),
                    "wode_to": float((b + 1) * bin_width),
                    "n": int(e.size),
                    "mae": float(np.mean(np.abs(e))),
                    "rmse": float(np.sqrt(np.mean(e**2))),
                    "bias": float(np.mean(e)),
                    "sigma": float(np.std(e)),
                }
            )
    out["by_wode_bin"] = bins
    return out


def decision_metrics(
    pred: np.ndarray, truth: np.ndarray, sigma: float, works_below: float = DEFAULT_WORKS_BELOW
) -> dict[str, Any]:
    """Accuracy, precision, recall and confusion matrix of the 2-sigma rule.

    The confusion matrix rows are the truth (works, fails), columns the verdict (valid,
    recalibrate).
    """
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    valid = pred < 2.0 * sigma
    works = truth <= works_below
    tp = int(np.sum(valid & works))
    fp = int(np.sum(valid & ~works))
    fn = int(np.sum(~valid & works))
    tn = int(np.sum(~valid & ~works))
    n = tp + fp + fn + tn

    def ratio(a: int, b: int) -> float:
        return a / b if b else math.nan

    return {
        "sigma": float(sigma),
        "threshold": 2.0 * float(sigma),
        "works_below": float(works_below),
        "accuracy": ratio(tp + tn, n),
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
        "confusion_matrix": {
            "rows": ["works", "fails"],
            "columns": [VALID, RECALIBRATE],
            "counts": [[tp, fn], [fp, tn]],
        },
    }


def plot_scatter(
    pred: np.ndarray, truth: np.ndarray, sigma: float, path: str | Path, title: str
) -> None:
    """Predicted against true WODE with the identity line and its ±2 sigma band, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    hi = float(max(np.max(truth, initial=1.0), np.max(pred, initial=1.0))) * 1.05
    fig, ax = plt.subplots(figsize=(5.5, 5.0), dpi=120)
    xs = np.array([0.0, hi])
    ax.fill_between(
        xs,
        xs - 2 * sigma,
        xs + 2 * sigma,
        color="tab:blue",
        alpha=0.15,
        label=f"±2σ (σ = {sigma:.3f})",
    )
    ax.plot(xs, xs, color="k", lw=1, label="identity")
    ax.scatter(truth, pred, s=6, alpha=0.6, color="tab:red", label=f"samples (n = {len(pred)})")
    ax.set_xlim(0, hi)
    ax.set_ylim(min(0.0, float(np.min(pred, initial=0.0))), hi)
    ax.set_xlabel("true WODE")
    ax.set_ylabel("predicted WODE")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    try:
        with atomic_path(p, fsync=False) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)


def _json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Mapping):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


def write_json(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON (NaN as null) atomically."""
    atomic_write_text(path, json.dumps(_json_safe(data), indent=2) + "\n")


@dataclass(frozen=True)
class EvalResult:
    """An evaluation: its metrics (as written to ``metrics.json``) and the files written."""

    metrics: dict[str, Any]
    metrics_path: Path
    scatter_path: Path

    @property
    def sigma(self) -> float:
        return float(self.metrics["sigma"])


@dataclass(frozen=True)
class EvalOptions:
    """How :func:`evaluate` runs: the split (``test``, ``seen`` or ``train``), the true WODE up
    to which the rig still works, pairs per batch, loader workers, the device (``auto``, ``cpu``,
    ``cuda``), whether to store its sigma in the checkpoint (only for the test split of the
    data the checkpoint was trained on), and whether to check the shards against the manifest
    first."""

    split: str = "test"
    works_below: float = DEFAULT_WORKS_BELOW
    batch_size: int = 64
    workers: int = 2
    device: str = "auto"
    store_sigma: bool = False
    verify: bool = True


def evaluate(
    checkpoint: str | Path,
    shards: str | Path,
    out: str | Path,
    options: EvalOptions = EvalOptions(),
    progress: Progress | None = None,
) -> EvalResult:
    """Predict every sample of ``options.split``, write ``out/metrics.json`` and
    ``out/scatter.png``; ``progress`` gets 1 per batch.

    With ``options.store_sigma`` the measured sigma becomes the checkpoint's decision sigma
    (written back atomically, with its checksum file); refused unless the data is the
    ``test`` split of the checkpoint's training data.
    """
    split, works_below = options.split, options.works_below
    if not (math.isfinite(works_below) and works_below > 0):
        raise ConfigError(f"works_below: expected a positive number, got {works_below}")
    ckpt = load_checkpoint(checkpoint)
    model = model_from_checkpoint(ckpt, checkpoint)
    spec = model.spec
    if options.verify:
        verify_splits(shards, (split,))
    dataset = ShardDataset(shards, split, spec.input_size, spec.in_channels)
    _check_store_sigma(options, dataset.index.manifest_sha256, ckpt, checkpoint)
    dev = resolve_device(options.device)
    model = model.to(dev)
    channels_last = bool(ckpt["config"].get("channels_last", True))
    loader = make_loader(dataset, LoaderSpec(options.batch_size, options.workers))
    _, pred, truth = predict(
        model, loader, dev, amp=False, channels_last=channels_last, progress=progress
    )
    dataset.close()
    metrics = regression_metrics(pred, truth)
    stored = ckpt.get("sigma")
    if split == "test" or stored is None or not math.isfinite(float(stored)):
        decision_sigma, source = metrics["sigma"], f"this evaluation ({split})"
    else:
        decision_sigma, source = float(stored), str(ckpt.get("sigma_source", "checkpoint"))
    metrics["decision"] = decision_metrics(pred, truth, decision_sigma, works_below)
    metrics["decision"]["sigma_source"] = source
    metrics.update(
        {
            "split": split,
            "scene": SCENES[split],
            "checkpoint": str(checkpoint),
            "checkpoint_epoch": int(ckpt["epoch"]),
            "shards": str(shards),
            "same_data_as_training": dataset.index.manifest_sha256
            == ckpt["data"].get("manifest_sha256"),
            "input_size": list(spec.input_size),
        }
    )
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalqError(f"{out_dir}: cannot create the output folder ({exc.strerror})") from None
    metrics_path, scatter_path = out_dir / "metrics.json", out_dir / "scatter.png"
    write_json(metrics_path, metrics)
    title = (
        f"CalQNet on {SCENES[split]} scenes ({split}): "
        f"σ = {metrics['sigma']:.3f}, ρ = {metrics['spearman']:.3f}"
    )
    plot_scatter(pred, truth, metrics["sigma"], scatter_path, title)
    if options.store_sigma:
        by_split = {**dict(ckpt.get("sigma_by_split") or {}), split: metrics["sigma"]}
        values: dict[str, Any] = {"sigma_by_split": by_split, "sigma": metrics["sigma"]}
        update_checkpoint(checkpoint, sigma_source=f"eval: test split of {shards}", **values)
    return EvalResult(metrics, metrics_path, scatter_path)


def _check_store_sigma(
    options: EvalOptions, manifest_sha256: str, ckpt: dict[str, Any], checkpoint: str | Path
) -> None:
    """Refuse ``store_sigma`` unless the data is the test split of the training data."""
    if not options.store_sigma:
        return
    if options.split != "test":
        raise ConfigError(
            f"--store-sigma: the decision sigma comes from the test split, not {options.split!r}"
        )
    if manifest_sha256 != ckpt["data"].get("manifest_sha256"):
        raise ConfigError(
            f"--store-sigma: {checkpoint} was not trained on these shards; its sigma is kept "
            "(sigma is measured on the training data's own test split)"
        )
