"""Issue 27 section 4: the loader with recycled shared batch buffers against torch's loader and
a raw h5py read of the same train shards, alternating in one run (BENCHMARKS section 2's
setting: 696x256, batch 32, shuffled, 2 workers).

``python -m bench.reading_buffers [--root DIR] [--compressions none,lzf,blosc-lz4]
[--rounds N] [--json PATH]``: each compression's shards are generated as section 2 makes them
(10 synthetic frames, 100 samples each, 70 % train) into a scratch folder (``--root`` reads an
existing uncompressed dataset instead). Both loaders are built once (persistent workers) and
warmed by one untimed epoch; then every round times, in a rotating order, one raw pass, one
torch epoch and one recycled epoch, and (uncompressed) the two in-process batch fills of
section 2 (32-sample batches into heap memory and into fresh shared memory). Rates are
samples per second; ratios are taken within each round, then their median. Writes nothing
but ``--json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.common import SIZES, pipeline_config
from bench.reading import _batch_fill_rate, _compressions, _raw_h5py_rate

VARIANTS = ("raw", "torch", "recycled")


def _make_shards(comp: str, out: Path) -> Path:
    """Section 2's dataset (10 synthetic frames, 100 samples each, 70 % train) in ``out``."""
    from calq_datagen.run.frames import open_frames
    from calq_datagen.run.generate import RunOptions, generate

    base = pipeline_config(
        "synthetic",
        None,
        samples_per_frame=100,
        seen_samples_per_frame=0,
        output_size=list(SIZES["half"]),
        samples_per_shard=100,
        split={"ratio": 0.7, "seed": 0},
    )
    frames = list(open_frames(base).frames)[:10]
    generate(base.replace(compression=comp), out, RunOptions(workers=2), frames=frames)
    return out


def _epoch_rate(loader: Any, epoch: int) -> float:
    """Samples per second of one epoch of ``loader`` (reshuffled for ``epoch``)."""
    loader.batch_sampler.sampler.set_epoch(epoch)
    n = 0
    t0 = time.perf_counter()
    for batch in loader:
        n += len(batch["target"])
    return n / (time.perf_counter() - t0)


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def measure(
    root: Path, rounds: int, fills: bool = True, workers: int = 2, batch: int = 32
) -> dict[str, Any]:
    """The alternating rounds on the train split of ``root``: every rate and ratio (the batch
    fills with ``fills``)."""
    from calq_datagen.shards import shard_paths
    from calq_train.data import ShardDataset
    from calq_train.loader import LoaderSpec, make_loader

    paths = shard_paths(root, "train")
    ds = ShardDataset(root, "train")
    loaders = {
        v: make_loader(ds, LoaderSpec(batch, workers, shuffle=True, buffers=v))
        for v in ("torch", "recycled")
    }
    for loader in loaders.values():
        _epoch_rate(loader, 0)  # workers started, files open, page cache warm
    timed: dict[str, Callable[[int], float]] = {
        "raw": lambda e: _raw_h5py_rate(paths),
        "torch": lambda e: _epoch_rate(loaders["torch"], e),
        "recycled": lambda e: _epoch_rate(loaders["recycled"], e),
    }
    fill_keys = ("fill_heap", "fill_shm") if fills else ()
    rates: dict[str, list[float]] = {v: [] for v in (*VARIANTS, *fill_keys)}
    for r in range(rounds):
        for k in range(len(VARIANTS)):
            v = VARIANTS[(r + k) % len(VARIANTS)]
            rates[v].append(timed[v](r + 1))
        for key in fill_keys:
            rates[key].append(_batch_fill_rate(paths, key == "fill_shm", batch))
        print(f"    round {r + 1}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in rates.items()))
    for loader in loaders.values():
        getattr(loader, "close", lambda: None)()
    ratios = {
        "torch_vs_raw": [t / w for t, w in zip(rates["torch"], rates["raw"], strict=True)],
        "recycled_vs_raw": [t / w for t, w in zip(rates["recycled"], rates["raw"], strict=True)],
        "recycled_vs_torch": [
            a / b for a, b in zip(rates["recycled"], rates["torch"], strict=True)
        ],
    }
    return {
        "samples": len(ds),
        "mb_per_sample": sum(p.stat().st_size for p in paths) / len(ds) / 1e6,
        "rates": {k: _spread(v) | {"all": v} for k, v in rates.items()},
        "ratios": {k: _spread(v) | {"all": v} for k, v in ratios.items()},
    }


def _table(results: dict[str, Any]) -> str:
    head = (
        "| compression | samples | raw h5py | torch 2 | recycled 2 | torch / raw | "
        "recycled / raw | recycled / torch |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    )
    rows = [head]
    for comp, res in results.items():
        r, q = res["rates"], res["ratios"]

        def cell(d: dict[str, float], fmt: str) -> str:
            return f"{d['median']:{fmt}} ({d['min']:{fmt}}-{d['max']:{fmt}})"

        rows.append(
            f"| {comp} | {res['samples']} | {cell(r['raw'], '.0f')} | {cell(r['torch'], '.0f')} "
            f"| {cell(r['recycled'], '.0f')} | {cell(q['torch_vs_raw'], '.2f')} "
            f"| {cell(q['recycled_vs_raw'], '.2f')} | {cell(q['recycled_vs_torch'], '.2f')} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.reading_buffers", description=__doc__)
    ap.add_argument("--root", type=Path, help="an existing uncompressed dataset folder")
    ap.add_argument("--compressions", default="none", help="comma-separated, or 'all'")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    comps = _compressions() if args.compressions == "all" else args.compressions.split(",")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="calq-rb-") as tmp:
        for comp in comps:
            if comp == "none" and args.root is not None:
                root = args.root
            else:
                root = _make_shards(comp, Path(tmp) / comp)
            print(f"  {comp}: {root}", file=sys.stderr)
            rounds = args.rounds if comp == "none" else max(2, args.rounds // 2)
            results[comp] = measure(root, rounds, fills=comp == "none")
    print(_table(results))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
