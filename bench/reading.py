"""Section 2 (reading): calq's Dataset/DataLoader (0, 1, 2 workers) against a raw h5py read of
the same arrays, per compression."""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import SIZES, pipeline_config


def _raw_h5py_rate(paths: list[Path]) -> float:
    import h5py

    n = 0
    t0 = time.perf_counter()
    for p in paths:
        with h5py.File(p, "r") as f:
            left, right = f["left"], f["right"]
            for i in range(len(left)):
                left[i]
                right[i]
                n += 1
    return n / (time.perf_counter() - t0)


def _loader_rate(root: Path, workers: int, batch_size: int, epochs: int = 3) -> float:
    """Best epoch of ``epochs`` after one untimed epoch (persistent workers started, files
    open, page cache warm), shuffled as in training."""
    from torch.utils.data import BatchSampler

    from calq_train.loader import EpochShuffleSampler, LoaderSpec, make_loader

    loader = make_loader(root, LoaderSpec(batch_size, workers, shuffle=True), "train")
    batches = loader.batch_sampler
    assert isinstance(batches, BatchSampler) and isinstance(batches.sampler, EpochShuffleSampler)
    best = 0.0
    for epoch in range(epochs + 1):
        batches.sampler.set_epoch(epoch)
        n = 0
        t0 = time.perf_counter()
        for batch in loader:
            n += len(batch["target"])
        if epoch:
            best = max(best, n / (time.perf_counter() - t0))
    return best


def _batch_fill_rate(paths: list[Path], shared: bool, batch: int = 32) -> float:
    """Samples per second of filling batches straight from the files (as a loader worker
    does) into fresh heap memory, or into fresh shared memory as a worker's batch must be."""
    import torch

    from calq_datagen.shards import ShardReader

    readers = [ShardReader(p) for p in paths]
    shape = (batch, *readers[0].image_shape)

    def buffer() -> np.ndarray:
        if not shared:
            return torch.empty(shape, dtype=torch.uint8).numpy()
        storage = torch.UntypedStorage._new_shared(int(np.prod(shape)))
        return torch.empty(0, dtype=torch.uint8).set_(storage).view(shape).numpy()

    n = 0
    t0 = time.perf_counter()
    for r in readers:
        for start in range(0, len(r) - batch + 1, batch):
            left, right = buffer(), buffer()
            for p in range(batch):
                r.read_pair_into(start + p, left[p], right[p])
            n += batch
    for r in readers:
        r.close()
    return n / (time.perf_counter() - t0)


def _compressions() -> list[str]:
    from calq_datagen.shards import COMPRESSIONS

    try:
        import hdf5plugin  # noqa: F401
    except ImportError:
        return [c for c in COMPRESSIONS if c != "blosc-lz4"]
    return list(COMPRESSIONS)


def _count(path: Path) -> int:
    from calq_datagen.shards import ShardReader

    with ShardReader(path) as r:
        return len(r)


def _reading_row(comp: str, out: Path) -> dict[str, Any]:
    """One row of section 2: the train shards in ``out`` (compression ``comp``) read raw, by the
    loader with 0, 1 and 2 workers, and (uncompressed) by the batch fill alone."""
    from calq_datagen.shards import shard_paths

    paths = shard_paths(out, "train")
    raw = max(_raw_h5py_rate(paths) for _ in range(4))
    n = sum(_count(p) for p in paths)
    row: dict[str, Any] = {"compression": comp, "samples": n, "shards": len(paths), "raw_sps": raw}
    for w in (0, 1, 2):
        row[f"loader{w}_sps"] = _loader_rate(out, w, 32)
    row["loader2_vs_raw"] = row["loader2_sps"] / raw
    if comp == "none":
        row["fill_heap_sps"] = max(_batch_fill_rate(paths, False) for _ in range(3))
        row["fill_shm_sps"] = max(_batch_fill_rate(paths, True) for _ in range(3))
    row["mb_per_sample"] = sum(p.stat().st_size for p in paths) / n / 1e6
    return row


def bench_reading(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames
    from calq_datagen.run.generate import RunOptions, generate

    rows = []
    n_frames = 10
    per_frame = 40 if quick else 100
    base = pipeline_config(
        "synthetic",
        None,
        samples_per_frame=per_frame,
        seen_samples_per_frame=0,
        output_size=list(SIZES["half"]),
        samples_per_shard=per_frame,
        split={"ratio": 0.7, "seed": 0},
    )
    frames = list(open_frames(base).frames)[:n_frames]
    for comp in _compressions():
        out = tmp / f"read-{comp}"
        generate(base.replace(compression=comp), out, RunOptions(workers=2), frames=frames)
        rows.append(_reading_row(comp, out))
        shutil.rmtree(out, ignore_errors=True)
        print(f"  reading {comp}: {rows[-1]}", file=sys.stderr)
    return {"rows": rows, "size": "696x256"}
