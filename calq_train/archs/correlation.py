"""``correlation``: compare left and right features over vertical and horizontal offsets.

CalQNet compares the two images only after seven poolings, when whether a scene point lies on
the same row in both images has been pooled away. This network compares them where the
signal is: a shared backbone brings each image to stride 4, then a correlation volume holds,
for every left feature pixel, the cosine similarity with the right feature pixel
``dy`` rows below and ``d`` columns to the left, for ``dy`` in ``-8..8`` and ``d`` in
``-4..13`` (feature pixels). A calibrated pair matches at ``dy = 0`` (the epipolar
constraint of a rectified pair) at some ``d`` (the disparity); a drifted one matches off the
row, by an amount that varies over the image (tilt: constant, roll: proportional to ``x``,
yaw: a shift of ``d``). A small convolutional head reads the volume, pools it globally (mean
and max) and regresses one output per label. The head sees the volume only, never the image
features: it is blind by construction to single-image cues (the leaks of method section 9).

Ranges, argued at the training input size 348x128 (a quarter of KITTI's 1392x512; rectified
focal length about 973 / 4 = 243 px): the sampled disturbances reach ``1.5 d_thr = 0.075`` rad
per axis, so a tilt moves rows by up to ``0.075 * 243 = 18`` px and a roll by up to
``0.075 * 174 = 13`` px at the image's side edges; together about 31 px, 7.8 rows at stride 4:
``dy`` in ``-8..8`` covers the whole sampled range (at 696x256 it covers about ``d_thr`` and a
match beyond the range reads as "no match anywhere", still a strong signal). Horizontally
``d`` in ``-4..13`` is -16..52 px at the input: depths from 2.5 m on (``f B = 243 * 0.54``) and
the shift of the whole disparity range that a yaw of up to 0.075 rad causes (about 18 px).

Drawn on: the correlation layer of DispNet-C (Mayer et al., "A Large Dataset to Train
Convolutional Networks for Disparity, Optical Flow, and Scene Flow Estimation", CVPR 2016),
a dot product of feature vectors over a displacement range; the partial cost volume of PWC-Net
(Sun et al., "PWC-Net: CNNs for Optical Flow Using Pyramid, Warping, and Cost Volume", CVPR
2018), a limited 2-D search at a reduced resolution, normalised by the feature size (here:
unit-norm features, so cosine similarities); the disparity cost volume of GC-Net (Kendall et
al., "End-to-End Learning of Geometry and Context for Deep Stereo Regression", ICCV 2017) read
by learned convolutions; CalQNet (Zhong et al., IV 2021) and the miscalibration detector of
Cramariuc et al. ("Learning Camera Miscalibration Detection", ICRA 2020) for the task, the
shared-weight branches and the regression target; the vertical search follows the idea of
epipolar-consistency checks, which score how far matches fall off their epipolar lines.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional

from calq_common.errors import ConfigError
from calq_train.archs.base import ModelSpec, PixelModel

FEATURE_STRIDE = 4
MAX_VERTICAL = 8  # vertical offsets -8..8 feature rows
DISPARITIES = range(-4, 14)  # horizontal offsets, feature columns (right = left - d)
MATCH_CHANNELS = 32  # feature vector compared between the images
HEAD_CHANNELS = (64, 64, 96, 128)  # 1x1 squeeze of the volume, then three stride-2 convs
MIN_SIDE = 32  # input pixels per side: at least 8x8 feature pixels
_GROUPS = 8  # group norm groups


def correlation_volume(
    left: torch.Tensor, right: torch.Tensor, max_vertical: int, disparities: range
) -> torch.Tensor:
    """Correlation of two feature maps (B, C, h, w) over vertical offsets ``dy`` in
    ``-max_vertical..max_vertical`` and horizontal offsets ``d`` in ``disparities`` (ascending
    by 1, containing 0): (B, V * D, h, w) with channel ``(dy + max_vertical) * D + k`` equal to
    ``sum_c left[c, y, x] * right[c, y + dy, x - disparities[k]]`` (0 outside ``right``).

    Per ``dy`` one batched product of every left row with the right row ``dy`` below, (B, h,
    w, C) @ (B, h, C, w + D - 1), from which the band ``x - d`` is gathered: a few large
    matrix products instead of V * D small reductions (about 15x faster on CPU, forward and
    backward), and only matmul and gather, which TorchScript and ONNX both take."""
    b, _, h, w = left.shape
    n_d, d_lo, d_hi = len(disparities), disparities[0], disparities[-1]
    # right column x - d sits at padded column x - d + d_hi = x + (n_d - 1) - k.
    padded = functional.pad(right, (d_hi, -d_lo, max_vertical, max_vertical)).permute(0, 2, 1, 3)
    rows_left = left.permute(0, 2, 3, 1)  # (B, h, w, C)
    columns = torch.arange(w, device=left.device).view(w, 1)
    offsets = torch.arange(n_d, device=left.device).view(1, n_d)
    band = (columns + (n_d - 1) - offsets).expand(b, h, w, n_d)
    planes = []
    for dy in range(-max_vertical, max_vertical + 1):
        rows_right = padded[:, max_vertical + dy : max_vertical + dy + h]  # (B, h, C, w')
        planes.append(torch.gather(torch.matmul(rows_left, rows_right), 3, band))
    volume = torch.stack(planes, dim=3)  # (B, h, w, V, D)
    return volume.reshape(b, h, w, -1).permute(0, 3, 1, 2)


def _conv(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> list[nn.Module]:
    return [
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.GroupNorm(_GROUPS, c_out),
        nn.ReLU(inplace=True),
    ]


def _backbone(in_channels: int) -> nn.Sequential:
    """(B, C, H, W) normalised -> (B, MATCH_CHANNELS, ceil(H/4), ceil(W/4)); receptive field
    35 px."""
    return nn.Sequential(
        *_conv(in_channels, 32, stride=2),
        *_conv(32, 32),
        *_conv(32, 64, stride=2),
        *_conv(64, 64),
        *_conv(64, 64),
        nn.Conv2d(64, MATCH_CHANNELS, 3, padding=1),
    )


def _head(n_offsets: int) -> nn.Sequential:
    """(B, n_offsets, h, w) volume -> (B, HEAD_CHANNELS[-1], h/8, w/8)."""
    c = HEAD_CHANNELS
    return nn.Sequential(
        *_conv(n_offsets, c[0], kernel=1),
        *_conv(c[0], c[1], stride=2),
        *_conv(c[1], c[2], stride=2),
        *_conv(c[2], c[3], stride=2),
    )


class CorrelationNet(PixelModel):
    """``forward(left, right)``: (B, C, H, W) pixel units each -> (B, n_outputs).

    Shared backbone on both images (one call) to unit-norm features (B, 32, H/4, W/4); their
    correlation volume (B, 17 * 18, H/4, W/4); the head's convolutions (B, 128, H/32, W/32);
    global mean and max pooling (B, 256); dense 64 -> ReLU -> dropout -> dense n_outputs.
    """

    @staticmethod
    def check_input_size(input_size: tuple[int, int]) -> None:
        w, h = (int(v) for v in input_size)
        if min(w, h) < MIN_SIDE:
            raise ConfigError(
                f"input_size {w}x{h} is too small for the correlation network: it needs at "
                f"least {MIN_SIDE}x{MIN_SIDE} pixels"
            )

    def __init__(
        self,
        spec: ModelSpec,
        mean: torch.Tensor | Sequence[float] | None = None,
        std: torch.Tensor | Sequence[float] | None = None,
    ):
        super().__init__(spec, mean, std)
        self.backbone = _backbone(spec.in_channels)
        self.n_offsets = (2 * MAX_VERTICAL + 1) * len(DISPARITIES)
        self.head = _head(self.n_offsets)
        self.regressor = nn.Sequential(
            nn.Linear(2 * HEAD_CHANNELS[-1], 64),
            nn.ReLU(inplace=True),
            nn.Dropout(spec.dropout),
            nn.Linear(64, spec.n_outputs),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """He (Kaiming) normal convolutions for ReLU, unit group norms, zero biases."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
            elif isinstance(m, nn.GroupNorm):
                nn.init.ones_(m.weight)
            if isinstance(m, nn.Conv2d | nn.Linear | nn.GroupNorm) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Pixel images (B, C, H, W) -> unit-norm matching features (B, 32, H/4, W/4)."""
        return functional.normalize(self.backbone(self.normalise(x)), dim=1)

    # ``correlation-centred`` (:class:`CentredCorrelationNet`) overrides :meth:`features`.

    def volume(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """The cosine correlation volume (B, 17 * 18, H/4, W/4) of a pixel-unit pair."""
        b = left.shape[0]
        f = self.features(torch.cat([left, right], dim=0))
        return correlation_volume(f[:b], f[b:], MAX_VERTICAL, DISPARITIES)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        x = self.head(self.volume(left, right))
        pooled = torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1)
        return self.regressor(pooled)

    def layout(self) -> str:
        w, h = self.spec.input_size
        fw, fh = -(-w // FEATURE_STRIDE), -(-h // FEATURE_STRIDE)
        return f"volume {2 * MAX_VERTICAL + 1}x{len(DISPARITIES)} offsets (dy x d) at {fw}x{fh}"


class CentredCorrelationNet(CorrelationNet):
    """``correlation-centred``: :class:`CorrelationNet` whose matching features are centred
    per channel over each image before the unit norm, so that the cosine reads local
    structure rather than each channel's image-wide offset (in the same spirit as the zero
    mean of ZNCC). Trained, the plain network's volume peaked at ``dy = 0`` for every probed
    drift pair whatever its misalignment (docs/experiments/networks.md, rule (h))."""

    def features(self, x: torch.Tensor) -> torch.Tensor:
        f = self.backbone(self.normalise(x))
        return functional.normalize(f - f.mean(dim=(2, 3), keepdim=True), dim=1)
