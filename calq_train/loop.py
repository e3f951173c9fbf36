"""The training loop: photometric augmentation, the one training step, an epoch, prediction,
and the step throughput.

Method section 7: mean squared error on ``wode``, Adam; with several labels (section 10) the
weighted MSE over each label divided by its threshold value (:class:`Targets`). Images
arrive as float (B, C, H, W) in pixel units 0..255 (:func:`calq_train.loader.to_device`);
the network normalises them itself. On CUDA with AMP the forward pass runs in float16
under a gradient scaler.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from calq_common.progress import Progress
from calq_train.config import AugmentConfig
from calq_train.distributed import Runtime, all_reduce_sum, resolve_device
from calq_train.loader import to_device
from calq_train.model import DEFAULT_INPUT_SIZE, build_model
from calq_train.targets import Targets


def augment_images(x: torch.Tensor, aug: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """Photometric augmentation of float images (B, C, H, W) in pixel units, per image."""
    if not aug.enabled:
        return x
    b, dev = x.shape[0], x.device
    shape = (b, 1, 1, 1)
    contrast = 1.0 + aug.contrast * (2 * torch.rand(shape, generator=generator, device=dev) - 1)
    brightness = aug.brightness * (2 * torch.rand(shape, generator=generator, device=dev) - 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean + brightness
    if aug.noise_std > 0:
        noise = torch.randn(x.shape, generator=generator, device=dev, dtype=x.dtype)
        x = x + aug.noise_std * noise.contiguous(memory_format=_memory_format(x))
    return x.clamp_(0.0, 255.0)


def _memory_format(x: torch.Tensor) -> torch.memory_format:
    if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def _autocast(rt: Runtime):
    if rt.amp:
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()


@dataclass(frozen=True)
class TrainStep:
    """What one optimisation step needs: the network (DDP-wrapped under torchrun), its
    optimiser, the gradient scaler, the runtime (device, AMP), whether batches are kept in
    channels-last memory, and how labels become targets."""

    net: nn.Module
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    rt: Runtime
    channels_last: bool = True
    targets: Targets = field(default_factory=Targets)


def make_optimizer(
    params: Any, lr: float, weight_decay: float = 0.0, fused: bool | None = None
) -> torch.optim.Adam:
    """The Adam of the method over ``params``; ``fused`` (one kernel over all parameters,
    the same update) as torch's ``fused`` flag, ``None`` its default (foreach)."""
    return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=fused)


def train_step(
    step: TrainStep, left: torch.Tensor, right: torch.Tensor, y: torch.Tensor
) -> torch.Tensor:
    """One optimisation step on float pairs (B, C, H, W) and labels (B, L) in label units:
    forward under autocast, weighted MSE on normalised targets, scaled backward, Adam; the
    loss (a scalar tensor)."""
    y = y.reshape(y.shape[0], -1)
    with _autocast(step.rt):
        pred = step.net(left, right)
    pred = pred.float().reshape(y.shape)
    loss = step.targets.loss(pred, step.targets.normalise(y))
    step.optimizer.zero_grad(set_to_none=True)
    step.scaler.scale(loss).backward()
    step.scaler.step(step.optimizer)
    step.scaler.update()
    return loss


def train_epoch(
    step: TrainStep,
    loader: Any,
    aug: AugmentConfig,
    generator: torch.Generator,
    progress: Progress | None = None,
) -> tuple[float, int]:
    """One pass over ``loader``, each batch augmented with ``generator`` and stepped; returns
    (mean MSE over all processes' items, item count). ``progress`` gets 1 per batch."""
    rt = step.rt
    step.net.train()
    total = torch.zeros((), dtype=torch.float64, device=rt.device)
    count = torch.zeros((), dtype=torch.float64, device=rt.device)
    for batch in loader:
        left, right, y = to_device(batch, rt.device, step.channels_last)
        left = augment_images(left, aug, generator)
        right = augment_images(right, aug, generator)
        loss = train_step(step, left, right, y)
        n = y.shape[0]
        total += loss.detach().double() * n
        count += n
        if progress is not None:
            progress(1)
    all_reduce_sum(rt, total, count)
    return float(total / count.clamp(min=1)), int(count.item())


@torch.inference_mode()
def predict(
    model: nn.Module,
    loader: Any,
    device: torch.device,
    amp: bool = False,
    channels_last: bool = True,
    progress: Progress | None = None,
    scale: tuple[float, ...] = (1.0,),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predictions over a loader: (positions (n,) int64, predicted (n, L), true labels (n, L)),
    both in label units (the network's outputs multiplied by the label thresholds ``scale``
    (L,)). ``progress`` gets 1 per batch."""
    was_training = model.training
    model.eval()
    pos, preds, truth = [], [], []
    ctx = torch.autocast("cuda", dtype=torch.float16) if amp else contextlib.nullcontext()
    factor = np.asarray(scale, dtype=np.float32)
    for batch in loader:
        left, right, y = to_device(batch, device, channels_last)
        with ctx:
            p = model(left, right)
        preds.append(p.float().cpu().numpy().reshape(y.shape[0], -1) * factor)
        truth.append(y.cpu().numpy().reshape(y.shape[0], -1))
        pos.append(batch["position"].numpy())
        if progress is not None:
            progress(1)
    model.train(was_training)
    if not preds:
        empty = np.zeros((0, len(scale)), np.float32)
        return np.zeros(0, np.int64), empty, empty.copy()
    return np.concatenate(pos), np.concatenate(preds), np.concatenate(truth)


# -- throughput -----------------------------------------------------------------------------


@dataclass(frozen=True)
class StepWorkload:
    """The batches a throughput measurement steps on: network input ``(w, h)`` pixels, pairs
    per batch, image channels, AMP (``None``: on for CUDA, as :func:`fit` does) and
    channels-last memory, and the network (``arch``)."""

    input_size: tuple[int, int] = DEFAULT_INPUT_SIZE
    batch_size: int = 16
    channels: int = 3
    amp: bool | None = None
    channels_last: bool = True
    arch: str = "calqnet"


def benchmark_steps(
    workload: StepWorkload = StepWorkload(),
    steps: int = 10,
    device: str = "cpu",
    warmup: int = 2,
    seed: int = 0,
) -> float:
    """Training-step throughput, samples (pairs) per second: forward, MSE, backward, Adam step
    on random uint8-range images already on the device (no data loading), after ``warmup``
    untimed steps."""
    dev = resolve_device(device)
    amp = workload.amp
    use_amp = dev.type == "cuda" if amp is None else (amp and dev.type == "cuda")
    torch.manual_seed(seed)
    model = build_model(workload.arch, workload.input_size, in_channels=workload.channels).to(dev)
    fmt = torch.channels_last if workload.channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)  # type: ignore[call-overload]  # torch's stub lacks it
    optimizer = make_optimizer(model.parameters(), 1e-4)
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    w, h = workload.input_size
    batch_size = workload.batch_size
    shape = (batch_size, workload.channels, h, w)
    left = (torch.rand(shape, device=dev) * 255).contiguous(memory_format=fmt)
    right = (torch.rand(shape, device=dev) * 255).contiguous(memory_format=fmt)
    y = torch.rand(batch_size, device=dev) * 2
    step = TrainStep(model, optimizer, scaler, Runtime(dev, 0, 1, use_amp, False))

    model.train()
    for _ in range(warmup):
        train_step(step, left, right, y)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        train_step(step, left, right, y)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return steps * batch_size / (time.perf_counter() - t0)
