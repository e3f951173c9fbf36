"""The networks beyond the paper's Siamese (:class:`calq_train.model.CalQNet`), by ``arch``:

- ``left-only`` (:mod:`.left_only`): the paper's backbone and head on the left image alone; it
  cannot see miscalibration, so whatever it predicts comes from single-image leaks (method
  section 9).
- ``correlation`` (:mod:`.correlation`): a shared stride-4 backbone, a correlation volume over
  vertical and horizontal offsets, a small convolutional head with global pooling;
  ``correlation-centred`` the same with its matching features centred per image and channel.
- ``early-fusion`` (:mod:`.early_fusion`): both images stacked as input channels into the
  paper's backbone, to tell whether the explicit comparison is what helps.

Build them with :func:`calq_train.model.build_model`.
"""

from __future__ import annotations

from calq_train.archs.correlation import CentredCorrelationNet, CorrelationNet
from calq_train.archs.early_fusion import EarlyFusionNet
from calq_train.archs.left_only import LeftOnlyNet
from calq_train.model import PixelModel

ARCHITECTURES: dict[str, type[PixelModel]] = {
    "left-only": LeftOnlyNet,
    "correlation": CorrelationNet,
    "correlation-centred": CentredCorrelationNet,
    "early-fusion": EarlyFusionNet,
}
