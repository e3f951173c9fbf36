"""Drift-geometry samples and the ``drift`` split in a worker process (method section 9).

:func:`make_drift_samples` makes the samples of one frame:

- ``geometry: drift`` (``train``, ``test``, ``seen``): the raw pair of the undrifted rig, the
  right camera moved by each sample's drift ``d`` with the depth of the raw right camera
  (:mod:`calq_datagen.geometry.drift_sample`);
- the ``drift`` split (synthetic source only): the test frames rendered with the right camera
  truly drifted by ``d`` and rectified with the stored calibration (the fixed crop in a drift
  dataset, the stored calibration's own crop in a paper dataset);
- the ``sequence`` split (synthetic source only, :mod:`~calq_datagen.run.sequence`): the same
  for frames past the source's, whose left image is rendered too (:func:`render_left`).

Depth sources (:class:`~calq_datagen.run.spec.DriftSettings`): ``exact``, the synthetic
renderer's inverse-depth PNG of the right camera (``depth_03/data/<stem>.png`` beside
``image_03``; rendered here when absent);
``folder``, the same encoding in a user folder (``<stem>.png`` of the right image); ``sgbm``,
estimated from the undisturbed pair (:func:`~calq_datagen.geometry.depth.
estimate_inverse_depth`, a depth model of the stored calibration rectified with alpha 1). PNG
encoding: 16-bit, value ``round(16384 / Z[m])``, 0 for the sky or unknown.

The dataset's :class:`~calq_datagen.geometry.drift_sample.DriftPlan`, the depth model and the
renderer are cached per process (they depend only on the calibration and the recipe).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError, ImageError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.depth import DepthModel, depth_model, estimate_inverse_depth
from calq_datagen.geometry.drift_sample import (
    DriftPlan,
    DriftSample,
    make_drift_sample,
    make_drifted_render_sample,
    plan_drift,
)
from calq_datagen.geometry.maps import rectification_maps
from calq_datagen.geometry.rectify import Image, RectificationSpec, RectifyPlan, plan_rectification
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.run.spec import DriftSettings, RunSpec
from calq_datagen.sources.frame import StereoFrame
from calq_datagen.synthetic.depthmap import (
    depth_path_for,
    quantize_inverse_depth,
    read_inverse_depth,
)

if TYPE_CHECKING:
    from calq_datagen.synthetic.render import StereoRenderer

F32 = NDArray[np.float32]

RENDERED_SPLITS = ("drift", "sequence")
"""The splits whose right image is rendered with the right camera truly drifted."""


def uses_drift(geometry: str, split: str) -> bool:
    """Whether the samples of ``split`` are made here rather than by ``make_sample``."""
    return geometry == "drift" or split in RENDERED_SPLITS


@lru_cache(maxsize=2)
def cached_drift_plan(
    calib: StereoCalibration,
    spec: RectificationSpec,
    d_thr: tuple[float, ...],
    factor: float,
    disparities_px: tuple[float, ...],
) -> DriftPlan:
    """The dataset's :class:`DriftPlan`, built once per process."""
    return plan_drift(calib, spec, np.asarray(d_thr, dtype=np.float64), factor, disparities_px)


@lru_cache(maxsize=2)
def _paper_plan(calib: StereoCalibration, spec: RectificationSpec) -> RectifyPlan:
    return plan_rectification(calib, spec)


@lru_cache(maxsize=2)
def stored_depth_model(calib: StereoCalibration) -> DepthModel:
    """The SGBM depth model of the stored calibration (built once per process)."""
    rect = stereo_rectify(calib, 1.0)  # alpha 1: every raw pixel is covered
    maps_left, maps_right = rectification_maps(calib, rect)
    return depth_model(calib, rect.R2, rect.P2, maps_left, maps_right)  # type: ignore[arg-type]


@lru_cache(maxsize=2)
def _renderer(calib: StereoCalibration, seed: int) -> StereoRenderer:
    from calq_datagen.synthetic.render import StereoRenderer

    return StereoRenderer(calib, seed)


def _depth_png(path: Path, image_size: tuple[int, int]) -> F32:
    """A depth PNG (:mod:`calq_datagen.synthetic.depthmap`) that must match the raw images."""
    inv = read_inverse_depth(path)
    W, H = image_size
    if inv.shape != (H, W):
        raise ImageError(
            f"{path}: expected a {W}x{H} depth image, got {inv.shape[1]}x{inv.shape[0]}"
        )
    return inv


