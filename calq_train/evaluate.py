"""Evaluating a CalQNet checkpoint on a split: error statistics, the decision rule, a scatter.

Method section 8, per label of the checkpoint (``wode``, ``misalignment_px``,
``depth_error``). ``sigma`` is the standard deviation of the prediction error ``pred - truth``
(population, ddof 0), in label units. ``metrics.json`` holds every label under ``labels``
(n, mse, mae, bias, sigma, Spearman, the error per bin of the true label, bins of a quarter of
the label's threshold) and, at the top level, the first label's, as before; ``metrics.csv``
the same as rows (``bin`` ``all`` first); ``scatter.png`` one panel per label;
``predictions.csv`` every sample's truth and prediction (:mod:`calq_train.predictions`).

Two rules. The tolerance rule (:mod:`calq_check.verdict`, positive = recalibrate) against the
truth "the true label exceeds the tolerance", per label and overall. The paper's rule (WODE
only): "valid" when the predicted WODE is below ``2 sigma``; ground truth "still works" when
the true WODE is at most ``works_below`` (1 by default); positive = valid there, as in the
paper: precision is the share of "valid" verdicts whose rig still works.

The decision sigma is the one measured on the ``test`` split (new scenes) of the training data:
``fit`` stores it in the checkpoint (``sigma``, per label); an evaluation stores its own only
when asked (``store_sigma``), and only for that very split; evaluations apply the stored one
otherwise.

Over k frames (``frames``, a split with ``sequence_id``: the ``sequence`` split, frames sharing
one true drift): ``metrics.json`` ``frames`` holds one row per k of
:func:`calq_check.aggregate.frames_table` (windows, the sigma of the median's error, the
tolerance rule on the median with that sigma). ``store_sigma`` on the sequence split of the
training data keeps those sigmas in the checkpoint as ``sigma_frames`` ``{label: {k: sigma}}``
(the running aggregation of ``check --pairs`` and ``monitor`` uses them); the decision sigma
stays the test split's.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from calq_check.aggregate import frames_table
from calq_check.verdict import (
    QUANTITIES,
    RECALIBRATE,
    VALID,
    Quantity,
    ratio,
    tolerance_rule_metrics,
)
from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.errors import CalqError, ConfigError
from calq_common.progress import Progress
from calq_datagen.shards.verify import verify_splits
from calq_train.checkpoint import (
    datasets_of,
    labels_of,
    load_checkpoint,
    model_from_checkpoint,
    per_label,
    thresholds_of,
    tolerances_of,
    update_checkpoint,
)
from calq_train.data import ShardDataset, split_index
from calq_train.distributed import resolve_device
from calq_train.loader import LoaderSpec, make_loader
from calq_train.loop import predict
from calq_train.predictions import SplitColumns, read_split_columns, write_predictions

DEFAULT_WORKS_BELOW = 1.0
DEFAULT_BIN_WIDTH = 0.25  # of the label's threshold
SCENES = {
    "test": "new",
    "seen": "seen",
    "train": "training samples of seen",
    "drift": "new, truly drifted",
    "sequence": "new, truly drifted",
}
CSV_COLUMNS = ("label", "bin_from", "bin_to", "n", "mse", "mae", "bias", "sigma", "spearman")


def regression_metrics(
    pred: np.ndarray, truth: np.ndarray, bin_width: float = DEFAULT_BIN_WIDTH
) -> dict[str, Any]:
    """n, mse, mae, bias, sigma, Spearman rho of ``pred`` (n,) against ``truth`` (n,), and
    the same per bin of the true label (``[k w, (k + 1) w)``, ``by_bin``)."""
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
                    "from": float(b * bin_width),
                    "to": float((b + 1) * bin_width),
                    "n": int(e.size),
                    "mae": float(np.mean(np.abs(e))),
                    "rmse": float(np.sqrt(np.mean(e**2))),
                    "bias": float(np.mean(e)),
                    "sigma": float(np.std(e)),
                }
            )
    out["by_bin"] = bins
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

    return {
        "positive": f"positive = {VALID} (the paper's convention)",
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


@dataclass(frozen=True)
class ScatterPanel:
    """One panel of :func:`plot_scatter`: the label, predictions and truth (n,) in label
    units, and the label's sigma."""

    label: str
    pred: np.ndarray
    truth: np.ndarray
    sigma: float


