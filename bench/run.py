"""``make bench``: measure calq and rewrite BENCHMARKS.md.

Every comparison is a ratio of two numbers measured in the same run on the same frames, since
this machine's absolute speed drifts. Sections:

1. generation: the naive reference loop against calq's generator end to end (HDF5 included),
   1 and 2 workers, on the real KITTI drive 0048 raw frames and the synthetic sequence, at full,
   half and quarter output size;
2. reading: calq's Dataset/DataLoader (0, 1, 2 workers) against a raw h5py read of the same
   arrays, per compression;
3. memory: peak RSS per worker at 1x and 4x the number of samples;
4. training step throughput on CPU (and CUDA when present);
5. smaller figures the issues name: crop search, synthetic rendering, the 31-step sweep.

Long documented runs (training to convergence, the ORB-SLAM3 trials) are written by
``bench/long.py`` into ``bench/long_results.json``; this script copies them into the report.

Usage: ``python -m bench.run [--out BENCHMARKS.md] [--quick]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = (REPO / ".." / "shared" / "data").resolve()
KITTI_ROOT = SHARED / "kitti"
LONG_RESULTS = REPO / "bench" / "long_results.json"
FULL = (1392, 512)
SIZES = {"full": FULL, "half": (696, 256), "quarter": (348, 128)}


# -- helpers ----------------------------------------------------------------------------------


def machine() -> dict[str, str]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import h5py
    import torch

    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "h5py": h5py.__version__,
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none",
    }


def best_of(fn: Callable[[], float], repeats: int = 3) -> float:
    """The fastest of ``repeats`` timings of ``fn`` (seconds); the least disturbed run."""
    return min(fn() for _ in range(repeats))


def _config(name: str, data_root: Path | None, **overrides: Any):
    from calq_datagen.run.config import load_config

    return load_config(name, data_root=data_root, overrides=overrides)


# -- 1. generation ----------------------------------------------------------------------------


def naive_reference(frames: list, calib, config, n: int) -> float:
    """Samples per second of the plain loop: full-resolution maps + remap of both images, crop,
    resize, WODE; frames decoded beforehand (no I/O)."""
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
        d = disturbance_for(config.seed, k, d_thr, config.range_factor)
        make_sample(left, right, calib, d, d_thr, spec)
    return n / (time.perf_counter() - t0)


def generator_rate(config, frames: list, workers: int, tmp: Path) -> tuple[float, Any]:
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


def _split_with_train(frames: list, n_train: int) -> dict[str, Any]:
    """The first split (ratio 0.6, seed 0, 1, ...) that puts ``n_train`` of ``frames`` in train."""
    from calq_datagen.sources import split_frames

    for seed in range(1000):
        if len(split_frames(frames, ratio=0.6, seed=seed)["train"]) == n_train:
            return {"ratio": 0.6, "seed": seed}
    raise RuntimeError(f"no split seed gives {n_train} training frames of {len(frames)}")


def bench_generation(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames

    rows = []
    sequences = []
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
        base = _config(
            pipeline,
            root,
            samples_per_frame=per_frame,
            seen_samples_per_frame=per_frame,
            samples_per_shard=per_frame,
        )
        frames = list(open_frames(base).frames)[:n_frames]
        base = base.replace(split=_split_with_train(frames, 3))
        calib = frames[0].calibration
        for size_name, size in SIZES.items():
            cfg = base.replace(output_size=list(size))
            n_ref = per_frame
            ref = max(naive_reference(frames, calib, cfg, n_ref) for _ in range(2))
            # One untimed run first: loky keeps its workers between calls, so the timed runs
            # measure generation, not process start-up.
            generator_rate(cfg, frames, 2, tmp)
            g1, r1 = max((generator_rate(cfg, frames, 1, tmp) for _ in range(2)), key=_rate)
            g2, _ = max((generator_rate(cfg, frames, 2, tmp) for _ in range(2)), key=_rate)
            rows.append(
                {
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
            )
            print(f"  generation {label} {size_name}: {rows[-1]}", file=sys.stderr)
    return {"rows": rows}


# -- 2. reading -------------------------------------------------------------------------------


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
    from calq_train.data import LoaderSpec, make_loader

    loader = make_loader(root, LoaderSpec(batch_size, workers, shuffle=True), "train")
    best = 0.0
    for epoch in range(epochs + 1):
        loader.batch_sampler.sampler.set_epoch(epoch)
        n = 0
        t0 = time.perf_counter()
        for batch in loader:
            n += len(batch["wode"])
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


def bench_reading(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames
    from calq_datagen.run.generate import RunOptions, generate
    from calq_datagen.shards import shard_paths

    rows = []
    n_frames = 10
    per_frame = 40 if quick else 100
    base = _config(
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
        paths = shard_paths(out, "train")
        raw = max(_raw_h5py_rate(paths) for _ in range(4))
        n = sum(_count(p) for p in paths)
        row = {"compression": comp, "samples": n, "shards": len(paths), "raw_sps": raw}
        for w in (0, 1, 2):
            row[f"loader{w}_sps"] = _loader_rate(out, w, 32)
        row["loader2_vs_raw"] = row["loader2_sps"] / raw
        if comp == "none":
            row["fill_heap_sps"] = max(_batch_fill_rate(paths, False) for _ in range(3))
            row["fill_shm_sps"] = max(_batch_fill_rate(paths, True) for _ in range(3))
        row["mb_per_sample"] = sum(p.stat().st_size for p in paths) / n / 1e6
        rows.append(row)
        shutil.rmtree(out, ignore_errors=True)
        print(f"  reading {comp}: {row}", file=sys.stderr)
    return {"rows": rows, "size": "696x256"}


def _count(path: Path) -> int:
    from calq_datagen.shards import ShardReader

    with ShardReader(path) as r:
        return len(r)


# -- 3. memory --------------------------------------------------------------------------------


def bench_memory(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.run.frames import open_frames

    base = _config("synthetic", None, seen_samples_per_frame=0, samples_per_shard=32)
    frames = list(open_frames(base).frames)[:4]
    rows = []
    for factor in (1, 4):
        cfg = base.replace(samples_per_frame=(8 if quick else 16) * factor)
        _, result = generator_rate(cfg, frames, 2, tmp)
        rows.append(
            {"factor": factor, "samples": result.totals["all"], "peak_rss_mb": result.peak_rss_mb}
        )
        print(f"  memory {factor}x: {rows[-1]}", file=sys.stderr)
    rows[1]["growth"] = rows[1]["peak_rss_mb"] / rows[0]["peak_rss_mb"] - 1.0
    return {"rows": rows}


# -- 4. training ------------------------------------------------------------------------------


def bench_training(quick: bool, tmp: Path) -> dict[str, Any]:
    import torch

    from calq_train.loop import StepWorkload, benchmark_steps
    from calq_train.model import DEFAULT_INPUT_SIZE

    rows = []
    runs = [("cpu", DEFAULT_INPUT_SIZE, 8), ("cpu", SIZES["quarter"], 16)]
    if torch.cuda.is_available():
        runs += [("cuda", DEFAULT_INPUT_SIZE, 64), ("cuda", FULL, 32)]
    for device, size, bs in runs:
        steps = (3 if quick else 8) if device == "cpu" else 50
        sps = benchmark_steps(StepWorkload(size, bs), steps, device)
        name = torch.cuda.get_device_name(0) if device == "cuda" else platform.processor()
        rows.append(
            {
                "device": f"{device} ({name or platform.machine()})",
                "input_size": "x".join(map(str, size)),
                "batch_size": bs,
                "samples_per_s": sps,
            }
        )
        print(f"  training {device}: {rows[-1]}", file=sys.stderr)
    return {"rows": rows, "cuda": torch.cuda.is_available()}


# -- 5. smaller figures -----------------------------------------------------------------------


def bench_misc(quick: bool, tmp: Path) -> dict[str, Any]:
    from calq_datagen.geometry.crop import largest_common_rect
    from calq_datagen.geometry.disturbance import apply_disturbance
    from calq_datagen.geometry.maps import rectification_maps, validity_mask
    from calq_datagen.geometry.transforms import stereo_rectify
    from calq_datagen.synthetic import StereoRenderer, default_calibration

    calib = default_calibration()
    d = np.array([0.02, -0.03, 0.04, 0.05, -0.04, 0.03])
    dc = apply_disturbance(calib, d)
    rect = stereo_rectify(dc)
    (ml, mr) = rectification_maps(dc, rect)
    masks = (validity_mask(*ml, calib.image_size), validity_mask(*mr, calib.image_size))
    reps = 20

    def crop_once() -> float:
        t0 = time.perf_counter()
        for _ in range(reps):
            largest_common_rect(masks[0], masks[1], calib.image_size)
        return (time.perf_counter() - t0) / reps

    crop_ms = best_of(crop_once) * 1e3
    renderer = StereoRenderer(calib, seed=0)
    renderer.render_pair(0)  # rays and scene built once, as in a sequence render

    def render_once() -> float:
        t0 = time.perf_counter()
        renderer.render_pair(3)
        return time.perf_counter() - t0

    render_s = best_of(render_once, 2)
    out: dict[str, Any] = {"crop_ms": crop_ms, "render_pair_s": render_s}
    if KITTI_ROOT.is_dir() and not quick:
        from calq_common.images import read_image
        from calq_datagen.analysis.sweep import SweepSpec, sweep
        from calq_datagen.formats import load_calibration

        date = KITTI_ROOT / "2011_09_26"
        drive = date / "2011_09_26_drive_0048_extract"
        kc = load_calibration(date / "calib_cam_to_cam.txt")
        left = read_image(drive / "image_02" / "data" / "0000000005.png")
        right = read_image(drive / "image_03" / "data" / "0000000005.png")
        result = sweep(left, right, kc, 0.05, SweepSpec(steps=31, range_factor=1.5), workers=2)
        out["sweep31_kitti_s"] = result.seconds
        out["sweep31_kitti_cpu_s"] = result.cpu_seconds
    print(f"  misc: {out}", file=sys.stderr)
    return out


# -- report -----------------------------------------------------------------------------------


def _table(rows: list[dict[str, Any]], cols: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for key, _, fmt in cols:
            v = r.get(key, "")
            cells.append(format(v, fmt) if isinstance(v, int | float) and fmt else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _reading_profile(rows: list[dict[str, Any]]) -> list[str]:
    row = next((r for r in rows if "fill_shm_sps" in r), None)
    if row is None:
        return []
    lines = [
        "Where the time goes (uncompressed, same run): one process filling 32-sample batches "
        f"straight from the files reaches {row['fill_heap_sps']:.0f} samples/s into heap "
        f"memory but {row['fill_shm_sps']:.0f} samples/s into fresh shared memory, which is "
        "how a torch DataLoader worker must hand a batch to the main process (a new shared "
        "segment per batch; its pages are allocated, zeroed and freed again every batch, about "
        f"{1e3 / row['fill_shm_sps'] - 1e3 / row['fill_heap_sps']:.2f} ms per "
        f"{row['mb_per_sample']:.1f} MB sample). The in-process loader (`loader 0`, "
        f"{row['loader0_sps'] / row['raw_sps']:.0%} of raw h5py) needs no shared memory and "
        "`preadv`s each image chunk straight into the batch; the worker loaders are bound by "
        "the shared-memory cost plus the main process's share of the 2 cores.",
        "",
    ]
    if row["loader2_vs_raw"] < 0.8:
        lines[-2] += (
            " What would reach 80 % with workers: recycling a pool of shared batch buffers "
            "between the workers and the main process (a release protocol torch's DataLoader "
            "does not have), or huge pages for shared memory (this kernel's "
            "`shmem_enabled` is `never`). With uncompressed shards at the network's input "
            "size, `--workers 0` is the fastest reader here; workers pay off when the loader "
            "resizes or decompresses."
        )
    return lines


def render(results: dict[str, Any], command: str) -> str:
    m = results["machine"]
    g, rd, mem, tr, misc = (
        results[k] for k in ("generation", "reading", "memory", "training", "misc")
    )
    parts = [
        "# calq benchmarks",
        "",
        f"Written by `{command}` on {results['date']} (this file is rewritten by `make bench`).",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}, "
        f"OpenCV {m['opencv']}, h5py {m['h5py']}, torch {m['torch']}, CUDA device: {m['cuda']}.",
        "",
        "Ratios compare numbers measured in the same run on the same frames; absolute speeds on "
        "this shared machine drift between runs. Each figure is the best of two or three runs.",
        "",
        "## 1. Generation (samples per second)",
        "",
        "`naive`: plain loop of full-resolution `initUndistortRectifyMap` + `remap` of both "
        "images, validity crop, `resize`, WODE; frames decoded beforehand, no I/O. `calq N`: "
        "`calq_datagen.run.generate.generate` end to end with N worker processes, reading the PNGs "
        "and writing the HDF5 shards and manifest (fast path). Targets: calq 1 >= 1.0x naive at "
        "full size, >= 3x at half size; calq 2 >= 1.8x calq 1.",
        "",
        _table(
            g["rows"],
            [
                ("sequence", "sequence", ""),
                ("size", "output size", ""),
                ("samples", "samples", "d"),
                ("naive_sps", "naive", ".2f"),
                ("gen1_sps", "calq 1", ".2f"),
                ("gen2_sps", "calq 2", ".2f"),
                ("gen1_vs_naive", "calq 1 / naive", ".2f"),
                ("gen2_vs_gen1", "calq 2 / calq 1", ".2f"),
            ],
        ),
        "",
        f"## 2. Reading ({rd['size']}, samples per second)",
        "",
        "`raw h5py`: `left[i]`, `right[i]` for every sample, one process. `loader N`: the calq "
        "`DataLoader` (batch 32, shuffled, uint8 tensors) with N workers. Targets: loader 2 >= "
        "1500 samples/s and >= 80 % of raw h5py.",
        "",
        _table(
            rd["rows"],
            [
                ("compression", "compression", ""),
                ("samples", "samples", "d"),
                ("raw_sps", "raw h5py", ".0f"),
                ("loader0_sps", "loader 0", ".0f"),
                ("loader1_sps", "loader 1", ".0f"),
                ("loader2_sps", "loader 2", ".0f"),
                ("loader2_vs_raw", "loader 2 / raw", ".2f"),
                ("mb_per_sample", "MB per sample", ".2f"),
            ],
        ),
        "",
        *_reading_profile(rd["rows"]),
        "## 3. Memory (peak RSS per generator worker)",
        "",
        "Target: flat within 10 % from 1x to 4x the samples.",
        "",
        _table(
            mem["rows"],
            [
                ("factor", "samples factor", "d"),
                ("samples", "samples", "d"),
                ("peak_rss_mb", "peak RSS per worker (MB)", ".1f"),
                ("growth", "growth", "+.1%"),
            ],
        ),
        "",
        "## 4. Training step throughput",
        "",
        "`calq_train.loop.benchmark_steps`: forward, MSE, backward and Adam step on batches "
        "already in memory (no loading), after two warm-up steps; the default input size is "
        "the synthetic default's shard size."
        + (
            ""
            if tr.get("cuda")
            else " No GPU on this machine, and none was lent to the session that ran this: "
            "the CUDA rows (AMP, channels-last) appear when `make bench` runs where "
            "`torch.cuda.is_available()`."
        ),
        "",
        _table(
            tr["rows"],
            [
                ("device", "device", ""),
                ("input_size", "input size", ""),
                ("batch_size", "batch", "d"),
                ("samples_per_s", "samples/s (forward+backward+step)", ".1f"),
            ],
        ),
        "",
        "## 5. Other figures",
        "",
        f"- Validity crop search at 1392x512 (both masks): {misc['crop_ms']:.2f} ms.",
        f"- Synthetic rendering, one 1392x512 pair (one process): {misc['render_pair_s']:.2f} s.",
    ]
    if "sweep31_kitti_s" in misc:
        parts.append(
            f"- `calq-datagen sweep` with 31 steps on a KITTI raw pair, 2 workers: "
            f"{misc['sweep31_kitti_s']:.1f} s wall, {misc['sweep31_kitti_cpu_s']:.1f} s CPU "
            "(target: under 180 s)."
        )
    parts.append("")
    if LONG_RESULTS.is_file():
        long = json.loads(LONG_RESULTS.read_text())
        parts += ["## 6. Long documented runs (`python -m bench.long`)", ""]
        parts += long.get("markdown", [])
    return "\n".join(parts) + "\n"


SECTIONS: dict[str, Callable[[bool, Path], dict[str, Any]]] = {
    "generation": bench_generation,
    "reading": bench_reading,
    "memory": bench_memory,
    "training": bench_training,
    "misc": bench_misc,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    ap.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    ap.add_argument(
        "--only",
        choices=list(SECTIONS),
        action="append",
        help="rerun these sections; the others come from bench/last_results.json",
    )
    ap.add_argument(
        "--render",
        action="store_true",
        help="measure nothing: rewrite the report from bench/last_results.json and the long runs",
    )
    args = ap.parse_args(argv)
    command = "make bench" if not args.quick else "python -m bench.run --quick"
    last = REPO / "bench" / "last_results.json"
    if args.render:
        results = json.loads(last.read_text())
        _write_report(Path(args.out), render(results, results.get("command", command)))
        return 0
    results: dict[str, Any] = {}
    if args.only:
        results = json.loads(last.read_text()) if last.is_file() else {}
        command += " (sections " + ", ".join(args.only) + " rerun with --only)"
    results["machine"] = machine()
    results["date"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    with tempfile.TemporaryDirectory(prefix="calq-bench-") as tmpdir:
        tmp = Path(tmpdir)
        for name, bench in SECTIONS.items():
            if args.only and name not in args.only:
                continue
            print(f"{name} ...", file=sys.stderr)
            results[name] = bench(args.quick, tmp)
    results["command"] = command
    text = render(results, command)
    _write_report(Path(args.out), text)
    last.write_text(json.dumps(results, indent=1, default=str))
    print(text)
    return 0


def _write_report(out: Path, text: str) -> None:
    tmp_out = out.with_name(out.name + ".tmp")
    tmp_out.write_text(text)
    os.replace(tmp_out, out)


if __name__ == "__main__":
    sys.exit(main())
