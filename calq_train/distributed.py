"""Where a process trains: the device, and its place in a DistributedDataParallel job.

Launch with ``torchrun``: with ``WORLD_SIZE > 1`` in the environment, :func:`runtime` joins
the process group (NCCL on CUDA, gloo on CPU) and leaves it again at the end. Every
collective of calq_train goes through the helpers here, which are no-ops for one process.
On CUDA, automatic mixed precision and pinned host memory are on unless the config says no.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from calq_common.errors import ConfigError
from calq_train.config import TrainConfig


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


@contextmanager
def runtime(config: TrainConfig) -> Iterator[Runtime]:
    """The runtime of this process (from ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``); joins the
    process group when there are several processes and none is joined yet, and ends it on exit
    only when it joined it here."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(config.device, local)
    started = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        started = True
    try:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        cuda = device.type == "cuda"
        amp = cuda if config.amp is None else (config.amp and cuda)
        pin = cuda if config.pin_memory is None else (config.pin_memory and cuda)
        yield Runtime(device, rank, world, amp, pin)
    finally:
        if started:
            dist.destroy_process_group()


def all_reduce_sum(rt: Runtime, *tensors: torch.Tensor) -> None:
    """Sum each tensor over all processes, in place."""
    if rt.distributed:
        for t in tensors:
            dist.all_reduce(t)


def gather_objects(rt: Runtime, obj: Any) -> list[Any]:
    """Every process's ``obj`` (picklable), in rank order; ``[obj]`` for one process."""
    if not rt.distributed:
        return [obj]
    parts: list[Any] = [None] * rt.world_size
    dist.all_gather_object(parts, obj)
    return parts


def gather_predictions(
    rt: Runtime, pos: np.ndarray, pred: np.ndarray, truth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """All processes' (pred, truth), each (n,), ordered by sample position ``pos`` (n,)."""
    if rt.distributed:
        positions, preds, truths = zip(*gather_objects(rt, (pos, pred, truth)), strict=True)
        pos, pred, truth = (np.concatenate(x) for x in (positions, preds, truths))
    order = np.argsort(pos, kind="stable")
    return pred[order], truth[order]


def barrier(rt: Runtime) -> None:
    """Wait for every process (nothing to wait for with one)."""
    if rt.distributed:
        dist.barrier()
