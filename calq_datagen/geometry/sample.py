"""One training sample, as named stages: pair -> calibration -> disturbance -> rectification ->
validity crop -> label. Pure computation; the caller reads the pair and writes the shard.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance, as_disturbance
from calq_datagen.geometry.rectify import (
    DEFAULT_SPEC,
    Image,
    PrefilterCache,
    RectificationSpec,
    rectify_pair,
)
from calq_datagen.geometry.wode import WodeLabel, wode_label


@dataclass(frozen=True, eq=False)
class Sample:
    """A semi-synthetic training sample.

    Attributes:
        left, right: (h, w[, C]) uint8, the pair rectified with the disturbed calibration,
            cropped to the common valid rectangle and resized to the output size.
        crop: ``(x, y, w, h)`` of that rectangle in the full-size rectified image.
        disturbance: (6,) float64 ``(x, y, z, alpha, beta, gamma)``, metres and radians.
        label: the :class:`~calq_datagen.geometry.wode.WodeLabel` of ``disturbance``.
    """

    left: Image
    right: Image
    crop: Crop
    disturbance: NDArray[np.float64]
    label: WodeLabel


def make_sample(
    left: Image,
    right: Image,
    calib_true: StereoCalibration,
    d: NDArray[np.float64],
    d_thr: float | NDArray[np.float64],
    spec: RectificationSpec = DEFAULT_SPEC,
    prefiltered: PrefilterCache | None = None,
) -> Sample:
    """Make one sample from a raw pair and its rig's true calibration.

    Args:
        left, right: raw images, (H, W) or (H, W, C) uint8, of ``calib_true.image_size``.
        calib_true: the rig's valid calibration.
        d: (6,) disturbance, metres and radians (e.g. from
            :func:`~calq_datagen.geometry.disturbance.sample_disturbance`).
        d_thr: WODE threshold, scalar or (6,), metres and radians.
        spec: output size (default the raw size), rectification free scaling (fisheye
            ``balance``) and method of :func:`~calq_datagen.geometry.rectify.rectify_pair`.
        prefiltered: a per-frame cache for :func:`~calq_datagen.geometry.rectify.rectify_pair`.
    """
    disturbance = as_disturbance(d)
    calib_believed = apply_disturbance(calib_true, disturbance)
    pair = rectify_pair(left, right, calib_believed, spec, prefiltered=prefiltered)
    label = wode_label(calib_true, disturbance, d_thr)
    disturbance.setflags(write=False)
    return Sample(
        left=pair.left,
        right=pair.right,
        crop=pair.crop,
        disturbance=disturbance,
        label=label,
    )
