"""The one factory of networks, :func:`build_model`, and what is said about a built one.

The networks themselves live in :mod:`calq_train.archs` (the registry of ``arch`` names; their
base :class:`~calq_train.archs.base.PixelModel` and spec
:class:`~calq_train.archs.base.ModelSpec` in :mod:`calq_train.archs.base`). Every network takes
``(left, right)`` float (B, C, H, W) in pixel units (0..255) and returns (B, n_outputs).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from calq_train.archs import architecture, check_arch, check_spec
from calq_train.archs.base import ModelSpec, PixelModel

DEFAULT_INPUT_SIZE = (696, 256)  # (w, h): half of KITTI's 1392x512, the default shard size


def build_from_spec(
    spec: ModelSpec,
    mean: torch.Tensor | Sequence[float] | None = None,
    std: torch.Tensor | Sequence[float] | None = None,
) -> PixelModel:
    """The network of ``spec`` with the normalisation statistics ``mean``, ``std`` (C,) in
    pixel units (default 127.5 and 64), freshly initialised. ConfigError for an unknown arch
    or an input too small for it (:func:`calq_train.archs.check_spec`)."""
    return architecture(check_spec(spec).arch)(spec, mean, std)


def build_model(
    arch: str,
    input_size: tuple[int, int],
    n_outputs: int = 1,
    in_channels: int = 3,
    dropout: float = 0.5,
    mean: torch.Tensor | Sequence[float] | None = None,
    std: torch.Tensor | Sequence[float] | None = None,
) -> PixelModel:
    """The one factory: the network ``arch`` (:data:`calq_train.archs.ARCHS`) for ``(width,
    height)`` inputs of ``in_channels`` channels, mapping ``(left, right)`` (B, C, H, W) in
    pixel units to (B, n_outputs). ConfigError for an unknown arch, a too small input or bad
    options."""
    spec = ModelSpec(input_size, in_channels, dropout, check_arch(arch), n_outputs)
    return build_from_spec(spec, mean, std)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def describe(model: PixelModel) -> str:
    """One line: architecture, input size and channels, inner layout, parameter count."""
    w, h = model.spec.input_size
    name = "CalQNet" if model.spec.arch == "calqnet" else model.spec.arch
    inner = model.layout()
    return (
        f"{name}: input {w}x{h}x{model.spec.in_channels}, {inner + ', ' if inner else ''}"
        f"{model.spec.n_outputs} output{'s' if model.spec.n_outputs > 1 else ''}, "
        f"{parameter_count(model):,} parameters"
    )