def plot_scatter(panels: Sequence[ScatterPanel], path: str | Path, title: str) -> None:
    """Predicted against true label, one panel per label, with the identity line and its
    ±2 sigma band, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.0 * len(panels), 5.0), dpi=120, squeeze=False
    )
    for ax, panel in zip(axes[0], panels, strict=True):
        _panel(ax, panel)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    try:
        with atomic_path(p, fsync=False) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)


def _panel(ax: Any, panel: ScatterPanel) -> None:
    q = QUANTITIES.get(panel.label, Quantity(panel.label, ""))
    pred, truth, sigma = panel.pred * q.factor, panel.truth * q.factor, panel.sigma * q.factor
    hi = float(max(np.max(truth, initial=0.0), np.max(pred, initial=0.0))) * 1.05 or 1.0
    xs = np.array([0.0, hi])
    ax.fill_between(
        xs,
        xs - 2 * sigma,
        xs + 2 * sigma,
        color="tab:blue",
        alpha=0.15,
        label=f"±2σ (σ = {sigma:.3g})",
    )
    ax.plot(xs, xs, color="k", lw=1, label="identity")
    ax.scatter(truth, pred, s=6, alpha=0.6, color="tab:red", label=f"samples (n = {len(pred)})")
    ax.set_xlim(0, hi)
    ax.set_ylim(min(0.0, float(np.min(pred, initial=0.0))), hi)
    unit = f" [{q.unit}]" if q.unit else ""
    ax.set_xlabel(f"true {q.name}{unit}")
    ax.set_ylabel(f"predicted {q.name}{unit}")
    ax.legend(loc="upper left", fontsize=8)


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


def write_csv(path: str | Path, by_label: Mapping[str, Mapping[str, Any]]) -> None:
    """Per label one ``all`` row, then one row per bin of the true label (:data:`CSV_COLUMNS`;
    no Spearman per bin)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for label, m in by_label.items():
        writer.writerow({"label": label, "bin_from": "all", "bin_to": "all", **_csv_values(m)})
        for b in m["by_bin"]:
            row = {"mse": b["rmse"] ** 2, **{k: b[k] for k in ("n", "mae", "bias", "sigma")}}
            writer.writerow({"label": label, "bin_from": b["from"], "bin_to": b["to"], **row})
    atomic_write_text(path, buf.getvalue(), fsync=False)


def _csv_values(m: Mapping[str, Any]) -> dict[str, Any]:
    return {k: m[k] for k in ("n", "mse", "mae", "bias", "sigma", "spearman")}


@dataclass(frozen=True)
class EvalResult:
    """An evaluation: its metrics (as written to ``metrics.json``) and the files written."""

    metrics: dict[str, Any]
    metrics_path: Path
    scatter_path: Path
    csv_path: Path
    predictions_path: Path

    @property
    def sigma(self) -> float:
        """The first label's sigma (WODE's for a paper checkpoint)."""
        return float(self.metrics["sigma"])


@dataclass(frozen=True)
class EvalOptions:
    """How :func:`evaluate` runs: the split (``test``, ``seen``, ``train``, ``drift`` or
    ``sequence``), the true WODE up to which the rig still works (the paper's rule), pairs per
    batch, loader workers, the device (``auto``, ``cpu``, ``cuda``), whether to store its sigma
    in the checkpoint (only for the test split, or with ``frames`` the sequence split, of the
    data the checkpoint was trained on), whether to check the shards against the manifest
    first, the user's tolerances ({label: value}, label units; missing: the checkpoint's), and
    the numbers of frames k to decide over (a split with ``sequence_id`` only)."""

    split: str = "test"
    works_below: float = DEFAULT_WORKS_BELOW
    batch_size: int = 64
    workers: int = 2
    device: str = "auto"
    store_sigma: bool = False
    verify: bool = True
    tolerances: Mapping[str, float | None] | None = None
    frames: tuple[int, ...] = ()


