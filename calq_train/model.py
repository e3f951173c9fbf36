"""CalQNet: the Siamese network that regresses WODE from one rectified stereo pair.

Method section 7 (``../shared/docs/method.md``): one backbone with shared weights runs on the
left and on the right image; each backbone is 7 blocks of
``conv3x3 -> ReLU -> conv3x3 -> ReLU -> maxpool 2x2`` with 32, 32, 32, 64, 128, 128, 128 filters
(padding 1, no batch norm); the two flattened feature maps are concatenated and a head
``dense 512 -> ReLU -> dropout 0.5 -> dense 128 -> ReLU -> dense 1`` regresses ``wode``. All
weights are Xavier (Glorot) uniform, biases zero.

The network takes images in pixel units (float, 0..255, layout (B, C, H, W)) and normalises them
itself with per-channel statistics held as buffers, so an exported model needs no separate
preprocessing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from calq_common.errors import ConfigError

BACKBONE_FILTERS: tuple[int, ...] = (32, 32, 32, 64, 128, 128, 128)
HEAD_UNITS: tuple[int, int] = (512, 128)
DOWNSAMPLING = 2 ** len(BACKBONE_FILTERS)  # 128: seven 2x2 max-pools
DEFAULT_INPUT_SIZE = (696, 256)  # (w, h): half of KITTI's 1392x512, the default shard size


def feature_map_size(input_size: tuple[int, int]) -> tuple[int, int]:
    """``(width, height)`` of the backbone's last feature map for an input ``(width, height)``.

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
    """What it takes to rebuild a CalQNet: input size ``(width, height)`` in pixels, channels.

    ``dropout`` is the head's dropout probability (0.5 in the method); ``n_outputs`` the
    number of regressed labels (1: the paper's WODE-only network).
    """

    input_size: tuple[int, int]
    in_channels: int
    dropout: float = 0.5
    n_outputs: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_size", tuple(int(v) for v in self.input_size))
        if self.in_channels not in (1, 3):
            raise ConfigError(f"in_channels: expected 1 or 3, got {self.in_channels}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout: expected a probability in [0, 1), got {self.dropout}")
        if self.n_outputs < 1:
            raise ConfigError(f"n_outputs: expected an integer >= 1, got {self.n_outputs}")
        feature_map_size(self.input_size)

    def to_dict(self) -> dict[str, Any]:
        return {
            "input_size": list(self.input_size),
            "in_channels": self.in_channels,
            "dropout": self.dropout,
            "n_outputs": self.n_outputs,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelSpec:
        return cls(
            input_size=tuple(d["input_size"]),
            in_channels=int(d["in_channels"]),
            dropout=float(d.get("dropout", 0.5)),
            n_outputs=int(d.get("n_outputs", 1)),
        )


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel_size=3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, kernel_size=3, padding=1),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(2),
    )


class Backbone(nn.Sequential):
    """The 7 convolution blocks shared by both branches: (B, C, H, W) -> (B, 128, H/128, W/128)."""

    def __init__(self, in_channels: int):
        layers = []
        c_in = in_channels
        for c_out in BACKBONE_FILTERS:
            layers.append(_block(c_in, c_out))
            c_in = c_out
        super().__init__(*layers)


class CalQNet(nn.Module):
    """Siamese WODE regressor.

    ``forward(left, right)``: both float (B, C, H, W) in pixel units (0..255) with ``(W, H)`` equal
    to ``spec.input_size``; returns predicted WODE, (B,) float, or with ``spec.n_outputs`` > 1
    one column per label, (B, n_outputs). ``mean`` and ``std`` are the
    per-channel normalisation statistics (C,), in pixel units, applied inside the network.
    """

    mean: torch.Tensor  # buffer (1, C, 1, 1)
    std: torch.Tensor  # buffer (1, C, 1, 1)

    def __init__(
        self,
        spec: ModelSpec,
        mean: torch.Tensor | Sequence[float] | None = None,
        std: torch.Tensor | Sequence[float] | None = None,
    ):
        super().__init__()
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
        self.backbone = Backbone(c)
        fw, fh = feature_map_size(spec.input_size)
        self.feature_size = BACKBONE_FILTERS[-1] * fw * fh
        self.head = nn.Sequential(
            nn.Linear(2 * self.feature_size, HEAD_UNITS[0]),
            nn.ReLU(inplace=True),
            nn.Dropout(spec.dropout),
            nn.Linear(HEAD_UNITS[0], HEAD_UNITS[1]),
            nn.ReLU(inplace=True),
            nn.Linear(HEAD_UNITS[1], spec.n_outputs),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier (Glorot) uniform weights, zero biases, for every conv and dense layer."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """Pixel units (B, C, H, W) -> zero-mean unit-variance per channel."""
        return (x - self.mean) / self.std

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """One branch: pixel images (B, C, H, W) -> flattened features (B, feature_size)."""
        return torch.flatten(self.backbone(self.normalise(x)), 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        b = left.shape[0]
        # One backbone call on both images: the same weights, half the kernel launches.
        f = self.features(torch.cat([left, right], dim=0))
        out = self.head(torch.cat([f[:b], f[b:]], dim=1))
        return out.squeeze(1) if self.spec.n_outputs == 1 else out


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def describe(model: CalQNet) -> str:
    """One line: input size, channels, feature map and parameter count."""
    w, h = model.spec.input_size
    fw, fh = feature_map_size(model.spec.input_size)
    return (
        f"CalQNet: input {w}x{h}x{model.spec.in_channels}, feature map {fw}x{fh}x"
        f"{BACKBONE_FILTERS[-1]}, {parameter_count(model):,} parameters"
    )
