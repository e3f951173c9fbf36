"""One training sample, as named stages: pair -> calibration -> disturbance -> rectification ->
validity crop -> labels. Pure computation; the caller reads the pair and writes the shard.

Besides WODE, a sample can carry the harm labels of method section 10 in paper geometry (the
images rectified with ``S = C + d``, formed by the true ``C``): over the sample's crop and a
set of disparities (:func:`~calq_datagen.geometry.harm.harm_labels`), and, when the caller has
the left raw camera's inverse depth (the synthetic source), over the scene's own depths at the
label grid (:func:`exact_harm_labels`). :func:`labels_at_threshold` gives the labels' values at
``d = +d_thr`` in every DoF for any rig, so that the drift geometry reuses it with its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance, as_disturbance
from calq_datagen.geometry.drift import nearest_inverse_depth, project_camera
from calq_datagen.geometry.harm import (
    DEFAULT_DISPARITIES_PX,
    HARM_LABELS,
    HarmLabels,
    RectifiedRig,
    grid_pixels,
    harm_labels,
    harm_labels_at_depths,
)
from calq_datagen.geometry.rectify import (
    DEFAULT_SPEC,
    Image,
    PrefilterCache,
    RectificationSpec,
    plan_rectification,
    rectify_pair,
)
from calq_datagen.geometry.transforms import Rectification
from calq_datagen.geometry.wode import WodeLabel, wode_label

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FrameContext:
    """What the samples of one raw frame share, and which labels beyond WODE they get.

    Attributes:
        prefiltered: a per-frame cache for :func:`~calq_datagen.geometry.rectify.rectify_pair`
            (the fast path's prefiltered raw images); never changes a result.
        disparities_px: the harm labels' disparities (full-size rectified pixels); ``None``:
            no harm labels.
        inv_depth_left: (H, W) float32 ``1 / Z`` (1/m, 0 = unknown) of the raw left camera, for
            the exact harm labels; ``None``: none.
    """

    prefiltered: PrefilterCache = field(default_factory=dict)
    disparities_px: tuple[float, ...] | None = None
    inv_depth_left: NDArray[np.float32] | None = None


@dataclass(frozen=True, eq=False)
class Sample:
    """A semi-synthetic training sample.

    Attributes:
        left, right: (h, w[, C]) uint8, the pair rectified with the disturbed calibration,
            cropped to the common valid rectangle and resized to the output size.
        crop: ``(x, y, w, h)`` of that rectangle in the full-size rectified image.
        disturbance: (6,) float64 ``(x, y, z, alpha, beta, gamma)``, metres and radians.
        label: the :class:`~calq_datagen.geometry.wode.WodeLabel` of ``disturbance``.
        rectification: the rectification the pair was made with (the disturbed calibration's
            ``R1, R2, P1, P2``).
        harm: the harm labels over the disparity set, when asked.
        harm_exact: the harm labels over the scene's depths, when the depth was given.
    """

    left: Image
    right: Image
    crop: Crop
    disturbance: NDArray[np.float64]
    label: WodeLabel
    rectification: Rectification
    harm: HarmLabels | None = None
    harm_exact: HarmLabels | None = None


def paper_rig(calib_true: StereoCalibration, rect: Rectification) -> RectifiedRig:
    """Paper geometry's rig: ``rect`` (of ``C + d``) with the true extrinsics of ``C``."""
    return RectifiedRig.of(rect, calib_true)


def grid_depths(
    calib: StereoCalibration, rect: Rectification, crop: Crop, inv_depth_left: NDArray[np.float32]
) -> F64:
    """Depths in the rectified left frame at the label grid, from the raw left inverse depth.

    Each grid pixel's ray ``r = inv(P1[:, :3]) (x, y, 1)`` (``r_z = 1``) is turned into the raw
    left camera (``R1^T r``), projected through its lens and looked up (nearest pixel, so that
    no depth mixes across an edge); a raw depth ``Z_raw`` along that ray is ``Z_raw /
    (R1^T r)_z`` in the rectified frame.

    Args:
        calib: a calibration with the rig's left intrinsics and distortion.
        rect: the rectification of the sample (``R1``, ``P1``).
        crop: the sample's crop in the full-size rectified left image.
        inv_depth_left: (H, W) ``1 / Z`` of the raw left pixels, 1/m, 0 = unknown (sky).

    Returns:
        (n,) depths in metres in :func:`~calq_datagen.geometry.harm.grid_pixels` order; NaN
        where there is no depth.
    """
    xy = grid_pixels(crop)
    rays = np.linalg.solve(rect.P1[:, :3], np.column_stack([xy, np.ones(len(xy))]).T)
    dirs = (rect.R1.T @ rays).T
    uv = project_camera(calib.K_left, calib.D_left, calib.distortion_model, dirs)
    inv = nearest_inverse_depth(inv_depth_left, uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inv > 0, 1.0 / (inv * dirs[:, 2]), np.nan)


def exact_harm_labels(
    calib_true: StereoCalibration,
    rect: Rectification,
    crop: Crop,
    inv_depth_left: NDArray[np.float32],
) -> HarmLabels:
    """Paper geometry's harm labels over the scene's own depths at the label grid."""
    return exact_harm_labels_of(calib_true, paper_rig(calib_true, rect), rect, crop, inv_depth_left)


def exact_harm_labels_of(
    calib: StereoCalibration,
    rig: RectifiedRig,
    rect: Rectification,
    crop: Crop,
    inv_depth_left: NDArray[np.float32],
) -> HarmLabels:
    """The harm labels of ``rig`` (either geometry) over the scene's own depths at the label
    grid of ``crop``; ``rect`` is the rectification the images were made with (``rig``'s)."""
    depths = grid_depths(calib, rect, crop, inv_depth_left)
    return harm_labels_at_depths(rig, crop, depths)


def labels_at_threshold(
    rig: RectifiedRig,
    crop: Crop,
    labels: Sequence[str],
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
) -> dict[str, float]:
    """``{label: value}`` of ``labels`` for the rig of ``d = +d_thr`` in every DoF.

    ``wode`` is 1.0 by definition (``delta_thr / delta_thr``); the harm labels are computed over
    ``crop`` (the crop of that rig's rectification) and ``disparities_px``. Labels that need the
    images (``e_epi``) have no threshold and are left out.
    """
    out: dict[str, float] = {}
    if "wode" in labels:
        out["wode"] = 1.0
    if any(k in labels for k in HARM_LABELS):
        h = harm_labels(rig, crop, disparities_px)
        values = {"misalignment_px": h.misalignment_px, "depth_error": h.depth_error}
        out.update({k: values[k] for k in HARM_LABELS if k in labels})
    return out


def paper_threshold_rig(
    calib_true: StereoCalibration,
    d_thr: float | NDArray[np.float64],
    spec: RectificationSpec = DEFAULT_SPEC,
) -> tuple[RectifiedRig, Crop]:
    """Paper geometry at ``d = +d_thr`` in every DoF: its rig and the crop a sample would get."""
    d = as_disturbance(np.broadcast_to(np.asarray(d_thr, dtype=np.float64), (6,)))
    plan = plan_rectification(apply_disturbance(calib_true, d), spec)
    return paper_rig(calib_true, plan.rectification), plan.crop


def make_sample(
    left: Image,
    right: Image,
    calib_true: StereoCalibration,
    d: NDArray[np.float64],
    d_thr: float | NDArray[np.float64],
    spec: RectificationSpec = DEFAULT_SPEC,
    frame: FrameContext | None = None,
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
        frame: what the frame's samples share (prefilter cache) and the harm labels to make;
            default: WODE only, no cache.
    """
    frame = FrameContext() if frame is None else frame
    disturbance = as_disturbance(d)
    calib_believed = apply_disturbance(calib_true, disturbance)
    plan = plan_rectification(calib_believed, spec)
    pair = rectify_pair(left, right, calib_believed, spec, plan, prefiltered=frame.prefiltered)
    label = wode_label(calib_true, disturbance, d_thr)
    rect = plan.rectification
    harm = exact = None
    if frame.disparities_px is not None:
        harm = harm_labels(paper_rig(calib_true, rect), pair.crop, frame.disparities_px)
    if frame.inv_depth_left is not None:
        exact = exact_harm_labels(calib_true, rect, pair.crop, frame.inv_depth_left)
    disturbance.setflags(write=False)
    return Sample(
        left=pair.left,
        right=pair.right,
        crop=pair.crop,
        disturbance=disturbance,
        label=label,
        rectification=rect,
        harm=harm,
        harm_exact=exact,
    )