def _predict_split(
    ckpt: dict[str, Any],
    checkpoint: str | Path,
    shards: str | Path,
    options: EvalOptions,
    progress: Progress | None,
) -> tuple[ShardDataset, np.ndarray, np.ndarray]:
    """Predictions and truth (n, L), label units, of every sample of ``options.split``, in
    split order."""
    model = model_from_checkpoint(ckpt, checkpoint)
    spec, labels = model.spec, labels_of(ckpt)
    dataset = ShardDataset(shards, options.split, spec.input_size, spec.in_channels, labels=labels)
    dev = resolve_device(options.device)
    model = model.to(dev)
    channels_last = bool(ckpt["config"].get("channels_last", True))
    loader = make_loader(dataset, LoaderSpec(options.batch_size, options.workers))
    scale = tuple(thresholds_of(ckpt).values())
    pos, pred, truth = predict(model, loader, dev, False, channels_last, progress, scale)
    dataset.close()
    order = np.argsort(pos, kind="stable")
    return dataset, pred[order], truth[order]


def _split_columns(
    ckpt: dict[str, Any], checkpoint: str | Path, shards: str | Path, options: EvalOptions
) -> SplitColumns:
    """The split's per-sample columns, once its shards are checked (``options.verify``) and
    the options fit it (``frames`` needs sequence ids; ``store_sigma`` the training data)."""
    if options.verify:
        verify_splits(shards, (options.split,))
    index = split_index(shards, options.split)
    _check_store_sigma(options, index.manifest_sha256, ckpt, checkpoint)
    columns = read_split_columns(index)
    if options.frames and columns.sequences is None:
        raise ConfigError(
            f"--window: split {options.split!r} of {shards} has no sequence_id (frames sharing "
            "one drift), expected the sequence split"
        )
    return columns


def _decision_sigma(
    ckpt: dict[str, Any], split: str, measured: dict[str, float]
) -> tuple[dict[str, float], str]:
    """The sigma per label the rules apply: this evaluation's on ``test`` (or when nothing
    usable is stored), else the checkpoint's."""
    stored = per_label(ckpt.get("sigma"), labels_of(ckpt)) or {}
    if split == "test" or not all(math.isfinite(stored.get(k, math.nan)) for k in measured):
        return measured, f"this evaluation ({split})"
    return {k: stored[k] for k in measured}, str(ckpt.get("sigma_source", "checkpoint"))


def evaluate(
    checkpoint: str | Path,
    shards: str | Path,
    out: str | Path,
    options: EvalOptions = EvalOptions(),
    progress: Progress | None = None,
) -> EvalResult:
    """Predict every sample of ``options.split``, write ``out/metrics.json``,
    ``out/metrics.csv`` and ``out/scatter.png``; ``progress`` gets 1 per batch.

    With ``options.store_sigma`` the measured sigma becomes the checkpoint's decision sigma
    (written back atomically, with its checksum file); refused unless the data is the
    ``test`` split of the checkpoint's training data.
    """
    split, works_below = options.split, options.works_below
    if not (math.isfinite(works_below) and works_below > 0):
        raise ConfigError(f"works_below: expected a positive number, got {works_below}")
    ckpt = load_checkpoint(checkpoint)
    labels, thresholds = labels_of(ckpt), thresholds_of(ckpt)
    tolerances = tolerances_of(ckpt, options.tolerances)
    columns = _split_columns(ckpt, checkpoint, shards, options)
    dataset, pred, truth = _predict_split(ckpt, checkpoint, shards, options, progress)
    by_label = {
        k: regression_metrics(pred[:, c], truth[:, c], DEFAULT_BIN_WIDTH * thresholds[k])
        for c, k in enumerate(labels)
    }
    sigma, source = _decision_sigma(ckpt, split, {k: m["sigma"] for k, m in by_label.items()})
    metrics: dict[str, Any] = {**by_label[labels[0]], "labels": by_label}
    metrics["tolerance_rule"] = {
        "sigma_source": source,
        **tolerance_rule_metrics(labels, pred, truth, sigma, tolerances),
    }
    if "wode" in labels:
        c = labels.index("wode")
        metrics["decision"] = decision_metrics(pred[:, c], truth[:, c], sigma["wode"], works_below)
        metrics["decision"]["sigma_source"] = source
    if options.frames and columns.sequences is not None:
        metrics["frames"] = frames_table(
            pred, truth, columns.sequences, options.frames, labels, tolerances
        )
    metrics.update(
        {
            "split": split,
            "scene": SCENES[split],
            "checkpoint": str(checkpoint),
            "checkpoint_epoch": int(ckpt["epoch"]),
            "shards": str(shards),
            "same_data_as_training": _trained_on(ckpt, dataset.index.manifest_sha256),
            "input_size": list(ckpt["model_spec"]["input_size"]),
        }
    )
    result = _write_outputs(Path(out), metrics, columns, pred, truth)
    if options.store_sigma:
        _store_sigma(checkpoint, ckpt, shards, metrics)
    return result


