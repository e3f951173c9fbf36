"""BENCHMARKS.md from the results of the sections (as stored in bench/last_results.json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bench.common import COMPARE_RESULTS

# A table column: (row key, header, format spec; "" prints the value as it is).
Column = tuple[str, str, str]


def _table(rows: list[dict[str, Any]], cols: list[Column]) -> str:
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


def _header(results: dict[str, Any], command: str) -> list[str]:
    m = results["machine"]
    return [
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
    ]


def _generation(g: dict[str, Any]) -> list[str]:
    return [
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
        *_drift_row(g.get("drift")),
    ]


def _drift_row(d: dict[str, Any] | None) -> list[str]:
    """Issue 14's speed target: drift geometry at least as fast per worker as paper geometry."""
    if not d:
        return []
    return [
        "Drift geometry against paper geometry (synthetic, 696x256, 1 worker, the same 5 "
        "frames and recipe, WODE only, run back to back, best of two each; target: drift >= "
        f"1.0x paper): paper {d['paper_sps']:.1f}, drift {d['drift_sps']:.1f} samples/s, "
        f"{d['drift_vs_paper']:.2f}x.",
        "",
    ]


def _reading(rd: dict[str, Any]) -> list[str]:
    return [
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
    ]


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


def _memory(mem: dict[str, Any]) -> list[str]:
    return [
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
    ]


def _training(tr: dict[str, Any]) -> list[str]:
    return [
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
        *_archs(tr.get("archs", [])),
    ]


def _archs(rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return []
    return [
        "Per architecture (`--arch`), 348x128x3, one output: the training step as above and "
        "the no-grad eval forward (`bench/training.py`).",
        "",
        _table(
            rows,
            [
                ("arch", "arch", ""),
                ("device", "device", ""),
                ("batch_size", "batch", "d"),
                ("parameters", "parameters", ","),
                ("train_samples_per_s", "samples/s (train step)", ".1f"),
                ("infer_samples_per_s", "samples/s (inference)", ".1f"),
            ],
        ),
        "",
    ]


def _figures(misc: dict[str, Any]) -> list[str]:
    parts = [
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
    return parts


def _drift(drift: dict[str, Any] | None) -> list[str]:
    """Section 5b: the drift oracle and the per-sample costs (``bench/drift.py``)."""
    if not drift:
        return []
    c = drift["cost"]
    parts = [
        "## 5b. Drift geometry and harm labels (issues 14, 15)",
        "",
        "CPU time per sample at 696x256 from a 1392x512 synthetic pair, one process (best of "
        f"three rounds of 40): paper geometry (WODE) {c['paper_ms']:.2f} ms, drift geometry "
        f"(WODE and the harm labels, depth given) {c['drift_ms']:.2f} ms "
        f"({c['paper_ms'] / c['drift_ms']:.2f}x the paper's speed); the two harm labels alone "
        f"{c['harm_ms']:.3f} ms (target: at most 0.3 ms).",
        "",
    ]
    if drift.get("oracle"):
        parts += [
            "The oracle: warped drift samples against the stored rectification of the right "
            "image rendered through the truly drifted rig (synthetic frames 10 and 40, "
            "1392x512 -> 696x256).",
            "",
            "| drift | depth | mean abs. difference (grey levels) | share within 2 grey levels |",
            "|---|---|---:|---:|",
        ]
        parts += [
            f"| {r['drift']} | {r['depth']} | {r['mad']:.2f} | {r['within2']:.3f} |"
            for r in drift["oracle"]
        ]
        parts.append("")
    return parts


# Where the long runs and comparisons that section 6 held until issue 29 are written up now,
# each page's tables rendered from experiments/long_results.json by ``python -m experiments.pages``.
MOVED = (
    ("CalQNet trained on CPU (`synthetic_long`, `synthetic300_long`)", "calqnet_cpu.md"),
    ("the ORB-SLAM3 trials and the harm labels against ATE", "odometry.md"),
    ("three labels on the drift geometry (`labels`)", "three_labels.md"),
    ("training geometry, paper against drift (`geometry`)", "training_geometry.md"),
    ("networks, label sampling, many frames (`exp_archs`)", "networks.md"),
)


def _comparisons() -> list[str]:
    """Section 6: the generation CPU time of an earlier commit against the working tree
    (``python -m bench.compare``), and where the experiments it held went."""
    from bench.compare import markdown

    lines = [
        "## 6. Generation CPU time against an earlier commit",
        "",
        "The long documented runs and the comparison experiments this section held are in "
        "docs/experiments, each with its protocol, commands and tables: "
        + "; ".join(f"{what}: [{page}](docs/experiments/{page})" for what, page in MOVED)
        + ".",
        "",
    ]
    if COMPARE_RESULTS.is_file():
        for record in json.loads(COMPARE_RESULTS.read_text()).values():
            lines += markdown(record)
    return lines


def estimator_markdown(res: dict[str, Any] | None) -> list[str]:
    """Section 7 from ``results``; 7b, the comparison against the networks, is a page of
    docs/experiments (``python -m experiments.estimator_vs_networks``, not rerun by ``make
    bench``: hours of CPU training)."""
    from bench.estimator import markdown

    return [
        *markdown(res),
        "## 7b. The estimator against the networks (issue [2/7])",
        "",
        "Protocol, table and findings: [docs/experiments/estimator_vs_networks.md]"
        "(docs/experiments/estimator_vs_networks.md) (`python -m "
        "experiments.estimator_vs_networks`). At the tolerance scale (1 px of rows) the "
        "estimator reads `misalignment_px` with sigma 0.021 px and Spearman 0.999 and judges "
        "95.6 % of the 272 drift samples right; CalQNet and correlation-centred stay at the "
        "label's spread (0.558 and 0.564 px) and decide none.",
        "",
    ]


def experiments_markdown(folder: Path | None = None) -> list[str]:
    """Section 8: every experiment written up in ``docs/experiments/`` (its protocol, decided
    before the run, and its result), one line each with its title."""
    folder = folder or Path(__file__).resolve().parents[1] / "docs" / "experiments"
    lines = [
        "## 8. Experiments written up in docs/experiments",
        "",
        "Each file states its protocol (decided before the run), the command and the result.",
        "",
    ]
    for path in sorted(folder.glob("*.md")):
        heads = [t.lstrip("#").strip() for t in path.read_text().splitlines() if t.startswith("#")]
        title = heads[0] if heads else path.stem
        lines.append(f"- [{title}](docs/experiments/{path.name})")
    return [*lines, ""]


def render(results: dict[str, Any], command: str) -> str:
    """The whole report: the machine, sections 1 to 5 from ``results``, the comparison of
    section 6, the estimator (7) and the list of experiments (8)."""
    parts = [
        *_header(results, command),
        *_generation(results["generation"]),
        *_reading(results["reading"]),
        *_memory(results["memory"]),
        *_training(results["training"]),
        *_figures(results["misc"]),
        *_drift(results.get("drift")),
        *_comparisons(),
        *estimator_markdown(results.get("estimator")),
        *experiments_markdown(),
    ]
    return "\n".join(parts) + "\n"
