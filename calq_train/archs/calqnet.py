"""``calqnet``: the paper's Siamese regressor (method section 7).

One backbone with shared weights (:class:`~calq_train.archs.base.Backbone`) runs on the left
and on the right image; the two flattened feature maps are concatenated and the paper's dense
head (:func:`~calq_train.archs.base.dense_head`) regresses the labels.
"""

from __future__ import annotations

import torch

from calq_train.archs.base import PaperBackboneModel


class CalQNet(PaperBackboneModel):
    """The paper's Siamese regressor: one backbone on each image, features concatenated."""

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """One branch: pixel images (B, C, H, W) -> flattened features (B, feature_size)."""
        return torch.flatten(self.backbone(self.normalise(x)), 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        b = left.shape[0]
        # One backbone call on both images: the same weights, half the kernel launches.
        f = self.features(torch.cat([left, right], dim=0))
        return self.head(torch.cat([f[:b], f[b:]], dim=1))
