"""Fitting CalQNet on a shard folder: config, checkpoints, the training loop, DDP, throughput.

Method section 7: mean squared error on ``wode``, Adam (lr 1e-4), the learning rate halved
every 20 epochs, dropout, Xavier initialisation, everything seeded. Each epoch writes a row
of ``RUN_DIR/metrics.csv`` (train loss, test loss, sigma on the ``test`` split), an atomic
``last.pt`` and, when the test loss improves, ``best.pt``. ``resume`` continues from
``last.pt``: the batch order depends only on (seed, epoch), and the RNG states are restored,
so on CPU a resumed run ends with the same weights as an uninterrupted one.

Multi-GPU / multi-node: launch with ``torchrun``; with ``WORLD_SIZE > 1`` in the environment
:func:`fit` joins the process group (NCCL on CUDA, gloo on CPU), wraps the model in
``DistributedDataParallel`` and gives each process every ``world_size``-th item. ``batch_size``
is per process. Only rank 0 writes files. On CUDA, automatic mixed precision (float16 with a
gradient scaler) and pinned host memory are on by default.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn
from tqdm import tqdm

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.errors import CheckpointError, ConfigError
from calq_datagen import __version__ as calq_version
from calq_train.data import (
    Normalisation,
    ShardDataset,
    compute_normalisation,
    make_loader,
    to_device,
)
from calq_train.model import (
    DEFAULT_INPUT_SIZE,
    CalQNet,
    ModelSpec,
    describe,
    feature_map_size,
    parameter_count,
)

CHECKPOINT_FORMAT = "calq-train-checkpoint"
CHECKPOINT_VERSION = 1
METRICS_COLUMNS = (
    "epoch",
    "train_loss",
    "test_loss",
    "test_sigma",
    "test_mae",
    "lr",
    "seconds",
    "train_samples_per_s",
)
# Options that may change when a run is resumed; anything else must match the stored config.
RESUMABLE_OVERRIDES = ("epochs", "workers", "device")


# -- config ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation, drawn independently per image (geometric ones would change
    the label): brightness offset uniform in ``±brightness`` grey levels, contrast factor
    uniform in ``1 ± contrast`` about the image mean, Gaussian noise of ``noise_std`` grey
    levels; then clipped to 0..255."""

    enabled: bool = True
    brightness: float = 20.0
    contrast: float = 0.2
    noise_std: float = 2.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (see ``pipelines/train_small.yaml``).

    ``input_size`` ``(w, h)``: ``None`` trains at the shards' output size. ``grayscale``:
    convert RGB shards to one channel. ``amp`` / ``pin_memory``: ``None`` means on for CUDA.
    ``max_train_samples`` / ``max_test_samples``: use an evenly spaced subset of the split.
    ``norm_samples``: how many train items the normalisation statistics are taken from.
    """

    epochs: int = 60
    batch_size: int = 16
    lr: float = 1e-4
    lr_step_epochs: int = 20
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    dropout: float = 0.5
    input_size: tuple[int, int] | None = None
    grayscale: bool = False
    seed: int = 0
    workers: int = 2
    device: str = "auto"
    amp: bool | None = None
    pin_memory: bool | None = None
    channels_last: bool = True
    norm_samples: int = 256
    max_train_samples: int | None = None
    max_test_samples: int | None = None
    eval_batch_size: int = 64
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["input_size"] is not None:
            d["input_size"] = list(d["input_size"])
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "config") -> TrainConfig:
        return config_from_dict(data, where)

    def replace(self, **overrides: Any) -> TrainConfig:
        """A new config with the given (non-None) values replaced, validated."""
        d = self.to_dict()
        d.update({k: v for k, v in overrides.items() if v is not None})
        return config_from_dict(d, "override")


def parse_size(value: Any, key: str = "input_size") -> tuple[int, int]:
    """``"WxH"`` or ``[w, h]`` -> ``(w, h)``; :class:`ConfigError` naming ``key`` otherwise."""
    parts = value.lower().split("x") if isinstance(value, str) else value
    try:
        ok = isinstance(parts, list | tuple) and len(parts) == 2
        w, h = (int(v) for v in parts) if ok else (0, 0)
        ok = ok and all(not isinstance(v, bool) and float(v) == int(v) for v in parts)
    except (TypeError, ValueError):
        ok = False
    if not ok or w <= 0 or h <= 0:
        raise ConfigError(
            f"{key}: expected WxH or [w, h] with two positive integers, got {value!r}"
        )
    return (w, h)


_ANY = (lambda v: True, "")
_POS_INT = (lambda v: v >= 1, "an integer >= 1")
_NONNEG_INT = (lambda v: v >= 0, "an integer >= 0")
_NONNEG = (lambda v: math.isfinite(v) and v >= 0, "a number >= 0")
_FRACTION = (lambda v: 0 <= v < 1, "a number in [0, 1)")
# key: (type, check, what is expected, may be null)
_AUGMENT_RULES: dict[str, tuple[type, Callable[[Any], bool], str, bool]] = {
    "enabled": (bool, _ANY[0], "true or false", False),
    "brightness": (float, *_NONNEG, False),
    "contrast": (float, *_FRACTION, False),
    "noise_std": (float, *_NONNEG, False),
}
_RULES: dict[str, tuple[type, Callable[[Any], bool], str, bool]] = {
    "epochs": (int, *_POS_INT, False),
    "batch_size": (int, *_POS_INT, False),
    "lr": (float, lambda v: math.isfinite(v) and v > 0, "a positive number", False),
    "lr_step_epochs": (int, *_POS_INT, False),
    "lr_gamma": (float, lambda v: 0 < v <= 1, "a number in (0, 1]", False),
    "weight_decay": (float, *_NONNEG, False),
    "dropout": (float, *_FRACTION, False),
    "grayscale": (bool, _ANY[0], "true or false", False),
    "seed": (int, *_NONNEG_INT, False),
    "workers": (int, *_NONNEG_INT, False),
    "device": (
        str,
        lambda v: v in ("auto", "cpu", "cuda") or v.startswith("cuda:"),
        "auto, cpu, cuda or cuda:N",
        False,
    ),
    "amp": (bool, _ANY[0], "true, false or null", True),
    "pin_memory": (bool, _ANY[0], "true, false or null", True),
    "channels_last": (bool, _ANY[0], "true or false", False),
    "norm_samples": (int, *_POS_INT, False),
    "max_train_samples": (int, _POS_INT[0], "an integer >= 1 or null", True),
    "max_test_samples": (int, _POS_INT[0], "an integer >= 1 or null", True),
    "eval_batch_size": (int, *_POS_INT, False),
}


def _checked(where: str, key: str, value: Any, rule: tuple) -> Any:
    kind, ok, what, nullable = rule
    if value is None and nullable:
        return None
    good = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, good = float(value), True
    if not good or not ok(value):
        raise ConfigError(f"{where}: {key}: expected {what}, got {value!r}")
    return value


def _known_keys(where: str, data: Any, known: list[str], prefix: str = "") -> None:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'config'}: expected a mapping")
    for key in data:
        if key not in known:
            raise ConfigError(
                f"{where}: unknown key '{prefix}{key}'; expected one of {', '.join(known)}"
            )


def config_from_dict(data: Mapping[str, Any], where: str = "config") -> TrainConfig:
    """Validate a mapping of training options (the :class:`TrainConfig` fields, ``augment``
    nested); an unknown key or a bad value is a ConfigError naming it."""
    _known_keys(where, data, [f.name for f in fields(TrainConfig)])
    aug = data.get("augment") or {}
    if isinstance(aug, AugmentConfig):
        aug = asdict(aug)
    _known_keys(where, aug, list(_AUGMENT_RULES), "augment.")
    defaults, aug_defaults = TrainConfig(), AugmentConfig()
    augment = AugmentConfig(
        **{
            k: _checked(where, f"augment.{k}", aug.get(k, getattr(aug_defaults, k)), rule)
            for k, rule in _AUGMENT_RULES.items()
        }
    )
    values = {
        k: _checked(where, k, data.get(k, getattr(defaults, k)), rule) for k, rule in _RULES.items()
    }
    size = data.get("input_size")
    if size is not None:
        try:
            size = parse_size(size)
            feature_map_size(size)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return TrainConfig(input_size=size, augment=augment, **values)


def load_config(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML file (``None``: the defaults) and non-None overrides."""
    data: dict[str, Any] = {}
    where = "config"
    if path is not None:
        p = Path(path)
        where = str(p)
        try:
            loaded = yaml.safe_load(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: training config not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read the training config ({exc})") from None
        except yaml.YAMLError:
            raise ConfigError(f"{p}: not valid YAML") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{p}: expected a YAML mapping of training options")
        data = loaded or {}
    for key, value in (overrides or {}).items():
        if value is not None:
            data[key] = value
    return config_from_dict(data, where)


# -- devices and processes ------------------------------------------------------------------


@dataclass(frozen=True)
class Runtime:
    """Where this process trains: device, rank and world size, AMP and pinned memory."""

    device: torch.device
    rank: int
    world_size: int
    amp: bool
    pin_memory: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> CUDA when available else CPU; ``cuda`` without a GPU is a ConfigError."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device: {name!r} requested but no CUDA device is available")
        return torch.device("cuda", local_rank) if name == "cuda" else torch.device(name)
    return torch.device("cpu")


