"""``early-fusion``: both images stacked as input channels into one paper backbone.

The baseline for the correlation network: it sees both images from the first convolution on,
so it *can* compare them, but only through learned filters over a 2C-channel stack, with no
explicit search over offsets. Same backbone (first convolution with 2C input channels) and
dense head as CalQNet, the head taking one feature vector; at 348x128x3 it has about 0.1 M
parameters fewer than CalQNet (the head's first layer halves).
"""

from __future__ import annotations

import torch

from calq_train.archs.base import PaperBackboneModel


class EarlyFusionNet(PaperBackboneModel):
    """``forward(left, right)``: (B, C, H, W) pixel units each, each normalised, stacked to
    (B, 2C, H, W) -> backbone (B, 128, H/128, W/128) flattened -> head -> (B, n_outputs)."""

    backbone_inputs = 2
    head_inputs = 1

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.normalise(left), self.normalise(right)], dim=1)
        return self.head(torch.flatten(self.backbone(x), 1))
