"""Section 4 (training): step throughput on CPU, and on CUDA where present."""

from __future__ import annotations

import platform
import sys
from pathlib import Path
from typing import Any

from bench.common import FULL, SIZES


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
