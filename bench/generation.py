"""Sections 1 (generation) and 3 (memory): calq's generator end to end against the naive
reference loop, and the peak RSS of its workers."""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2

from bench.common import KITTI_ROOT, SIZES, pipeline_config

if TYPE_CHECKING:
    from calq_datagen.geometry.calibration import StereoCalibration
    from calq_datagen.run.config import PipelineConfig


def naive_reference(
    frames: list[Any], calib: StereoCalibration, config: PipelineConfig, n: int
) -> float:
    """Samples per second of the plain loop: full-resolution maps + remap of both images, crop,
    resize, WODE; frames decoded beforehand (no I/O)."""
    import numpy as np

    from calq_datagen.geometry.rectify import RectificationSpec
    from calq_datagen.geometry.sample import make_sample
    from calq_datagen.run.plan import disturbance_for

    images = [f.load() for f in frames]
    d_thr = np.asarray(config.d_thr_vector)
    spec = RectificationSpec(config.output_size, config.alpha, "reference")
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    for k in range(n):
        left, right = images[k % len(images)]
        d = disturbance_for(config.seed, k, config.d_thr_vector, config.range_factor)
        make_sample(left, right, calib, d, d_thr, spec)
    return n / (time.perf_counter() - t0)


def generator_rate(
    config: PipelineConfig, frames: list[Any], workers: int, tmp: Path
) -> tuple[float, Any]:
    """Samples per second of ``generate`` with ``workers`` processes, and its result."""
    from calq_datagen.run.generate import RunOptions, generate

    out = tmp / f"gen-{workers}"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    result = generate(config, out, RunOptions(workers=workers), frames=frames)
    seconds = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    return result.totals["all"] / seconds, result


def _rate(run: tuple[float, Any]) -> float:
    return run[0]


def _split_with_train(frames: list[Any], n_train: int) -> dict[str, Any]:
    """The first split (ratio 0.6, seed 0, 1, ...) that puts ``n_train`` of ``frames`` in train."""
    from calq_datagen.sources import split_frames

    for seed in range(1000):
        if len(split_frames(frames, ratio=0.6, seed=seed)["train"]) == n_train:
            return {"ratio": 0.6, "seed": seed}
    raise RuntimeError(f"no split seed gives {n_train} training frames of {len(frames)}")


def _generation_row(
    label: str,
    size_name: str,
    size: tuple[int, int],
    base: PipelineConfig,
    frames: list[Any],
    tmp: Path,
) -> dict[str, Any]:
    """One row of section 1 at output ``size`` (w, h): the naive loop over one frame's worth of
    samples, calq with 1 and with 2 workers over the whole of ``base``."""
    cfg = base.replace(output_size=list(size))
    n_ref = cfg.samples_per_frame
    ref = max(naive_reference(frames, frames[0].calibration, cfg, n_ref) for _ in range(2))
    # One untimed run first: loky keeps its workers between calls, so the timed runs
    # measure generation, not process start-up.
    generator_rate(cfg, frames, 2, tmp)
    g1, r1 = max((generator_rate(cfg, frames, 1, tmp) for _ in range(2)), key=_rate)
    g2, _ = max((generator_rate(cfg, frames, 2, tmp) for _ in range(2)), key=_rate)
    return {
        "sequence": label,
        "size": f"{size_name} {size[0]}x{size[1]}",
        "samples": r1.totals["all"],
        "naive_samples": n_ref,
        "naive_sps": ref,
        "gen1_sps": g1,
        "gen2_sps": g2,
        "gen1_vs_naive": g1 / ref,
        "gen2_vs_gen1": g2 / g1,
    }


def drift_row(base: PipelineConfig, frames: list[Any], tmp: Path) -> dict[str, Any]:
    """Drift geometry against paper geometry: samples/s of one worker, the same frames and
    recipe at the synthetic default's output size, run back to back (best of two each)."""
    cfg = base.replace(output_size=[696, 256])
    generator_rate(cfg, frames, 1, tmp)  # untimed: worker start-up, synthetic depth caches
    paper = max(generator_rate(cfg, frames, 1, tmp)[0] for _ in range(2))
    drift_cfg = cfg.replace(geometry="drift")
    generator_rate(drift_cfg, frames, 1, tmp)  # untimed: the drift plan (fixed crop) per worker
    drift = max(generator_rate(drift_cfg, frames, 1, tmp)[0] for _ in range(2))
    return {"paper_sps": paper, "drift_sps": drift, "drift_vs_paper": drift / paper}


def bench_generation(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames

    rows = []
    drift: dict[str, Any] = {}
    sequences: list[tuple[str, str, Path | None]] = []
    if KITTI_ROOT.is_dir():
        sequences.append(("KITTI 0048 raw", "kitti_0926", KITTI_ROOT))
    sequences.append(("synthetic", "synthetic", None))
    # The method's use: many disturbed samples from each of a few real frames. One shard per
    # frame and split (train, test, and seen = train frames with fresh disturbances): 5 frames
    # split 3 train / 2 test give 8 equal shards, so that 2 workers get equal work, and each
    # frame's PNGs are decoded once per shard, as in a pipeline whose shard size is a multiple
    # of its samples per frame.
    n_frames = 5
    per_frame = 16 if quick else 64
    for label, pipeline, root in sequences:
        base = pipeline_config(
            pipeline,
            root,
            samples_per_frame=per_frame,
            seen_samples_per_frame=per_frame,
            samples_per_shard=per_frame,
        )
        # the recipe of the earlier benchmarks: WODE only, no drift split (the synthetic
        # pipeline now ships the harm labels and a drift split)
        base = base.replace(labels=("wode",), drift_split=None)
        frames = list(open_frames(base).frames)[:n_frames]
        base = base.replace(split=_split_with_train(frames, 3))
        for size_name, size in SIZES.items():
            rows.append(_generation_row(label, size_name, size, base, frames, tmp))
            print(f"  generation {label} {size_name}: {rows[-1]}", file=sys.stderr)
        if pipeline == "synthetic":
            drift = drift_row(base, frames, tmp)
            print(f"  generation drift vs paper: {drift}", file=sys.stderr)
    return {"rows": rows, "drift": drift}


def bench_memory(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames

    base = pipeline_config("synthetic", None, seen_samples_per_frame=0, samples_per_shard=32)
    frames = list(open_frames(base).frames)[:4]
    rows: list[dict[str, Any]] = []
    for factor in (1, 4):
        cfg = base.replace(samples_per_frame=(8 if quick else 16) * factor)
        _, result = generator_rate(cfg, frames, 2, tmp)
        rows.append(
            {"factor": factor, "samples": result.totals["all"], "peak_rss_mb": result.peak_rss_mb}
        )
        print(f"  memory {factor}x: {rows[-1]}", file=sys.stderr)
    rows[1]["growth"] = rows[1]["peak_rss_mb"] / rows[0]["peak_rss_mb"] - 1.0
    return {"rows": rows}