def _write_outputs(
    out_dir: Path,
    metrics: dict[str, Any],
    columns: SplitColumns,
    pred: np.ndarray,
    truth: np.ndarray,
) -> EvalResult:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalqError(f"{out_dir}: cannot create the output folder ({exc.strerror})") from None
    paths = EvalResult(
        metrics,
        out_dir / "metrics.json",
        out_dir / "scatter.png",
        out_dir / "metrics.csv",
        out_dir / "predictions.csv",
    )
    write_json(paths.metrics_path, metrics)
    write_csv(paths.csv_path, metrics["labels"])
    write_predictions(paths.predictions_path, columns, list(metrics["labels"]), pred, truth)
    split = metrics["split"]
    summary = ", ".join(
        f"{k}: σ = {m['sigma']:.3g}, ρ = {m['spearman']:.3f}" for k, m in metrics["labels"].items()
    )
    title = f"CalQNet on {SCENES[split]} scenes ({split}): {summary}"
    panels = [
        ScatterPanel(k, pred[:, c], truth[:, c], m["sigma"])
        for c, (k, m) in enumerate(metrics["labels"].items())
    ]
    plot_scatter(panels, paths.scatter_path, title)
    return paths


def _store_sigma(
    checkpoint: str | Path, ckpt: dict[str, Any], shards: str | Path, metrics: dict[str, Any]
) -> None:
    """Record this split's sigma per label; a ``test`` evaluation's becomes the decision sigma,
    a ``sequence`` one's per-k sigmas (``metrics["frames"]``) join ``sigma_frames``."""
    split = metrics["split"]
    sigma = {k: float(m["sigma"]) for k, m in metrics["labels"].items()}
    by_split = dict(ckpt.get("sigma_by_split") or {})
    by_split[split] = sigma
    values: dict[str, Any] = {"sigma_by_split": by_split}
    if split == "test":
        values.update(sigma=sigma, sigma_source=f"eval: test split of {shards}")
    if metrics.get("frames"):
        stored = {k: dict(v) for k, v in (ckpt.get("sigma_frames") or {}).items()}
        for row in metrics["frames"]:
            for label, m in row["labels"].items():
                stored.setdefault(label, {})[int(row["k"])] = float(m["sigma"])
        values.update(sigma_frames=stored, sigma_frames_source=f"eval: {split} split of {shards}")
    update_checkpoint(checkpoint, **values)


def _check_store_sigma(
    options: EvalOptions, manifest_sha256: str, ckpt: dict[str, Any], checkpoint: str | Path
) -> None:
    """Refuse ``store_sigma`` unless the data is the test split (or, with ``frames``, the
    sequence split) of the training data (of one of its datasets, for a fit on several)."""
    if not options.store_sigma:
        return
    if options.split == "sequence" and not options.frames:
        raise ConfigError(
            "--store-sigma: on the sequence split it stores the sigma of the median of k "
            "frames, give --window K"
        )
    if options.split not in ("test", "sequence"):
        raise ConfigError(
            f"--store-sigma: the decision sigma comes from the test split, not {options.split!r}"
        )
    if not _trained_on(ckpt, manifest_sha256):
        raise ConfigError(
            f"--store-sigma: {checkpoint} was not trained on these shards; its sigma is kept "
            "(sigma is measured on the training data's own test split)"
        )


def _trained_on(ckpt: dict[str, Any], manifest_sha256: str) -> bool:
    """Whether the data of ``manifest_sha256`` is one of the checkpoint's training datasets."""
    return any(d.get("manifest_sha256") == manifest_sha256 for d in datasets_of(ckpt))
