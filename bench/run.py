"""``make bench``: measure calq and rewrite BENCHMARKS.md.

Every comparison is a ratio of two numbers measured in the same run on the same frames, since
this machine's absolute speed drifts. Sections:

1. generation: the naive reference loop against calq's generator end to end (HDF5 included),
   1 and 2 workers, on the real KITTI drive 0048 raw frames and the synthetic sequence, at full,
   half and quarter output size; 1b: the generator as a user runs it (``generator_speed.py``);
2. reading: calq's Dataset/DataLoader (0, 1, 2 workers) against a raw h5py read of the same
   arrays, per compression;
3. memory: peak RSS per worker at 1x and 4x the number of samples;
4. training step throughput on CPU (and CUDA when present);
5. smaller figures the issues name: crop search, synthetic rendering, the 31-step sweep; 5b:
   the drift geometry's cost and its oracle (``bench/drift.py``);
7. the geometric estimator on the real KITTI odometry excerpts (``bench/estimator.py``).

Sections 1 and 3 are in ``bench/generation.py``, 2 in ``bench/reading.py``, 4 in
``bench/training.py``, 5 in ``bench/figures.py``; ``bench/report.py`` writes the report, with
section 6 from ``bench/compare_results.json`` (``python -m bench.compare``) and the list of the
experiments written up in ``docs/experiments/`` (the experiments themselves, long training runs
and the ORB-SLAM3 trials among them, are the package ``experiments``, not run here).

Usage: ``python -m bench.run [--out BENCHMARKS.md] [--quick]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.common import LAST_RESULTS, REPO, Section
from bench.drift import bench_drift
from bench.estimator import bench_estimator
from bench.figures import bench_misc
from bench.generation import bench_generation, bench_memory
from bench.generator_speed import bench_generator_speed, with_section
from bench.reading import bench_reading
from bench.report import render
from bench.training import bench_training

SECTIONS: dict[str, Section] = {
    "generation": bench_generation,
    "generator": bench_generator_speed,  # section 1b (issue 27), whole processes
    "reading": bench_reading,
    "memory": bench_memory,
    "training": bench_training,
    "misc": bench_misc,
    "drift": bench_drift,
    "estimator": bench_estimator,
}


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


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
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
        help="measure nothing: rewrite the report from the stored results",
    )
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _arguments(argv)
    command = "make bench" if not args.quick else "python -m bench.run --quick"
    if args.render:
        stored = json.loads(LAST_RESULTS.read_text())
        text = render(stored, stored.get("command", command))
        _write_report(Path(args.out), with_section(text, stored.get("generator")))
        return 0
    results: dict[str, Any] = {}
    if args.only:
        results = json.loads(LAST_RESULTS.read_text()) if LAST_RESULTS.is_file() else {}
        command += " (sections " + ", ".join(args.only) + " rerun with --only)"
    if not args.only or "machine" not in results:  # a rerun section names its own machine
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
    text = with_section(render(results, command), results.get("generator"))
    _write_report(Path(args.out), text)
    LAST_RESULTS.write_text(json.dumps(results, indent=1, default=str))
    print(text)
    return 0


def _write_report(out: Path, text: str) -> None:
    tmp_out = out.with_name(out.name + ".tmp")
    tmp_out.write_text(text)
    os.replace(tmp_out, out)


if __name__ == "__main__":
    sys.exit(main())
