"""Issue 27 section 2: where a CPU training step of CalQNet goes, and what each candidate change
does to it, measured alone against the baseline in the same process, alternating (ABAB...).

``python -m bench.training_speed step --size 348x128 --batch 16 --variants base,threads1``
times the training step (:func:`calq_train.loop.train_step`, batches in memory) of each variant
in rounds; ``optim`` the Adam update alone (foreach against fused); ``eval`` the eval forward
(``no_grad`` against ``inference_mode``); ``profile`` prints torch.profiler's table of one step.
Each prints one JSON line per variant: the median, min and max samples/s (or ms) over rounds.
Nothing here writes ``bench/last_results.json`` or ``BENCHMARKS.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from calq_train.config import parse_size
from calq_train.distributed import Runtime
from calq_train.loop import TrainStep, make_optimizer, train_step
from calq_train.model import build_model


@dataclass(frozen=True)
class Variant:
    """One candidate: intra-op threads (None: torch's default), channels-last memory,
    ``torch.compile``, pairs per batch (None: the run's), fused Adam."""

    threads: int | None = None
    channels_last: bool = True
    compile: bool = False
    batch_size: int | None = None
    fused: bool | None = None


VARIANTS: dict[str, Variant] = {
    "base": Variant(),
    "threads1": Variant(threads=1),
    "threads2": Variant(threads=2),
    "contiguous": Variant(channels_last=False),
    "compile": Variant(compile=True),
    "batch8": Variant(batch_size=8),
    "batch32": Variant(batch_size=32),
    "fused": Variant(fused=True),
}


def _batch(size: tuple[int, int], batch: int, fmt: torch.memory_format) -> list[torch.Tensor]:
    w, h = size
    return [(torch.rand(batch, 3, h, w) * 255).contiguous(memory_format=fmt) for _ in range(2)]


def step_timer(
    variant: Variant, size: tuple[int, int], batch: int, log: Callable[[str], None]
) -> Callable[[int], float]:
    """A function ``steps -> samples/s`` of ``variant``'s training step, built and warmed up
    here (one step; its time, the compile's warm-up included, goes to ``log``)."""
    torch.manual_seed(0)
    bs = variant.batch_size or batch
    fmt = torch.channels_last if variant.channels_last else torch.contiguous_format
    model = build_model("calqnet", size).to(memory_format=fmt)  # type: ignore[call-overload]
    net: nn.Module = torch.compile(model) if variant.compile else model  # type: ignore[assignment]
    optimizer = make_optimizer(model.parameters(), 1e-4, fused=variant.fused)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    step = TrainStep(net, optimizer, scaler, Runtime(torch.device("cpu"), 0, 1, False, False))
    left, right = _batch(size, bs, fmt)
    y = torch.rand(bs)
    default_threads = torch.get_num_threads()

    def timed(steps: int) -> float:
        torch.set_num_threads(variant.threads or default_threads)
        try:
            t0 = time.perf_counter()
            for _ in range(steps):
                train_step(step, left, right, y)
            return steps * bs / (time.perf_counter() - t0)
        finally:
            torch.set_num_threads(default_threads)

    t0 = time.perf_counter()
    timed(1)
    log(f"warm-up {variant}: {time.perf_counter() - t0:.1f} s")
    return timed


def alternate(
    timers: dict[str, Callable[[], float]], rounds: int, log: Callable[[str], None]
) -> dict[str, dict[str, float]]:
    """Each timer once per round, in order, for ``rounds`` rounds; median, min, max of each."""
    got: dict[str, list[float]] = {k: [] for k in timers}
    for r in range(rounds):
        for name, fn in timers.items():
            got[name].append(fn())
            log(f"round {r} {name}: {got[name][-1]:.3f}")
    return {
        k: {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)}
        for k, v in got.items()
    }


def _optim_timer(fused: bool | None, size: tuple[int, int]) -> Callable[[], float]:
    """ms of one Adam update of CalQNet's parameters (gradients set, no forward)."""
    torch.manual_seed(0)
    model = build_model("calqnet", size)
    for p in model.parameters():
        p.grad = torch.randn_like(p) * 1e-3
    optimizer = make_optimizer(model.parameters(), 1e-4, fused=fused)
    optimizer.step()

    def timed() -> float:
        t0 = time.perf_counter()
        for _ in range(5):
            optimizer.step()
        return (time.perf_counter() - t0) / 5 * 1e3

    return timed


def _eval_timer(inference: bool, size: tuple[int, int], batch: int) -> Callable[[], float]:
    """Samples/s of the eval forward under ``inference_mode`` (or ``no_grad``)."""
    torch.manual_seed(0)
    model = build_model("calqnet", size).to(memory_format=torch.channels_last).eval()  # type: ignore[call-overload]
    left, right = _batch(size, batch, torch.channels_last)
    ctx = torch.inference_mode if inference else torch.no_grad

    def timed() -> float:
        with ctx():
            t0 = time.perf_counter()
            for _ in range(2):
                model(left, right)
            return 2 * batch / (time.perf_counter() - t0)

    timed()
    return timed


def profile_step(size: tuple[int, int], batch: int, rows: int = 20) -> str:
    """torch.profiler's table (self CPU time) of two training steps after one warm-up."""
    from torch.profiler import ProfilerActivity, profile

    timed = step_timer(Variant(), size, batch, lambda line: None)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        timed(2)
    return str(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.training_speed")
    p.add_argument("what", choices=("step", "optim", "eval", "profile"))
    p.add_argument("--size", default="348x128")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--variants", default="base,threads1")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=2)
    a = p.parse_args(argv)
    size = parse_size(a.size)

    def log(line: str) -> None:
        print(line, flush=True)

    timers: dict[str, Callable[[], float]] = {}
    if a.what == "profile":
        print(profile_step(size, a.batch))
        return
    if a.what == "step":
        for name in a.variants.split(","):
            timed = step_timer(VARIANTS[name], size, a.batch, log)
            timers[name] = lambda timed=timed: timed(a.steps)  # type: ignore[misc]
    elif a.what == "optim":
        timers = {"foreach": _optim_timer(None, size), "fused": _optim_timer(True, size)}
    else:
        timers = {
            "no_grad": _eval_timer(False, size, a.batch),
            "inference_mode": _eval_timer(True, size, a.batch),
        }
    for name, row in alternate(timers, a.rounds, log).items():
        print(json.dumps({"what": a.what, "size": a.size, "batch": a.batch, name: row}))


if __name__ == "__main__":
    main()
