"""What a run's shards record of it: the :class:`~calq_datagen.shards.info.DatasetInfo` built
once in the main process (the calibration, thresholds, rectification, the labels and their
values at ``d = +d_thr``, a drift dataset's fixed crop), written as every shard's root
attributes by :mod:`~calq_datagen.run.worker`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.drift_sample import drift_rig
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.sample import labels_at_threshold, paper_threshold_rig
from calq_datagen.geometry.wode import wode_label
from calq_datagen.run.config import PipelineConfig
from calq_datagen.run.drift import cached_drift_plan
from calq_datagen.run.spec import LabelSpec
from calq_datagen.shards.info import DatasetInfo


def rectification_of(config: PipelineConfig) -> RectificationSpec:
    """The rectification of every sample of ``config``: output size, alpha, method."""
    return RectificationSpec(config.output_size, config.alpha, config.method)


def delta_thr_of(calib: StereoCalibration, d_thr: Sequence[float]) -> float:
    """The WODE normaliser ``delta_thr`` of ``calib`` at the thresholds ``d_thr`` (6,)."""
    return float(wode_label(calib, np.zeros(6), np.asarray(d_thr)).delta_thr)


def dataset_info(config: PipelineConfig, calib: StereoCalibration, channels: int) -> DatasetInfo:
    """The :class:`DatasetInfo` of a run of ``config`` on the rig ``calib`` whose images have
    ``channels`` (a balanced run adds its ``label_high``,
    :func:`~calq_datagen.run.sampling.label_high`).

    ``labels`` lists the label datasets (the asked ones, then the exact harm labels of the
    synthetic source); ``label_thresholds`` their values at ``d = +d_thr`` in every DoF, in the
    dataset's geometry (drift: the fixed crop, recorded as ``crop``)."""
    spec = rectification_of(config)
    w, h = spec.size_for(calib)
    labels = LabelSpec.of(config)
    d_thr = tuple(float(v) for v in config.d_thr_vector)
    crop = None
    if config.geometry == "drift":
        dplan = cached_drift_plan(
            calib, spec, tuple(config.d_thr_vector), config.range_factor, config.disparities_px
        )
        rig, rig_crop = drift_rig(calib, dplan.rectification, np.asarray(d_thr)), dplan.crop
        crop = tuple(int(v) for v in rig_crop)
    else:
        rig, rig_crop = paper_threshold_rig(calib, np.asarray(d_thr), spec)
    names = (*config.labels, *(k for k in labels.extra_labels if k.endswith("_exact")))
    thresholds = labels_at_threshold(rig, rig_crop, config.labels, config.disparities_px)
    return DatasetInfo(
        calibration_json=calib.to_json(),
        d_thr=d_thr,
        delta_thr=delta_thr_of(calib, d_thr),
        range_factor=config.range_factor,
        seed=config.seed,
        rectification=spec,
        pipeline=config.to_json(),
        image_shape=(h, w, int(channels)),
        geometry=config.geometry,
        labels=names,
        label_thresholds=thresholds,
        disparities_px=tuple(config.disparities_px),
        crop=crop,  # type: ignore[arg-type]
        sampling=config.sampling,
    )
