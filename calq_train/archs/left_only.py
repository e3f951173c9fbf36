"""``left-only``: the paper's backbone and head on the left image alone (issue 14's leak probe).

The right image is taken and ignored, so the network cannot see miscalibration at all: a
prediction better than the label's spread measures how much of the label one rectified left
image leaks (its view, zoom and crop move with the disturbance in the paper's geometry, method
section 9). The head's input halves against CalQNet's (one feature vector, not two).
"""

from __future__ import annotations

import torch

from calq_train.archs.base import PaperBackboneModel


class LeftOnlyNet(PaperBackboneModel):
    """``forward(left, right)``: (B, C, H, W) pixel units each -> (B, n_outputs) from ``left``
    alone; backbone (B, 128, H/128, W/128) flattened, then the paper's dense head."""

    head_inputs = 1

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        del right  # blind by construction
        return self.head(torch.flatten(self.backbone(self.normalise(left)), 1))
