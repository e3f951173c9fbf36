"""Fitting CalQNet on shard folders: restore, build, then one step per epoch.

One folder, or several (:mod:`calq_train.datasets`): the union of their train splits, drawn by
each dataset's weight, and of their test splits; they must share what one network needs.

Method section 7: mean squared error on ``wode``, Adam (lr 1e-4), the learning rate halved
every 20 epochs, dropout, Xavier initialisation, everything seeded. Each epoch commits, as one
unit (:mod:`calq_train.rundir`), a row of ``RUN_DIR/metrics.csv`` (train loss, test loss, sigma
on the ``test`` split), ``last.pt`` and, when the test loss improves, ``best.pt``. ``resume``
continues from ``last.pt``: the batch order depends only on (seed, epoch), and the RNG states
are restored, so on CPU a resumed run ends with the same weights as an uninterrupted one.

Multi-GPU / multi-node: launch with ``torchrun``; with ``WORLD_SIZE > 1`` in the environment
:func:`fit` joins the process group (:mod:`calq_train.distributed`), wraps the model in
``DistributedDataParallel`` and gives each process every ``world_size``-th item.
``batch_size`` is per process. Only rank 0 writes files and reports. On CUDA, automatic mixed
precision (float16 with a gradient scaler) and pinned host memory are on by default.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from calq_common.errors import CheckpointError, ConfigError
from calq_common.progress import Progress, say
from calq_datagen import __version__ as calq_version
from calq_datagen.shards.verify import verify_splits
from calq_train.archs.base import PixelModel
from calq_train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    labels_of,
    load_checkpoint,
    per_label,
)
from calq_train.config import DatasetSource, TrainConfig, config_diff, config_from_dict
from calq_train.data import Normalisation, compute_normalisation
from calq_train.datasets import (
    Probe,
    TrainingData,
    datasets_line,
    open_training_data,
    probe_datasets,
    resolve_sources,
    validate_resume_data,
)
from calq_train.distributed import (
    Runtime,
    barrier,
    gather_objects,
    gather_predictions,
    runtime,
)
from calq_train.loader import LoaderSpec, make_loader
from calq_train.loop import TrainStep, make_optimizer, predict, train_epoch
from calq_train.model import build_from_spec, describe, parameter_count
from calq_train.rundir import (
    claim_run_folder,
    commit_epoch,
    metrics_columns,
    metrics_text,
    refuse_existing_run,
    repair_run,
    write_metrics,
)


@dataclass(frozen=True)
class FitSafety:
    """What guards a fit's inputs and outputs.

    Args:
        overwrite: replace an existing run in the run folder (its files only); without it
            (and without ``resume``) an existing run is refused.
        verify: check the train and test shards against the manifest (SHA-256, split
            attribute) before the first epoch.
    """

    overwrite: bool = False
    verify: bool = True


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit` leaves behind: run folder, epochs done, best test loss and its epoch,
    sigma of that model on the test split per label (label units), the per-epoch history and
    the parameter count."""

    run_dir: Path
    epochs: int
    best_epoch: int
    best_test_loss: float
    best_sigma: dict[str, float]
    history: tuple[dict[str, float], ...]
    parameters: int


def fit(
    shards: str | Path | Sequence[str | Path | DatasetSource] | None,
    out: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: Progress | None = None,
    log: Callable[[str], None] | None = None,
    safety: FitSafety = FitSafety(),
) -> FitResult:
    """Train CalQNet on ``shards`` (train split; test split for test loss and sigma) into ``out``.

    ``shards``: a dataset folder, or several (folders or :class:`DatasetSource` with their
    weights: the union is trained on, see :mod:`calq_train.datasets`); None: the config's
    ``datasets``. Once verified, the datasets are checked to fit together before anything is
    opened or trained, and are recorded in the config and the checkpoint.

    Writes ``out/metrics.csv``, ``out/last.pt`` and ``out/best.pt``. With ``resume``,
    continues from ``out/last.pt`` (the shards and weights must be the same, and the config may
    differ only in ``epochs``, ``workers`` and ``device``). Under ``torchrun`` (``WORLD_SIZE > 1``)
    this runs one process of a DistributedDataParallel job. ``progress`` gets 1 per training
    batch of rank 0; ``log`` (default: stdout) one line per epoch of rank 0. ``safety``: an
    existing run is refused unless ``resume`` or ``safety.overwrite``; rank 0 locks the run
    folder for the fit's life; the shards are verified first (see :class:`FitSafety`).
    """
    config = config or TrainConfig()
    sources = resolve_sources(shards, config)
    config = config.replace(datasets=sources)
    with intra_op_threads(config.threads), runtime(config) as rt:
        if not rt.is_main:
            progress, log = None, _silent
        run = _Run(sources, Path(out), config, rt, progress, log or _stdout)
        if rt.is_main:
            refuse_existing_run(run.out, resume=resume, overwrite=safety.overwrite)
        if safety.verify:
            for source in sources:
                verify_splits(source.shards, ("train", "test"))
        probes = probe_datasets(sources, config.labels, config.grayscale)
        return _fit(run, probes, resume, safety.overwrite)