def _runtime(config: TrainConfig) -> tuple[Runtime, bool]:
    """The runtime, and whether this call initialised the process group (and must end it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(config.device, local)
    started = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        started = True
    if device.type == "cuda":
        torch.cuda.set_device(device)
    cuda = device.type == "cuda"
    amp = cuda if config.amp is None else (config.amp and cuda)
    pin = cuda if config.pin_memory is None else (config.pin_memory and cuda)
    return Runtime(device, rank, world, amp, pin), started


# -- checkpoints ----------------------------------------------------------------------------


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` atomically (temporary sibling, fsync, rename)."""
    p = Path(path)
    try:
        with atomic_path(p) as tmp:
            torch.save(obj, tmp)
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot write checkpoint ({exc.strerror or exc})") from exc


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check a checkpoint written by :func:`fit`; CheckpointError if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint not found")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        kind = type(exc).__name__
        raise CheckpointError(
            f"{p}: not a CalQNet checkpoint (unreadable by torch: {kind})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a CalQNet checkpoint (no {CHECKPOINT_FORMAT!r} marker)")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {ckpt.get('format_version')!r}, "
            f"expected {CHECKPOINT_VERSION}"
        )
    for key in ("model", "model_spec", "normalisation", "config", "data", "epoch"):
        if key not in ckpt:
            raise CheckpointError(f"{p}: checkpoint lacks {key!r}")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint") -> CalQNet:
    """The CalQNet of a loaded checkpoint, in eval mode on CPU."""
    try:
        spec = ModelSpec.from_dict(ckpt["model_spec"])
        norm = Normalisation.from_dict(ckpt["normalisation"])
        model = CalQNet(spec, norm.mean, norm.std)
        model.load_state_dict(ckpt["model"])
    except (KeyError, TypeError, RuntimeError, ConfigError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path}: model weights do not fit CalQNet ({first})") from None
    return model.eval()


