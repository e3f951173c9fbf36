"""The base of every network (:class:`PixelModel`), what it takes to rebuild one
(:class:`ModelSpec`), and the paper's building blocks that several archs share.

Method section 7 (``../shared/docs/method.md``): the paper's backbone is 7 blocks of
``conv3x3 -> ReLU -> conv3x3 -> ReLU -> maxpool 2x2`` with 32, 32, 32, 64, 128, 128, 128 filters
(padding 1, no batch norm); its head is
``dense 512 -> ReLU -> dropout 0.5 -> dense 128 -> ReLU -> dense n_outputs``, regressing the
labels (``wode`` first). All weights are Xavier (Glorot) uniform, biases zero
(:class:`PaperBackboneModel`).

Every network of :mod:`calq_train.archs` is a :class:`PixelModel`: it takes images in pixel
units (float, 0..255, layout (B, C, H, W)), normalises them itself with per-channel statistics
held as buffers, so that an exported model needs no separate preprocessing, and returns
(B, n_outputs). This module knows no arch by name: the registry (:mod:`calq_train.archs`)
does, and checks a spec's arch and input size (:func:`calq_train.archs.check_spec`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from calq_common.errors import ConfigError

BACKBONE_FILTERS: tuple[int, ...] = (32, 32, 32, 64, 128, 128, 128)
HEAD_UNITS: tuple[int, int] = (512, 128)
DOWNSAMPLING = 2 ** len(BACKBONE_FILTERS)  # 128: seven 2x2 max-pools


def feature_map_size(input_size: tuple[int, int]) -> tuple[int, int]:
    """``(width, height)`` of the paper backbone's last feature map for an input ``(width,
    height)``.

    Each 2x2 max-pool floors, so the size is ``input // 128`` per axis. Raises
    :class:`ConfigError` when either side would be smaller than 1.
    """
    w, h = (int(v) for v in input_size)
    fw, fh = w // DOWNSAMPLING, h // DOWNSAMPLING
    if fw < 1 or fh < 1:
        raise ConfigError(
            f"input_size {w}x{h} is too small for CalQNet: its 7 max-pools need at least "
            f"{DOWNSAMPLING}x{DOWNSAMPLING} pixels (feature map would be {fw}x{fh})"
        )
    return fw, fh


@dataclass(frozen=True)
class ModelSpec:
    """What it takes to rebuild a network: input size ``(width, height)`` in pixels, channels
    per image, the head's dropout probability (0.5 in the method), the architecture (a name
    of :data:`calq_train.archs.ARCHS`) and the number of outputs (one per label, ``wode``
    first).

    The spec checks its own values; whether ``arch`` is known and ``input_size`` large enough
    for it is the registry's check (:func:`calq_train.archs.check_spec`), made before a
    network is built."""

    input_size: tuple[int, int]
    in_channels: int
    dropout: float = 0.5
    arch: str = "calqnet"
    n_outputs: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_size", tuple(int(v) for v in self.input_size))
        if self.in_channels not in (1, 3):
            raise ConfigError(f"in_channels: expected 1 or 3, got {self.in_channels}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout: expected a probability in [0, 1), got {self.dropout}")
        if isinstance(self.n_outputs, bool) or int(self.n_outputs) < 1:
            raise ConfigError(f"n_outputs: expected an integer >= 1, got {self.n_outputs!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "input_size": list(self.input_size),
            "in_channels": self.in_channels,
            "dropout": self.dropout,
            "arch": self.arch,
            "n_outputs": self.n_outputs,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelSpec:
        """The spec of a stored dict; one written before ``arch`` existed is a calqnet."""
        return cls(
            input_size=tuple(d["input_size"]),
            in_channels=int(d["in_channels"]),
            dropout=float(d.get("dropout", 0.5)),
            arch=str(d.get("arch", "calqnet")),
            n_outputs=int(d.get("n_outputs", 1)),
        )


class PixelModel(nn.Module):
    """The base of every network: ``spec``, the per-channel normalisation buffers ``mean`` and
    ``std`` (1, C, 1, 1) in pixel units, and :meth:`normalise`. A network whose
    ``spec.input_size`` is too small for it (:meth:`check_input_size`) is a ConfigError.

    ``forward(left, right)``: both float (B, C, H, W) in pixel units (0..255) with ``(W, H)``
    equal to ``spec.input_size``; returns (B, n_outputs) float.
    """

    mean: torch.Tensor  # buffer (1, C, 1, 1)
    std: torch.Tensor  # buffer (1, C, 1, 1)

    @staticmethod
    def check_input_size(input_size: tuple[int, int]) -> None:
        """Raise ConfigError when ``input_size`` is too small for this network."""
        feature_map_size(input_size)

    def __init__(
        self,
        spec: ModelSpec,
        mean: torch.Tensor | Sequence[float] | None = None,
        std: torch.Tensor | Sequence[float] | None = None,
    ):
        super().__init__()
        self.check_input_size(spec.input_size)
        self.spec = spec
        c = spec.in_channels
        mean_t = torch.full((c,), 127.5) if mean is None else torch.as_tensor(mean).float()
        std_t = torch.full((c,), 64.0) if std is None else torch.as_tensor(std).float()
        if mean_t.shape != (c,) or std_t.shape != (c,) or bool((std_t <= 0).any()):
            raise ConfigError(
                f"normalisation: expected {c} means and {c} positive standard deviations, "
                f"got mean {mean_t.tolist()}, std {std_t.tolist()}"
            )
        self.register_buffer("mean", mean_t.view(1, c, 1, 1).clone())
        self.register_buffer("std", std_t.view(1, c, 1, 1).clone())

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """Pixel units (B, C, H, W) -> zero-mean unit-variance per channel."""
        return (x - self.mean) / self.std

    def layout(self) -> str:
        """What the network's inner representation is, for :func:`describe`."""
        return ""


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel_size=3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, kernel_size=3, padding=1),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(2),
    )


