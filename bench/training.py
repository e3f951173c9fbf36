"""Section 4 (training): step throughput on CPU, and on CUDA where present; per architecture,
parameters and samples/s of a training step and of inference at 348x128."""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path
from typing import Any

from bench.common import FULL, SIZES, best_of


def _device_name(device: str) -> str:
    import torch

    name = torch.cuda.get_device_name(0) if device == "cuda" else platform.processor()
    return f"{device} ({name or platform.machine()})"


def _inference_rate(arch: str, size: tuple[int, int], batch: int, device: str, steps: int) -> float:
    """Samples (pairs) per second of the eval-mode forward pass of ``arch`` on random pairs
    (B, 3, h, w) already on ``device``, under ``no_grad``, after one untimed pass; the best of
    three timings."""
    import torch

    from calq_train.model import build_model

    dev = torch.device(device)
    torch.manual_seed(0)
    model = build_model(arch, size).to(dev).eval()
    w, h = size
    left, right = (torch.rand(batch, 3, h, w, device=dev) * 255 for _ in range(2))

    def timed() -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            model(left, right)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return time.perf_counter() - t0

    with torch.no_grad():
        model(left, right)
        return steps * batch / best_of(timed)


def bench_archs(quick: bool) -> list[dict[str, Any]]:
    """One row per architecture and device at 348x128x3: parameters, training-step and
    inference samples/s (:func:`calq_train.loop.benchmark_steps` and a no-grad forward)."""
    import torch

    from calq_train.archs import ARCHS
    from calq_train.loop import StepWorkload, benchmark_steps
    from calq_train.model import build_model, parameter_count

    size = SIZES["quarter"]
    devices = [("cpu", 8, 2 if quick else 4)]
    if torch.cuda.is_available():
        devices.append(("cuda", 64, 20))
    rows = []
    for device, bs, steps in devices:
        for arch in ARCHS:
            workload = StepWorkload(size, bs, arch=arch)
            rows.append(
                {
                    "arch": arch,
                    "device": _device_name(device),
                    "input_size": "x".join(map(str, size)),
                    "batch_size": bs,
                    "parameters": parameter_count(build_model(arch, size)),
                    "train_samples_per_s": benchmark_steps(workload, steps, device, warmup=1),
                    "infer_samples_per_s": _inference_rate(arch, size, bs, device, steps),
                }
            )
            print(f"  training {arch} {device}: {rows[-1]}", file=sys.stderr)
    return rows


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
        rows.append(
            {
                "device": _device_name(device),
                "input_size": "x".join(map(str, size)),
                "batch_size": bs,
                "samples_per_s": sps,
            }
        )
        print(f"  training {device}: {rows[-1]}", file=sys.stderr)
    return {"rows": rows, "archs": bench_archs(quick), "cuda": torch.cuda.is_available()}