def update_checkpoint(path: str | Path, **values: Any) -> None:
    """Set top-level metadata of a checkpoint file in place, atomically."""
    ckpt = load_checkpoint(path)
    ckpt.update(values)
    atomic_torch_save(ckpt, path)


# -- one epoch ------------------------------------------------------------------------------


def augment_images(x: torch.Tensor, aug: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """Photometric augmentation of float images (B, C, H, W) in pixel units, per image."""
    if not aug.enabled:
        return x
    b, dev = x.shape[0], x.device
    shape = (b, 1, 1, 1)
    contrast = 1.0 + aug.contrast * (2 * torch.rand(shape, generator=generator, device=dev) - 1)
    brightness = aug.brightness * (2 * torch.rand(shape, generator=generator, device=dev) - 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean + brightness
    if aug.noise_std > 0:
        noise = torch.randn(x.shape, generator=generator, device=dev, dtype=x.dtype)
        x = x + aug.noise_std * noise.contiguous(memory_format=_memory_format(x))
    return x.clamp_(0.0, 255.0)


def _memory_format(x: torch.Tensor) -> torch.memory_format:
    if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def _autocast(rt: Runtime):
    if rt.amp:
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()


def train_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    rt: Runtime,
    left: torch.Tensor,
    right: torch.Tensor,
    y: torch.Tensor,
) -> torch.Tensor:
    """One optimisation step (forward under autocast, MSE, scaled backward, Adam); the loss."""
    with _autocast(rt):
        pred = model(left, right)
    loss = nn.functional.mse_loss(pred.float(), y)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()
    return loss


def train_epoch(
    model: nn.Module,
    loader: Any,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    aug: AugmentConfig,
    generator: torch.Generator,
    rt: Runtime,
    channels_last: bool,
    desc: str = "",
    progress: bool = True,
) -> tuple[float, int]:
    """One pass over ``loader``; returns (mean MSE over all processes' items, item count)."""
    model.train()
    total = torch.zeros((), dtype=torch.float64, device=rt.device)
    count = torch.zeros((), dtype=torch.float64, device=rt.device)
    bar = tqdm(loader, desc=desc, leave=False, disable=not (progress and rt.is_main), unit="batch")
    for batch in bar:
        left, right, y = to_device(batch, rt.device, channels_last)
        left = augment_images(left, aug, generator)
        right = augment_images(right, aug, generator)
        loss = train_step(model, optimizer, scaler, rt, left, right, y)
        n = y.shape[0]
        total += loss.detach().double() * n
        count += n
    if rt.distributed:
        dist.all_reduce(total)
        dist.all_reduce(count)
    return float(total / count.clamp(min=1)), int(count.item())


@torch.no_grad()
def predict(
    model: nn.Module,
    loader: Any,
    device: torch.device,
    amp: bool = False,
    channels_last: bool = True,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predictions over a loader: (positions (n,) int64, predicted (n,), true wode (n,))."""
    was_training = model.training
    model.eval()
    pos, preds, truth = [], [], []
    ctx = torch.autocast("cuda", dtype=torch.float16) if amp else contextlib.nullcontext()
    for batch in tqdm(loader, desc="predict", leave=False, disable=not progress, unit="batch"):
        left, right, y = to_device(batch, device, channels_last)
        with ctx:
            p = model(left, right)
        preds.append(p.float().cpu().numpy())
        truth.append(y.cpu().numpy())
        pos.append(batch["position"].numpy())
    model.train(was_training)
    if not preds:
        return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32)
    return np.concatenate(pos), np.concatenate(preds), np.concatenate(truth)


def _gather_predictions(
    rt: Runtime, pos: np.ndarray, pred: np.ndarray, truth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """All processes' (pred, truth), ordered by sample position."""
    if rt.distributed:
        parts: list[Any] = [None] * rt.world_size
        dist.all_gather_object(parts, (pos, pred, truth))
        pos = np.concatenate([p[0] for p in parts])
        pred = np.concatenate([p[1] for p in parts])
        truth = np.concatenate([p[2] for p in parts])
    order = np.argsort(pos, kind="stable")
    return pred[order], truth[order]


# -- RNG state ------------------------------------------------------------------------------


def _rng_state(generator: torch.Generator, rt: Runtime) -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "augment": generator.get_state()}
    if rt.device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(rt.device)
    return state


def _set_rng_state(state: dict[str, Any], generator: torch.Generator, rt: Runtime) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["augment"])
    if rt.device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], rt.device)