class Backbone(nn.Sequential):
    """The 7 convolution blocks of the paper: (B, C, H, W) -> (B, 128, H/128, W/128)."""

    def __init__(self, in_channels: int):
        layers = []
        c_in = in_channels
        for c_out in BACKBONE_FILTERS:
            layers.append(_block(c_in, c_out))
            c_in = c_out
        super().__init__(*layers)


def dense_head(n_in: int, dropout: float, n_outputs: int) -> nn.Sequential:
    """The paper's head: (B, n_in) -> dense 512 -> ReLU -> dropout -> dense 128 -> ReLU ->
    dense n_outputs."""
    return nn.Sequential(
        nn.Linear(n_in, HEAD_UNITS[0]),
        nn.ReLU(inplace=True),
        nn.Dropout(dropout),
        nn.Linear(HEAD_UNITS[0], HEAD_UNITS[1]),
        nn.ReLU(inplace=True),
        nn.Linear(HEAD_UNITS[1], n_outputs),
    )


def xavier_init(model: nn.Module) -> None:
    """Xavier (Glorot) uniform weights, zero biases, for every conv and dense layer."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d | nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class PaperBackboneModel(PixelModel):
    """A network on the paper's backbone (``backbone_channels`` input channels) and dense head
    (``head_inputs`` backbone feature vectors concatenated); Xavier initialised."""

    backbone_inputs: ClassVar[int] = 1  # images stacked as channels into one backbone call
    head_inputs: ClassVar[int] = 2  # feature vectors concatenated into the head

    def __init__(
        self,
        spec: ModelSpec,
        mean: torch.Tensor | Sequence[float] | None = None,
        std: torch.Tensor | Sequence[float] | None = None,
    ):
        super().__init__(spec, mean, std)
        self.backbone = Backbone(self.backbone_inputs * spec.in_channels)
        fw, fh = feature_map_size(spec.input_size)
        self.feature_size = BACKBONE_FILTERS[-1] * fw * fh
        self.head = dense_head(self.head_inputs * self.feature_size, spec.dropout, spec.n_outputs)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier (Glorot) uniform weights, zero biases, for every conv and dense layer."""
        xavier_init(self)

    def layout(self) -> str:
        fw, fh = feature_map_size(self.spec.input_size)
        return f"feature map {fw}x{fh}x{BACKBONE_FILTERS[-1]}"
