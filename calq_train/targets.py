"""Labels as the network's targets (issue 15): each label divided by its threshold value (the
label at ``d = d_thr`` in every DoF, the shards' ``label_thresholds``, decoded by
:meth:`calq_datagen.shards.DatasetInfo.thresholds_of`), and the weighted MSE over the
normalised targets. WODE's threshold is 1 (WODE is already ``delta / delta_thr``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class Targets:
    """How labels become the network's targets: each label (column) divided by its threshold
    ``scale`` (L,) (its value at ``d = d_thr``: every output is ~1 there), and the weight of each
    label's term in the MSE, ``weights`` (L,)."""

    scale: tuple[float, ...] = (1.0,)
    weights: tuple[float, ...] = (1.0,)

    def normalise(self, y: torch.Tensor) -> torch.Tensor:
        """Labels (B, L) in label units -> targets (B, L)."""
        return y / torch.tensor(self.scale, dtype=y.dtype, device=y.device)

    def loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Weighted MSE of network outputs (B, L) against normalised targets (B, L):
        ``sum_l w_l mse_l / sum_l w_l`` (the plain MSE when the weights are equal)."""
        if len(set(self.weights)) == 1:
            return nn.functional.mse_loss(pred, target)
        per_label = nn.functional.mse_loss(pred, target, reduction="none").mean(dim=0)
        w = torch.tensor(self.weights, dtype=per_label.dtype, device=per_label.device)
        return (per_label * w).sum() / w.sum()
