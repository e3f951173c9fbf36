"""Batches of training data: the epoch-shuffled sampler (optionally mixing several datasets
by weight), the ``DataLoader`` of whole batches, and a batch's move to the device.

Above :mod:`calq_train.data`: the dataset reads samples, this module decides which samples
form a batch, in which order, in which process (in this one, in torch's workers, or in the
recycled buffers of :mod:`calq_train.ringloader`).

Mixing (:class:`Mix`, fit on several datasets): the train split of a union of datasets is drawn
by weight. A dataset of weight ``w`` has each of its samples drawn ``w`` times as often as a
dataset of weight 1, so its expected share of an epoch is ``w n / sum(w_j n_j)`` (``n`` its
train samples); an epoch keeps the union's length. Equal weights (one dataset included) draw
the plain shuffled permutation of before, sample for sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler

from calq_common.errors import ShardError
from calq_train.data import ShardDataset, collate_batch
from calq_train.ringloader import RingLoader


@dataclass(frozen=True)
class Mix:
    """How a dataset made of consecutive parts is drawn: ``sizes`` (items per part, in item
    order) and ``weights`` (the per-sample drawing rate of each part, positive)."""

    sizes: tuple[int, ...]
    weights: tuple[float, ...]

    @property
    def uniform(self) -> bool:
        """Every sample equally likely: the plain permutation."""
        return len(set(self.weights)) <= 1

    def counts(self, n: int) -> list[int]:
        """Items of each part among ``n`` draws: ``n w_i s_i / sum(w s)`` rounded by largest
        remainder (they sum to ``n``)."""
        mass = [w * s for w, s in zip(self.weights, self.sizes, strict=True)]
        exact = [n * m / sum(mass) for m in mass]
        out = [math.floor(x) for x in exact]
        by_remainder = sorted(range(len(exact)), key=lambda i: out[i] - exact[i])
        for i in by_remainder[: n - sum(out)]:
            out[i] += 1
        return out


def mixed_order(mix: Mix, generator: torch.Generator) -> list[int]:
    """One epoch's item order under ``mix``: each part's count (:meth:`Mix.counts` of the
    union's length) taken from fresh permutations of the part, repeated when the count exceeds
    it, then all shuffled together."""
    picks, start = [], 0
    for size, count in zip(mix.sizes, mix.counts(sum(mix.sizes)), strict=True):
        rounds = [torch.randperm(size, generator=generator) for _ in range(-(-count // size))]
        if rounds:
            picks.append(torch.cat(rounds)[:count] + start)
        start += size
    order = torch.cat(picks)
    return order[torch.randperm(order.numel(), generator=generator)].tolist()


class EpochShuffleSampler(Sampler[int]):
    """Item order for one process of ``world_size``, reshuffled per epoch from ``seed``.

    With ``shuffle`` the order is ``torch.randperm(n)`` seeded with ``seed + epoch``; process
    ``rank`` takes every ``world_size``-th item starting at ``rank``. With ``pad`` the order is
    padded (by wrapping) to a multiple of ``world_size`` so that every process runs the same
    number of steps, as DDP needs; without it the items are split exactly (evaluation).
    The order depends on nothing but (seed, epoch, rank, world size), so a resumed run sees
    the same batches as an uninterrupted one. With a ``mix`` of unequal weights a shuffled
    order is drawn by weight (:func:`mixed_order`; the module's docstring).
    """

    def __init__(
        self,
        n: int,
        *,
        shuffle: bool,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        pad: bool = True,
        mix: Mix | None = None,
    ):
        self.n, self.shuffle, self.seed = int(n), bool(shuffle), int(seed)
        self.rank, self.world_size, self.pad = int(rank), int(world_size), bool(pad)
        self.mix = mix
        if mix is not None and sum(mix.sizes) != self.n:
            raise ValueError(f"mix of {sum(mix.sizes)} items for a sampler of {self.n}")
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _order(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            if self.mix is not None and not self.mix.uniform:
                order = mixed_order(self.mix, g)
            else:
                order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        if self.pad and self.world_size > 1 and self.n % self.world_size:
            extra = self.world_size - self.n % self.world_size
            order += (order * (extra // max(self.n, 1) + 1))[:extra]
        return order[self.rank :: self.world_size]

    def __iter__(self):
        return iter(self._order())

    def __len__(self) -> int:
        if self.pad and self.world_size > 1:
            return math.ceil(self.n / self.world_size)
        return len(range(self.rank, self.n, self.world_size))


@dataclass(frozen=True)
class LoaderSpec:
    """How a split is batched and read: pairs per batch, worker processes (0: in this
    process), shuffled (by ``seed`` and the epoch) or in order, padded to a multiple of the
    world size (every process gets as many items), pinned host memory, the last short batch
    dropped, batches prefetched per worker, and how worker batches reach this process:
    ``buffers`` ``"recycled"`` (a pool of shared buffers the workers fill in place,
    :mod:`calq_train.ringloader`; its batches' images stay valid while referred to) or
    ``"torch"`` (torch's ``DataLoader``, a fresh shared segment per batch). Without workers,
    with pinned memory, or for a dataset without ``image_shape`` the loader is torch's."""

    batch_size: int
    workers: int = 2
    shuffle: bool = False
    seed: int = 0
    pad: bool = True
    pin_memory: bool = False
    drop_last: bool = False
    prefetch_factor: int = 2
    buffers: str = "recycled"


BUFFERS = ("recycled", "torch")


def make_loader(
    source: Dataset | str | Path,
    spec: LoaderSpec,
    split: str | None = None,
    *,
    rank: int = 0,
    world_size: int = 1,
) -> DataLoader:
    """A ``DataLoader`` of whole batches (dicts of tensors, see
    :class:`~calq_train.data.ShardDataset`) of
    every ``world_size``-th item from ``rank`` on.

    ``source`` is a batch-aware dataset (:class:`~calq_train.data.ShardDataset`, or a
    :class:`~calq_train.datasets.UnionDataset`, whose ``mix`` the shuffled order follows), or a
    dataset folder whose ``split`` is read at the shards' own size and channels. Workers are
    persistent; the loader's own generator seeds them, so iterating it never consumes the
    global torch RNG. Call ``loader.batch_sampler.sampler.set_epoch(e)`` before each epoch to
    reshuffle.
    """
    if isinstance(source, str | Path):
        if split is None:
            raise ShardError(f"{source}: make_loader needs a split for a dataset folder")
        source = ShardDataset(source, split)
    dataset: Any = source
    if spec.buffers not in BUFFERS:
        raise ValueError(f"buffers: expected one of {', '.join(BUFFERS)}, got {spec.buffers!r}")
    sampler = EpochShuffleSampler(
        len(dataset),
        shuffle=spec.shuffle,
        seed=spec.seed,
        rank=rank,
        world_size=world_size,
        pad=spec.pad,
        mix=getattr(dataset, "mix", None),
    )
    batches = BatchSampler(sampler, batch_size=spec.batch_size, drop_last=spec.drop_last)
    recycled = spec.buffers == "recycled" and not spec.pin_memory
    if spec.workers > 0 and recycled and hasattr(dataset, "image_shape"):
        args = (spec.batch_size, spec.workers, spec.prefetch_factor, spec.seed)
        return RingLoader(dataset, batches, *args)
    kwargs: dict[str, Any] = {}
    if spec.workers > 0:
        kwargs = {"persistent_workers": True, "prefetch_factor": spec.prefetch_factor}
    return DataLoader(
        dataset,
        batch_sampler=batches,
        num_workers=spec.workers,
        collate_fn=collate_batch,  # type: ignore[arg-type]  # batches, not lists of items
        pin_memory=spec.pin_memory,
        generator=torch.Generator().manual_seed(spec.seed),
        **kwargs,
    )


def to_device(
    batch: dict[str, torch.Tensor], device: torch.device, channels_last: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A loader batch on ``device``: left, right float32 (B, C, h, w) in pixel units 0..255
    (channels-last memory, as stored, unless ``channels_last`` is False), target (B, L) float32
    in label units."""
    out = []
    for key in ("left", "right"):
        x = batch[key].to(device, non_blocking=True).permute(0, 3, 1, 2).float()
        out.append(x if channels_last else x.contiguous())
    y = batch["target"].to(device, non_blocking=True).float()
    return out[0], out[1], y