# -- fit ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit` leaves behind: run folder, epochs done, best test loss and its epoch,
    sigma of that model on the test split, the per-epoch history and the parameter count."""

    run_dir: Path
    epochs: int
    best_epoch: int
    best_test_loss: float
    best_sigma: float
    history: tuple[dict[str, float], ...]
    parameters: int


def rectify_settings(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """The shard attributes ``check`` needs to prepare a live pair exactly like the samples:
    calibration JSON, output size ``[w, h]``, rectification alpha and method, d_thr."""
    try:
        pipeline = json.loads(attrs.get("pipeline", "{}"))
    except (TypeError, ValueError):
        pipeline = {}
    H, W, C = attrs["image_shape"]
    return {
        "calibration": attrs["calibration"],
        "output_size": list(attrs.get("output_size") or [W, H]),
        "alpha": float(pipeline.get("alpha", 0.0)),
        "method": str(pipeline.get("method", "fast")),
        "image_shape": [int(H), int(W), int(C)],
        "d_thr": list(attrs.get("d_thr", [])),
        "delta_thr": attrs.get("delta_thr"),
        "pipeline_name": pipeline.get("name"),
    }


def _write_metrics(path: Path, history: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRICS_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: row[k] for k in METRICS_COLUMNS})
    atomic_write_text(path, buf.getvalue(), fsync=False)


def resume_config(run_dir: str | Path) -> TrainConfig:
    """The config stored in ``run_dir/last.pt`` (the base for ``fit --resume``)."""
    return config_from_dict(load_checkpoint(Path(run_dir) / "last.pt")["config"], "last.pt")


def _config_diff(a: TrainConfig, b: TrainConfig) -> list[str]:
    da, db = a.to_dict(), b.to_dict()
    return [k for k in da if k not in RESUMABLE_OVERRIDES and da[k] != db[k]]


def fit(
    shards: str | Path,
    out: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> FitResult:
    """Train CalQNet on ``shards`` (train split; test split for test loss and sigma) into ``out``.

    Writes ``out/metrics.csv``, ``out/last.pt`` and ``out/best.pt``. With ``resume``,
    continues from ``out/last.pt`` (the shards must be the same, and the config may differ
    only in ``epochs``, ``workers`` and ``device``). Under ``torchrun`` (``WORLD_SIZE > 1``)
    this runs one process of a DistributedDataParallel job.
    """
    config = config or TrainConfig()
    rt, started = _runtime(config)
    say = (log or (lambda s: tqdm.write(s))) if rt.is_main else (lambda s: None)
    try:
        return _fit(Path(shards), Path(out), config, rt, resume, progress, say)
    finally:
        if started:
            dist.destroy_process_group()


def _fit(
    shards: Path,
    out: Path,
    config: TrainConfig,
    rt: Runtime,
    resume: bool,
    progress: bool,
    say: Callable[[str], None],
) -> FitResult:
    train_set = ShardDataset(shards, "train", max_samples=config.max_train_samples)
    H, W, C = train_set.shard_image_shape
    spec = ModelSpec(config.input_size or (W, H), 1 if config.grayscale else C, config.dropout)
    train_set = ShardDataset(
        shards, "train", spec.input_size, spec.in_channels, train_set.positions
    )
    test_set = ShardDataset(
        shards, "test", spec.input_size, spec.in_channels, max_samples=config.max_test_samples
    )
    data_meta = {
        "shards": str(shards),
        "manifest_sha256": train_set.index.manifest_sha256,
        "config_hash": train_set.index.config_hash,
        "train_samples": len(train_set),
        "test_samples": len(test_set),
        **rectify_settings(train_set.attrs),
    }

    ckpt: dict[str, Any] | None = None
    last_path, best_path = out / "last.pt", out / "best.pt"
    if resume:
        if not last_path.is_file():
            raise CheckpointError(f"{last_path}: nothing to resume (no last.pt in {out})")
        ckpt = load_checkpoint(last_path)
        if ckpt["data"].get("manifest_sha256") != data_meta["manifest_sha256"]:
            raise CheckpointError(
                f"{last_path}: trained on other shards (manifest hash differs from {shards})"
            )
        stored = config_from_dict(ckpt["config"], str(last_path))
        diff = _config_diff(stored, config)
        if diff:
            raise ConfigError(
                f"{last_path}: resume must keep the stored config; differs in {', '.join(diff)}"
            )
        if ckpt.get("world_size", 1) != rt.world_size:
            raise CheckpointError(
                f"{last_path}: written by {ckpt.get('world_size', 1)} process(es), "
                f"resumed with {rt.world_size}"
            )

    torch.manual_seed(config.seed)
    if ckpt is None:
        norm = compute_normalisation(train_set, config.norm_samples)
    else:
        norm = Normalisation.from_dict(ckpt["normalisation"])
    model = CalQNet(spec, norm.mean, norm.std)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
    model = model.to(rt.device)
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    n_params = parameter_count(model)
    say(f"{describe(model)}; {len(train_set)} train / {len(test_set)} test samples on {rt.device}")

    net: nn.Module = model
    if rt.distributed:
        ids = [rt.device.index] if rt.device.type == "cuda" else None
        net = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, config.lr_step_epochs, config.lr_gamma)
    scaler = torch.amp.GradScaler("cuda", enabled=rt.amp)
    generator = torch.Generator(device=rt.device)
    # One seed per process for dropout and augmentation; the model itself was built from `seed`.
    torch.manual_seed(config.seed + 1 + rt.rank)
    generator.manual_seed(config.seed + 100_003 * (rt.rank + 1))

    history: list[dict[str, float]] = []
    start_epoch, best_loss, best_epoch, best_sigma = 0, math.inf, 0, math.nan
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if rt.amp and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        _set_rng_state(ckpt["rng"][rt.rank], generator, rt)
        history = [dict(r) for r in ckpt.get("history", [])]
        start_epoch = int(ckpt["epoch"])
        best_loss = float(ckpt.get("best_test_loss", math.inf))
        best_epoch = int(ckpt.get("best_epoch", 0))
        best_sigma = float(ckpt.get("best_sigma", math.nan))
        say(f"resuming {last_path} after epoch {start_epoch}")

    train_loader = make_loader(
        train_set,
        batch_size=config.batch_size,
        workers=config.workers,
        shuffle=True,
        seed=config.seed,
        rank=rt.rank,
        world_size=rt.world_size,
        pin_memory=rt.pin_memory,
    )
    test_loader = make_loader(
        test_set,
        batch_size=config.eval_batch_size,
        workers=min(config.workers, 1),
        shuffle=False,
        rank=rt.rank,
        world_size=rt.world_size,
        pad=False,
        pin_memory=rt.pin_memory,
    )
    if rt.is_main:
        out.mkdir(parents=True, exist_ok=True)

    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        train_loader.batch_sampler.sampler.set_epoch(epoch)
        lr = optimizer.param_groups[0]["lr"]
        train_loss, n_train = train_epoch(
            net,
            train_loader,
            optimizer,
            scaler,
            config.augment,
            generator,
            rt,
            config.channels_last,
            desc=f"epoch {epoch + 1}/{config.epochs}",
            progress=progress,
        )
        t_train = time.perf_counter() - t0
        scheduler.step()
        pos, pred, truth = predict(model, test_loader, rt.device, rt.amp, config.channels_last)
        pred, truth = _gather_predictions(rt, pos, pred, truth)
        err = pred.astype(np.float64) - truth.astype(np.float64)
        test_loss, sigma = float(np.mean(err**2)), float(np.std(err))
        row = {
            "epoch": epoch + 1,
            "train_loss": train_loss,
            "test_loss": test_loss,
            "test_sigma": sigma,
            "test_mae": float(np.mean(np.abs(err))),
            "lr": lr,
            "seconds": round(time.perf_counter() - t0, 3),
            "train_samples_per_s": round(n_train / max(t_train, 1e-9), 3),
        }
        history.append(row)
        improved = test_loss < best_loss
        if improved:
            best_loss, best_epoch, best_sigma = test_loss, epoch + 1, sigma
        rng = _rng_state(generator, rt)
        rngs = [rng]
        if rt.distributed:
            rngs = [None] * rt.world_size
            dist.all_gather_object(rngs, {k: v.cpu() for k, v in rng.items()})
        if rt.is_main:
            state = {
                "format": CHECKPOINT_FORMAT,
                "format_version": CHECKPOINT_VERSION,
                "calq_version": calq_version,
                "model_spec": spec.to_dict(),
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "normalisation": norm.to_dict(),
                "parameters": n_params,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict() if rt.amp else {},
                "epoch": epoch + 1,
                "config": config.to_dict(),
                "data": data_meta,
                "rng": rngs,
                "history": history,
                "best_test_loss": best_loss,
                "best_epoch": best_epoch,
                "best_sigma": best_sigma,
                "test_loss": test_loss,
                "sigma": sigma,
                "sigma_source": f"fit: test split after epoch {epoch + 1}",
                "world_size": rt.world_size,
            }
            atomic_torch_save(state, last_path)
            if improved:
                atomic_torch_save(state, best_path)
            _write_metrics(out / "metrics.csv", history)
            say(
                f"epoch {epoch + 1}/{config.epochs}: train loss {train_loss:.4f}, "
                f"test loss {test_loss:.4f}, sigma {sigma:.4f}"
                f"{' (best)' if improved else ''}, {row['train_samples_per_s']:.1f} samples/s"
            )
        if rt.distributed:
            dist.barrier()
    train_set.close()
    test_set.close()
    return FitResult(
        run_dir=out,
        epochs=config.epochs,
        best_epoch=best_epoch,
        best_test_loss=best_loss,
        best_sigma=best_sigma,
        history=tuple(history),
        parameters=n_params,
    )


# -- throughput -----------------------------------------------------------------------------


def benchmark_steps(
    input_size: tuple[int, int] = DEFAULT_INPUT_SIZE,
    batch_size: int = 16,
    steps: int = 10,
    device: str = "cpu",
    channels: int = 3,
    warmup: int = 2,
    amp: bool | None = None,
    channels_last: bool = True,
    seed: int = 0,
) -> float:
    """Training-step throughput, samples (pairs) per second: forward, MSE, backward, Adam step
    on random uint8-range images already on the device (no data loading), after ``warmup``
    untimed steps. ``amp`` ``None``: on for CUDA, as :func:`fit` does."""
    dev = resolve_device(device)
    use_amp = dev.type == "cuda" if amp is None else (amp and dev.type == "cuda")
    torch.manual_seed(seed)
    model = CalQNet(ModelSpec(tuple(input_size), channels)).to(dev)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    w, h = input_size
    shape = (batch_size, channels, h, w)
    left = (torch.rand(shape, device=dev) * 255).contiguous(memory_format=fmt)
    right = (torch.rand(shape, device=dev) * 255).contiguous(memory_format=fmt)
    y = torch.rand(batch_size, device=dev) * 2
    rt = Runtime(dev, 0, 1, use_amp, False)

    def step() -> None:
        train_step(model, optimizer, scaler, rt, left, right, y)

    model.train()
    for _ in range(warmup):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return steps * batch_size / (time.perf_counter() - t0)


__all__ = [
    "DEFAULT_INPUT_SIZE",
    "AugmentConfig",
    "FitResult",
    "TrainConfig",
    "benchmark_steps",
    "config_from_dict",
    "fit",
    "load_checkpoint",
    "load_config",
    "model_from_checkpoint",
    "predict",
    "resume_config",
    "update_checkpoint",
]
