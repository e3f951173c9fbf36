"""What every task of a run shares (pure, no I/O): :class:`RunSpec`, the recipe of the samples,
with its :class:`~calq_datagen.geometry.rectify.RectificationSpec`, its :class:`LabelSpec`, its
:class:`DriftSettings` and, when the run has a ``sequence`` split, its
:class:`SequenceSplitLayout`; and the :class:`~calq_datagen.shards.info.DatasetInfo` the
shards record.

Built once in the main process (:func:`~calq_datagen.run.generate.prepare_run`) and handed to
every worker; the modules of the run read it and never import one another for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.run.config import PipelineConfig
from calq_datagen.shards.info import DatasetInfo
from calq_datagen.shards.schema import DEFAULT_DISPARITIES_PX


@dataclass(frozen=True)
class LabelSpec:
    """Which labels a run's samples get beyond WODE (and ``e_epi``, :attr:`RunSpec.with_e_epi`).

    Attributes:
        geometry: ``"paper"`` or ``"drift"``.
        harm: the harm labels asked for (``misalignment_px``, ``depth_error``).
        disparities_px: their disparities, full-size rectified pixels.
        exact: also their ``*_exact`` forms from each frame's rendered depth (synthetic source).
        primary: ``labels[0]``, the label ``sampling: balanced`` balances.
    """

    geometry: str = "paper"
    harm: tuple[str, ...] = ()
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX
    exact: bool = False
    primary: str = "wode"

    @property
    def extra_labels(self) -> tuple[str, ...]:
        """The harm label datasets of a shard, in the order they are listed."""
        return (*self.harm, *(f"{k}_exact" for k in self.harm if self.exact))

    @classmethod
    def of(cls, config: PipelineConfig) -> LabelSpec:
        """The labels of a pipeline: exact harm labels on the synthetic source."""
        harm = config.harm_labels
        return cls(
            geometry=config.geometry,
            harm=harm,
            disparities_px=config.disparities_px,
            exact=bool(harm) and config.source.kind == "synthetic",
            primary=config.labels[0],
        )


@dataclass(frozen=True)
class DriftSettings:
    """What drift samples need beyond the paper recipe (the geometry and the harm labels'
    disparities are the run's :class:`LabelSpec`).

    Attributes:
        depth: ``"exact"`` | ``"sgbm"`` | ``"folder"`` (drift geometry,
            :data:`~calq_datagen.shards.schema.DEPTH_MODES`).
        depth_folder: the folder of a ``"folder"`` depth.
        source_kind: the pipeline's source kind (the drift split needs ``"synthetic"``).
        source_seed: the synthetic street's seed.
    """

    depth: str = "exact"
    depth_folder: str | None = None
    source_kind: str = "synthetic"
    source_seed: int = 0

    @classmethod
    def of(cls, config: PipelineConfig) -> DriftSettings:
        return cls(
            depth=config.depth_mode,
            depth_folder=config.depth_folder,
            source_kind=config.source.kind,
            source_seed=config.source.seed or 0,
        )


@dataclass(frozen=True)
class SequenceSplitLayout:
    """Where the ``sequence`` split's samples lie among the run's global sample indices
    (:mod:`~calq_datagen.run.sequence`).

    Attributes:
        offset: the global index of the split's first sample.
        frames: ``K``, frames (samples) per group.
    """

    offset: int
    frames: int

    def group_of(self, k: int) -> int:
        """The group (``sequence_id``) of global sample ``k``."""
        return (int(k) - self.offset) // self.frames

    def position_of(self, k: int) -> int:
        """The position (``sequence_pos``, 0..K-1) of global sample ``k`` in its group."""
        return (int(k) - self.offset) % self.frames

    def first_of_group(self, k: int) -> int:
        """The global index of the first sample of ``k``'s group (its drift's seed index)."""
        return self.offset + self.group_of(k) * self.frames


@dataclass(frozen=True)
class RunSpec:
    """What every task needs besides its job.

    Attributes:
        out: the dataset folder (absolute).
        info: what the shards record (their root attributes, less ``split``), and so the
            recipe's seed, thresholds, rectification, image shape and sampling (the
            properties below read them there: one source).
        compression: the shards' image compression.
        labels: the labels beyond WODE.
        with_e_epi: also the epipolar error of every sample.
        skip_bad: skip (and list) frames whose images are bad instead of stopping.
        drift: the drift samples' depth and source.
        sequence: where the sequence split's samples lie, when the run has one.
    """

    out: str
    info: DatasetInfo
    compression: str = "none"
    labels: LabelSpec = LabelSpec()
    with_e_epi: bool = False
    skip_bad: bool = False
    drift: DriftSettings = field(default_factory=DriftSettings)
    sequence: SequenceSplitLayout | None = None

    @property
    def rectification(self) -> RectificationSpec:
        """Output size, alpha and method of every sample's rectification."""
        return self.info.rectification

    @property
    def seed(self) -> int:
        """The disturbance seed: sample ``k`` draws from ``default_rng([seed, k])``."""
        return self.info.seed

    @property
    def d_thr(self) -> tuple[float, ...]:
        """The 6 thresholds, metres and radians."""
        return self.info.d_thr

    @property
    def range_factor(self) -> float:
        """``f`` of the disturbance box ``+-f d_thr``."""
        return self.info.range_factor

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """``(H, W, C)`` of the stored images."""
        return self.info.image_shape

    @property
    def sampling(self) -> str:
        """``"uniform"`` | ``"balanced"``."""
        return self.info.sampling