@contextlib.contextmanager
def intra_op_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` for the block (``None``: left as they are),
    restored after it. The loader's workers run one torch thread each (torch sets it)."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _silent(line: str) -> None:
    pass


def _stdout(line: str) -> None:
    say(line, file=sys.stdout)


@dataclass(frozen=True)
class _Run:
    """One process's view of a fit: where from and to, how, and where it reports."""

    sources: tuple[DatasetSource, ...]
    out: Path
    config: TrainConfig
    rt: Runtime
    progress: Progress | None
    log: Callable[[str], None]

    @property
    def last_path(self) -> Path:
        return self.out / "last.pt"


@dataclass(frozen=True)
class _Training:
    """The model (``net``: the same, DDP-wrapped under torchrun), its optimiser, schedule,
    gradient scaler, augmentation generator and input normalisation."""

    model: PixelModel
    net: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.StepLR
    scaler: torch.amp.GradScaler
    generator: torch.Generator
    norm: Normalisation
    parameters: int


@dataclass
class _Record:
    """The run so far: per-epoch rows, epochs done, and the best test loss, its epoch (0:
    none yet) and the test sigma per label then."""

    history: list[dict[str, float]] = field(default_factory=list)
    epochs_done: int = 0
    best_loss: float = math.inf
    best_epoch: int = 0
    best_sigma: dict[str, float] = field(default_factory=dict)


def _fit(run: _Run, probes: list[Probe], resume: bool, overwrite: bool) -> FitResult:
    data = open_training_data(probes, run.config)
    lock = None
    if run.rt.is_main:  # the data is fine: now take the run folder, for the fit's life
        lock = claim_run_folder(run.out, resume=resume, overwrite=overwrite)
    try:
        repaired = repair_run(run.out) if resume and run.rt.is_main else None
        if repaired is not None:
            history = repaired.get("history", [])
            write_metrics(run.out / "metrics.csv", history, metrics_columns(data.labels))
        barrier(run.rt)
        ckpt = _restore(run, data) if resume else None
        training = _build(run, data, ckpt)
        record = _Record() if ckpt is None else _resume(run, training, ckpt)
        loaders = _loaders(run, data)
        while record.epochs_done < run.config.epochs:
            _epoch(run, data, training, loaders, record)
            barrier(run.rt)
    finally:
        if lock is not None:
            lock.release()
    data.close()
    return FitResult(
        run_dir=run.out,
        epochs=run.config.epochs,
        best_epoch=record.best_epoch,
        best_test_loss=record.best_loss,
        best_sigma=record.best_sigma,
        history=tuple(record.history),
        parameters=training.parameters,
    )


def _restore(run: _Run, data: TrainingData) -> dict[str, Any]:
    """``last.pt`` of ``run.out``, checked to continue this run: same shards and weights, same
    config up to the resumable options, same number of processes."""
    last_path = run.last_path
    if not last_path.is_file():
        raise CheckpointError(f"{last_path}: nothing to resume (no last.pt in {run.out})")
    ckpt = load_checkpoint(last_path)
    validate_resume_data(ckpt, data.meta, last_path)
    stored = config_from_dict(ckpt["config"], str(last_path))
    diff = config_diff(stored, run.config)
    if diff:
        raise ConfigError(
            f"{last_path}: resume must keep the stored config; differs in {', '.join(diff)}"
        )
    if ckpt.get("world_size", 1) != run.rt.world_size:
        raise CheckpointError(
            f"{last_path}: written by {ckpt.get('world_size', 1)} process(es), "
            f"resumed with {run.rt.world_size}"
        )
    return ckpt


def _build(run: _Run, data: TrainingData, ckpt: dict[str, Any] | None) -> _Training:
    """The model (from ``config.seed``, or the checkpoint's weights), optimiser, schedule and
    scaler; then the per-process seeds for dropout and augmentation."""
    config, rt = run.config, run.rt
    torch.manual_seed(config.seed)
    if ckpt is None:
        norm = compute_normalisation(data.train, config.norm_samples)
    else:
        norm = Normalisation.from_dict(ckpt["normalisation"])
    model = build_from_spec(data.spec, norm.mean, norm.std)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
    model = model.to(rt.device)
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    n_params = parameter_count(model)
    run.log(
        f"{describe(model)}; {len(data.train)} train / {len(data.test)} test samples on {rt.device}"
    )
    if len(data.train.parts) > 1:
        run.log(datasets_line(data.meta["datasets"]))
    net: nn.Module = model
    if rt.distributed:
        ids = [rt.device.index] if rt.device.type == "cuda" else None
        net = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    optimizer = make_optimizer(model.parameters(), config.lr, config.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, config.lr_step_epochs, config.lr_gamma)
    scaler = torch.amp.GradScaler("cuda", enabled=rt.amp)
    generator = torch.Generator(device=rt.device)
    # One seed per process for dropout and augmentation; the model itself was built from `seed`.
    torch.manual_seed(config.seed + 1 + rt.rank)
    generator.manual_seed(config.seed + 100_003 * (rt.rank + 1))
    return _Training(model, net, optimizer, scheduler, scaler, generator, norm, n_params)


def _resume(run: _Run, training: _Training, ckpt: dict[str, Any]) -> _Record:
    """Load the optimiser, schedule, scaler and this process's RNG states of ``ckpt``; the
    run's record so far."""
    training.optimizer.load_state_dict(ckpt["optimizer"])
    training.scheduler.load_state_dict(ckpt["scheduler"])
    if run.rt.amp and ckpt.get("scaler"):
        training.scaler.load_state_dict(ckpt["scaler"])
    _set_rng_state(ckpt["rng"][run.rt.rank], training.generator, run.rt)
    record = _Record(
        history=[dict(r) for r in ckpt.get("history", [])],
        epochs_done=int(ckpt["epoch"]),
        best_loss=float(ckpt.get("best_test_loss", math.inf)),
        best_epoch=int(ckpt.get("best_epoch", 0)),
        best_sigma=per_label(ckpt.get("best_sigma"), labels_of(ckpt)) or {},
    )
    run.log(f"resuming {run.last_path} after epoch {record.epochs_done}")
    return record


@dataclass(frozen=True)
class _Loaders:
    train: DataLoader
    test: DataLoader


def _loaders(run: _Run, data: TrainingData) -> _Loaders:
    """The shuffled train loader and the ordered test loader of this process."""
    config, rt = run.config, run.rt
    train = LoaderSpec(
        config.batch_size, config.workers, shuffle=True, seed=config.seed, pin_memory=rt.pin_memory
    )
    test = LoaderSpec(
        config.eval_batch_size, min(config.workers, 1), pad=False, pin_memory=rt.pin_memory
    )
    return _Loaders(
        train=make_loader(data.train, train, rank=rt.rank, world_size=rt.world_size),
        test=make_loader(data.test, test, rank=rt.rank, world_size=rt.world_size),
    )


def _epoch(
    run: _Run, data: TrainingData, training: _Training, loaders: _Loaders, record: _Record
) -> None:
    """Train one epoch, measure the test split, append the row to ``record``; rank 0 writes
    ``last.pt`` (and ``best.pt`` when the test loss improved) and ``metrics.csv``."""
    config, rt = run.config, run.rt
    epoch = record.epochs_done
    t0 = time.perf_counter()
    loaders.train.batch_sampler.sampler.set_epoch(epoch)  # type: ignore[union-attr]
    lr = training.optimizer.param_groups[0]["lr"]
    step = TrainStep(
        training.net, training.optimizer, training.scaler, rt, config.channels_last, data.targets
    )
    train_loss, n_train = train_epoch(
        step, loaders.train, config.augment, training.generator, run.progress
    )
    t_train = time.perf_counter() - t0
    training.scheduler.step()
    pos, pred, truth = predict(
        training.model,
        loaders.test,
        rt.device,
        rt.amp,
        config.channels_last,
        scale=data.targets.scale,
    )
    pred, truth = gather_predictions(rt, pos, pred, truth)
    test_loss, sigma, row = _test_row(data, pred, truth)
    row = {
        "epoch": epoch + 1,
        "train_loss": train_loss,
        **row,
        "lr": lr,
        "seconds": round(time.perf_counter() - t0, 3),
        "train_samples_per_s": round(n_train / max(t_train, 1e-9), 3),
    }
    record.history.append(row)
    record.epochs_done = epoch + 1
    improved = test_loss < record.best_loss
    if improved:
        record.best_loss, record.best_epoch, record.best_sigma = test_loss, epoch + 1, sigma
    rngs = gather_objects(rt, _rng_state(training.generator, rt))
    if rt.is_main:
        state = _checkpoint(run, data, training, record, rngs)
        metrics = metrics_text(record.history, metrics_columns(data.labels))
        commit_epoch(run.out, state, improved, metrics)
        sigmas = ", ".join(f"{v:.4f}" for v in sigma.values())
        names = "" if len(sigma) == 1 else f" ({', '.join(sigma)})"
        run.log(
            f"epoch {epoch + 1}/{config.epochs}: train loss {train_loss:.4f}, "
            f"test loss {test_loss:.4f}, sigma{names} {sigmas}"
            f"{' (best)' if improved else ''}, {row['train_samples_per_s']:.1f} samples/s"
        )


def _test_row(
    data: TrainingData, pred: np.ndarray, truth: np.ndarray
) -> tuple[float, dict[str, float], dict[str, float]]:
    """The test split's weighted MSE over normalised targets, sigma per label (label units),
    and the test columns of a ``metrics.csv`` row; ``pred``, ``truth`` (n, L) label units."""
    err = pred.astype(np.float64) - truth.astype(np.float64)
    scale, weights = np.asarray(data.targets.scale), np.asarray(data.targets.weights)
    mse = [float(np.mean((err[:, c] / scale[c]) ** 2)) for c in range(len(data.labels))]
    test_loss = float(np.sum(np.asarray(mse) * weights) / np.sum(weights))
    sigma = {k: float(np.std(err[:, c])) for c, k in enumerate(data.labels)}
    mae = {k: float(np.mean(np.abs(err[:, c]))) for c, k in enumerate(data.labels)}
    if len(data.labels) == 1:
        (k,) = data.labels
        return (
            test_loss,
            sigma,
            {"test_loss": test_loss, "test_sigma": sigma[k], "test_mae": mae[k]},
        )
    row = {"test_loss": test_loss}
    for k in data.labels:
        row[f"test_sigma_{k}"], row[f"test_mae_{k}"] = sigma[k], mae[k]
    return test_loss, sigma, row


def _checkpoint(
    run: _Run, data: TrainingData, training: _Training, record: _Record, rngs: list[Any]
) -> dict[str, Any]:
    """The stored fields of a checkpoint after the last epoch of ``record``."""
    epoch = record.epochs_done
    last_sigma = {
        k: record.history[-1]["test_sigma" if len(data.labels) == 1 else f"test_sigma_{k}"]
        for k in data.labels
    }
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "calq_version": calq_version,
        "model_spec": data.spec.to_dict(),
        "arch": data.spec.arch,
        "model": {k: v.detach().cpu() for k, v in training.model.state_dict().items()},
        "normalisation": training.norm.to_dict(),
        "parameters": training.parameters,
        "optimizer": training.optimizer.state_dict(),
        "scheduler": training.scheduler.state_dict(),
        "scaler": training.scaler.state_dict() if run.rt.amp else {},
        "epoch": epoch,
        "config": run.config.to_dict(),
        "data": data.meta,
        "rng": rngs,
        "history": record.history,
        "best_test_loss": record.best_loss,
        "best_epoch": record.best_epoch,
        "best_sigma": record.best_sigma,
        "test_loss": record.history[-1]["test_loss"],
        "labels": list(data.labels),
        "label_thresholds": dict(zip(data.labels, data.targets.scale, strict=True)),
        "tolerances": {k: run.config.tolerance(k) for k in data.labels},
        "sigma": last_sigma,
        "sigma_source": f"fit: test split after epoch {epoch}",
        "world_size": run.rt.world_size,
    }


def _rng_state(generator: torch.Generator, rt: Runtime) -> dict[str, Any]:
    """The global torch, augmentation and (on CUDA) device RNG states, on CPU."""
    state = {"torch": torch.get_rng_state(), "augment": generator.get_state()}
    if rt.device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(rt.device)
    return {k: v.cpu() for k, v in state.items()}


def _set_rng_state(state: dict[str, Any], generator: torch.Generator, rt: Runtime) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["augment"])
    if rt.device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], rt.device)
