"""The networks, by ``arch`` name: the registry.

- ``calqnet`` (:mod:`.calqnet`): the paper's Siamese (method section 7), one backbone with
  shared weights on each image, the features concatenated into the paper's dense head.
- ``left-only`` (:mod:`.left_only`): the paper's backbone and head on the left image alone; it
  cannot see miscalibration, so whatever it predicts comes from single-image leaks (method
  section 9).
- ``correlation`` (:mod:`.correlation`): a shared stride-4 backbone, a correlation volume over
  vertical and horizontal offsets, a small convolutional head with global pooling;
  ``correlation-centred`` the same with its matching features centred per image and channel.
- ``early-fusion`` (:mod:`.early_fusion`): both images stacked as input channels into the
  paper's backbone, to tell whether the explicit comparison is what helps.

Every one builds on :mod:`.base` (:class:`~.base.PixelModel`, :class:`~.base.ModelSpec`).
A checkpoint stores its network's ``arch`` name: these names stay as they are. Build a
network with :func:`calq_train.model.build_model`.
"""

from __future__ import annotations

from calq_common.errors import ConfigError
from calq_train.archs.base import ModelSpec, PixelModel
from calq_train.archs.calqnet import CalQNet
from calq_train.archs.correlation import CentredCorrelationNet, CorrelationNet
from calq_train.archs.early_fusion import EarlyFusionNet
from calq_train.archs.left_only import LeftOnlyNet

ARCHITECTURES: dict[str, type[PixelModel]] = {
    "calqnet": CalQNet,
    "left-only": LeftOnlyNet,
    "correlation": CorrelationNet,
    "correlation-centred": CentredCorrelationNet,
    "early-fusion": EarlyFusionNet,
}
# The accepted ``arch`` names: the paper's Siamese first.
ARCHS: tuple[str, ...] = tuple(ARCHITECTURES)


def check_arch(arch: str) -> str:
    """``arch`` itself when it is one of :data:`ARCHS`; a ConfigError naming them otherwise."""
    if arch not in ARCHITECTURES:
        raise ConfigError(f"arch: expected one of {', '.join(ARCHS)}, got {arch!r}")
    return arch


def architecture(arch: str) -> type[PixelModel]:
    """The network class of an ``arch`` name; ConfigError naming :data:`ARCHS` otherwise."""
    return ARCHITECTURES[check_arch(arch)]


def check_spec(spec: ModelSpec) -> ModelSpec:
    """``spec`` itself when its arch is known and its input size large enough for that arch;
    a ConfigError saying which is not otherwise."""
    architecture(spec.arch).check_input_size(spec.input_size)
    return spec