def synthetic_index(frame: StereoFrame) -> int:
    """The rendered frame index of a synthetic frame (its image stem)."""
    return int(Path(frame.right_path).stem)


def frame_inverse_depth(
    frame: StereoFrame, left: Image, right: Image, settings: DriftSettings
) -> F32:
    """The raw right camera's inverse depth of ``frame`` from the configured source."""
    calib = frame.calibration
    if settings.depth == "sgbm":
        return estimate_inverse_depth(left, right, stored_depth_model(calib))
    if settings.depth == "folder":
        folder = Path(str(settings.depth_folder))
        return _depth_png(folder / f"{Path(frame.right_path).stem}.png", calib.image_size)
    try:
        path = depth_path_for(frame.right_path)  # depth_03/data/<stem>.png beside image_03
    except ImageError as exc:
        raise ConfigError(f"depth: exact depth needs a depth PNG ({exc})") from None
    if path.is_file():
        return _depth_png(path, calib.image_size)
    if settings.source_kind != "synthetic":
        raise ConfigError(f"depth: exact depth needs {path} (or depth: sgbm | folder)")
    inv = _renderer(calib, settings.source_seed).inverse_depth(synthetic_index(frame), "right")
    return quantize_inverse_depth(inv)


def render_left(frame: StereoFrame, settings: DriftSettings) -> tuple[Image, F32]:
    """A synthetic frame's left image (H, W, 3) uint8 and its inverse depth (H, W) float32
    (1/m, through the depth PNG's encoding, as the rendered sequence stores it), rendered from
    one trace: the ``sequence`` split's frames lie past the rendered sequence."""
    renderer = _renderer(frame.calibration, settings.source_seed)
    image, inv = renderer.render_with_depth(synthetic_index(frame), "left")
    return image, quantize_inverse_depth(inv)


def _drifted_right(frame: StereoFrame, d: np.ndarray, settings: DriftSettings) -> Image:
    renderer = _renderer(frame.calibration, settings.source_seed)
    return renderer.drifted(d).render(synthetic_index(frame), "right")


def make_drift_samples(
    frame: StereoFrame,
    left: Image,
    right: Image | None,
    disturbances: Sequence[np.ndarray],
    spec: RunSpec,
    split: str,
) -> Iterator[DriftSample]:
    """The samples of one frame, one per disturbance, in order (module docstring).

    Args:
        frame: the frame (its calibration is the stored one).
        left, right: its raw images (``right`` is not used in :data:`RENDERED_SPLITS`).
        disturbances: (6,) each, the drift of each sample
            (:func:`~calq_datagen.run.sampling.disturbance_of`).
        spec: the run's recipe (its ``drift`` settings among them).
        split: the shard's split (:data:`RENDERED_SPLITS`: truly drifted renders).

    Raises:
        ConfigError: for a rendered split of a non-synthetic source.
        ImageError: for a bad image or depth file.
    """
    settings = spec.drift
    calib = frame.calibration
    rspec = spec.rectification
    d_thr = np.asarray(spec.d_thr, dtype=np.float64)
    cache: dict = {}
    rendered = split in RENDERED_SPLITS
    if rendered and settings.source_kind != "synthetic":
        raise ConfigError(f"{split}_split: expected a synthetic source, got {settings.source_kind}")
    labels = spec.labels
    if not rendered or labels.geometry == "drift":
        dplan = cached_drift_plan(
            calib, rspec, spec.d_thr, spec.range_factor, labels.disparities_px
        )
        plan = dplan.plan
    else:
        plan = _paper_plan(calib, rspec)
    inv = None
    if not rendered:
        assert right is not None  # only the rendered splits go without the raw right image
        inv = frame_inverse_depth(frame, left, right, settings)
    disparities = labels.disparities_px if labels.harm else None  # harm labels asked?
    for d in disturbances:
        if inv is None:
            right_d = _drifted_right(frame, d, settings)
            yield make_drifted_render_sample(plan, left, right_d, d, d_thr, disparities, cache)
        else:
            assert right is not None
            yield make_drift_sample(dplan, left, right, d, inv, cache, harm=bool(labels.harm))
