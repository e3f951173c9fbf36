"""How each sample's disturbance is drawn: the one function every split's samples go through.

``sampling: uniform`` (the paper's, the default) draws every component of ``d`` uniformly in
``[-f d_thr_i, f d_thr_i]`` (:func:`~calq_datagen.run.plan.disturbance_for`). ``sampling:
balanced`` draws the ``train`` and ``seen`` samples so that the primary label (``labels[0]``)
is close to uniform on ``[0, L_hi]`` (:mod:`calq_datagen.geometry.balance`); the ``test``,
``drift`` and ``sequence`` samples stay uniform, so that a balanced and a uniform dataset of
the same recipe hold the same test samples. Either way sample ``k`` draws from
:func:`~calq_datagen.run.plan.sample_rng` of ``k`` alone; a ``sequence`` sample draws with its
group's first index (:class:`~calq_datagen.run.spec.SequenceSplitLayout`).

The label function of a balanced run (per-DoF WODE tables, or a harm label's geometry) is built
once per process and cached on the calibration and the recipe, like the other caches of
:mod:`calq_datagen.run.drift`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError
from calq_datagen.geometry.balance import (
    LabelBalance,
    draw_balanced,
    drift_harm_label_function,
    label_balance,
    wode_label_function,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.run.drift import cached_drift_plan
from calq_datagen.run.plan import disturbance_for, sample_rng
from calq_datagen.run.sequence import SPLIT as SEQUENCE_SPLIT
from calq_datagen.run.spec import RunSpec
from calq_datagen.shards.schema import HARM_LABELS

BALANCED_SPLITS = ("train", "seen")
"""The splits whose draws ``sampling: balanced`` balances."""


@dataclass(frozen=True)
class BalanceRecipe:
    """What a balanced run's label function depends on besides the calibration.

    Attributes:
        label: the primary label (``wode``, or a harm label in drift geometry).
        geometry: ``"paper"`` or ``"drift"``.
        d_thr: the 6 thresholds, metres and radians.
        range_factor: ``f`` of the box ``+-f d_thr``.
        rectification: output size, alpha and method (the drift geometry's fixed crop).
        disparities_px: the harm labels' disparities, full-size rectified pixels.
    """

    label: str
    geometry: str
    d_thr: tuple[float, ...]
    range_factor: float
    rectification: RectificationSpec
    disparities_px: tuple[float, ...]


def balance_recipe(spec: RunSpec) -> BalanceRecipe:
    """The :class:`BalanceRecipe` of a run."""
    return BalanceRecipe(
        label=spec.labels.primary,
        geometry=spec.labels.geometry,
        d_thr=tuple(spec.d_thr),
        range_factor=float(spec.range_factor),
        rectification=spec.rectification,
        disparities_px=tuple(spec.labels.disparities_px),
    )


@lru_cache(maxsize=2)
def cached_balance(calib: StereoCalibration, recipe: BalanceRecipe) -> LabelBalance:
    """The run's :class:`~calq_datagen.geometry.balance.LabelBalance`, built once per process.

    Raises:
        ConfigError: for a harm label in paper geometry (its labels depend on each sample's
            own crop, not on ``d`` alone), or a label with no finite positive ``L_hi``.
    """
    d_thr = np.asarray(recipe.d_thr, dtype=np.float64)
    if recipe.label == "wode":
        label_of = wode_label_function(calib, d_thr, recipe.range_factor)
    elif recipe.label in HARM_LABELS and recipe.geometry == "drift":
        dplan = cached_drift_plan(
            calib, recipe.rectification, recipe.d_thr, recipe.range_factor, recipe.disparities_px
        )
        label_of = drift_harm_label_function(
            recipe.label, calib, dplan.rectification, dplan.crop, recipe.disparities_px
        )
    else:
        raise ConfigError(
            f"sampling: balanced balances labels[0], expected wode (or a harm label with "
            f"geometry: drift), got {recipe.label} in {recipe.geometry} geometry"
        )
    return label_balance(label_of, d_thr, recipe.range_factor, recipe.label)


def label_high(spec: RunSpec, calib: StereoCalibration) -> float | None:
    """``L_hi``, the top of the primary label's flat range, of a balanced run (its shards
    record it with ``sampling``); ``None`` for ``uniform`` (whose shards record neither, so
    that uniform datasets stay what they were).

    Raises:
        ConfigError: as :func:`cached_balance`, before any worker starts.
    """
    if spec.sampling == "uniform":
        return None
    return float(cached_balance(calib, balance_recipe(spec)).high)


def disturbance_of(
    spec: RunSpec, calib: StereoCalibration, split: str, k: int
) -> NDArray[np.float64]:
    """The disturbance (6,) of global sample ``k`` of ``split`` (module docstring).

    Args:
        spec: the run's recipe (``seed``, ``d_thr``, ``range_factor``, ``sampling``, the
            sequence split's layout).
        calib: the stored calibration (the balanced label function's).
        split: the sample's split.
        k: its global sample index.
    """
    if split == SEQUENCE_SPLIT and spec.sequence is not None:
        k = spec.sequence.first_of_group(k)
    if spec.sampling == "balanced" and split in BALANCED_SPLITS:
        balance = cached_balance(calib, balance_recipe(spec))
        return draw_balanced(sample_rng(spec.seed, k), balance).disturbance
    return disturbance_for(spec.seed, k, spec.d_thr, spec.range_factor)
