"""One drift-geometry sample (method section 9): the stored rectification, one fixed crop, the
right image that the drifted right camera would take. Pure computation; the caller reads the
raw pair and its depth and writes the shard.

A :class:`DriftPlan` is built once per dataset (:func:`plan_drift`) from the stored calibration
``C``, the :class:`~calq_datagen.geometry.rectify.RectificationSpec` and the sampled range:

- the fixed crop (:func:`~calq_datagen.geometry.drift.fixed_drift_crop`) valid for every drift
  of the box ``[-f d_thr, f d_thr]^6`` and every depth from the sky down to the nearest depth
  ``Z_min = f B / (NEAREST_DISPARITY * W)`` (``f B = -P2[0, 3]`` of ``C``'s rectification,
  ``W`` the raw width): a disparity of 128 px at KITTI's 1392 px, 4.1 m on the KITTI 02/03 rig
  at any image scale. Nearer surfaces are treated as at ``Z_min`` (the parallax is clipped
  there, :func:`~calq_datagen.geometry.drift.drift_grid_maps`), so the crop never shows an
  invalid pixel; the road at the bottom row of a KITTI frame is about 6 m away, and a nearer
  bound would shrink the crop of every sample for the few that see nearer surfaces;
- the stored :class:`~calq_datagen.geometry.rectify.RectifyPlan` with that crop: its left maps,
  prefilter and supersampling make the left image, exactly the undisturbed rectification;
- the right camera's projection onto the same remap grid, for the drift maps.

A sample's right image is the raw right image remapped with
:func:`~calq_datagen.geometry.drift.drift_grid_maps` onto the plan's remap grid (the same
prefilter, half-pixel shift and area averaging as the plan's own right image), so both images
are processed alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance, as_disturbance, d_thr_vector
from calq_datagen.geometry.drift import (
    DepthLookup,
    DriftRange,
    drift_grid_maps,
    drift_motion,
    fixed_drift_crop,
)
from calq_datagen.geometry.harm import (
    DEFAULT_DISPARITIES_PX,
    HarmLabels,
    RectifiedRig,
    harm_labels,
)
from calq_datagen.geometry.maps import RemapMaps
from calq_datagen.geometry.rectify import (
    Image,
    PrefilterCache,
    RectificationSpec,
    RectifyPlan,
    plan_rectification,
)
from calq_datagen.geometry.transforms import Rectification, stereo_rectify
from calq_datagen.geometry.wode import WodeLabel, wode_label

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

DEPTH_STRIDE = 2
"""The parallax is solved once per ``DEPTH_STRIDE x DEPTH_STRIDE`` block of the remap grid
(at the synthetic default's 696x256 output a block is about 2.5 raw pixels wide): a quarter of
the per-pixel work, at the price of blocks straddling a depth edge taking one side's depth."""

NEAREST_DISPARITY = 128.0 / 1392.0
"""Disparity of the nearest depth a drift dataset accounts for, as a fraction of the raw width."""


@dataclass(frozen=True, eq=False)
class DriftPlan:
    """What every drift sample of one dataset shares (build with :func:`plan_drift`).

    Attributes:
        plan: the stored calibration's :class:`RectifyPlan` with the fixed crop.
        drifts: the sampled range and the nearest inverse depth (1/metres).
        P_grid_right: (3, 3) the stored right camera's projection onto the remap grid.
        disparities_px: the harm labels' disparity set, full-size rectified pixels.
    """

    plan: RectifyPlan
    drifts: DriftRange
    P_grid_right: F64
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX

    @property
    def calib(self) -> StereoCalibration:
        return self.plan.calib

    @property
    def crop(self) -> Crop:
        return self.plan.crop

    @property
    def rectification(self) -> Rectification:
        return self.plan.rectification


def plan_drift(
    calib: StereoCalibration,
    spec: RectificationSpec,
    d_thr: float | F64,
    range_factor: float,
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
    nearest_disparity: float = NEAREST_DISPARITY,
) -> DriftPlan:
    """The :class:`DriftPlan` of a dataset rectified with the stored ``calib``.

    Args:
        calib: the stored (undrifted) calibration.
        spec: output size, alpha and method.
        d_thr: scalar or (6,) thresholds; drifts lie in ``[-range_factor d_thr, ...]``.
        disparities_px: the harm labels' disparity set.
        nearest_disparity: the nearest depth as a disparity, a fraction of the raw width.
    """
    rect = stereo_rectify(calib, spec.alpha)
    drifts = DriftRange(
        d_thr=d_thr_vector(d_thr),
        range_factor=float(range_factor),
        max_inverse_depth=nearest_disparity * calib.image_size[0] / float(-rect.P2[0, 3]),
    )
    crop = fixed_drift_crop(calib, rect.R1, rect.P1, rect.R2, rect.P2, drifts)
    plan = plan_rectification(calib, spec, crop=crop)
    P_grid = plan.grid_projection("right")
    return DriftPlan(plan, drifts, P_grid, tuple(float(v) for v in disparities_px))


@dataclass(frozen=True, eq=False)
class DriftSample:
    """A drift-geometry (or drift-split) sample.

    Attributes:
        left, right: (h, w[, C]) uint8 at the output size.
        crop: ``(x, y, w, h)`` in the full-size rectified image (the dataset's fixed crop, or
            the stored calibration's own crop for a paper dataset's drift split).
        disturbance: (6,) float64 the physical drift ``d``, metres and radians.
        label: :func:`~calq_datagen.geometry.wode.wode_label` of ``(C, d)``.
        harm: harm labels of the drift rig (``S = C``, ``T = C + d``) over ``crop``; None
            when they were not asked for.
        rectification: ``C``'s stored rectification (``R1, R2, P1, P2``), the one used.
        harm_exact: the harm labels over the scene's own depths, when the frame has them.
    """

    left: Image
    right: Image
    crop: Crop
    disturbance: F64
    label: WodeLabel
    harm: HarmLabels | None
    rectification: Rectification
    harm_exact: HarmLabels | None = None


def drift_right_maps(dplan: DriftPlan, d: F64, inv_depth: F32) -> RemapMaps:
    """Remap-grid maps (half-pixel shift included) of the drifted right camera, in OpenCV's
    fixed-point form like the plan's own maps (remapping with them is faster than with float
    maps, conversion included)."""
    motion = drift_motion(dplan.calib, d)
    plan = dplan.plan
    mx, my = drift_grid_maps(
        dplan.calib,
        plan.rectification.R2,
        dplan.P_grid_right,
        plan.grid_size,
        motion,
        DepthLookup(inv_depth, dplan.drifts.max_inverse_depth, max(DEPTH_STRIDE, plan.supersample)),
    )
    shift = np.float32(plan.map_shift)
    if shift:
        mx = mx + shift
        my = my + shift
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    return np.asarray(m1), np.asarray(m2)


def label_drift(
    calib: StereoCalibration,
    rect: Rectification,
    crop: Crop,
    d: F64,
    d_thr: float | F64,
    disparities_px: tuple[float, ...] | None = DEFAULT_DISPARITIES_PX,
) -> tuple[WodeLabel, HarmLabels | None]:
    """WODE of ``(C, d)`` and the harm labels of the drift rig (method section 10): images
    rectified with ``rect`` (``C``'s), formed with ``C + d``'s extrinsics, over ``crop``;
    ``disparities_px`` None: no harm labels (None)."""
    wode = wode_label(calib, d, d_thr)
    if disparities_px is None:
        return wode, None
    return wode, harm_labels(drift_rig(calib, rect, d), crop, disparities_px)


def drift_rig(calib: StereoCalibration, rect: Rectification, d: F64) -> RectifiedRig:
    """Drift geometry's rig (method section 10): ``rect`` (the stored ``C``'s), formed with the
    extrinsics of ``C + d``."""
    return RectifiedRig.of(rect, apply_disturbance(calib, d))


def _left(plan: RectifyPlan, left: Image, cache: PrefilterCache | None) -> Image:
    """The left image: the same for every drift of a frame, so made once per frame (``cache``
    is the caller's per-frame dict; the identity test on the raw array is exact, as in
    :meth:`RectifyPlan._source`)."""
    if cache is None:
        return plan.rectify_side(left, "left")
    key = ("drift-left", 0)
    hit = cache.get(key)
    if hit is None or hit[0] is not left:
        hit = (left, plan.rectify_side(left, "left", cache))
        cache[key] = hit
    return hit[1]


def make_drift_sample(
    dplan: DriftPlan,
    left: Image,
    right: Image,
    d: F64,
    inv_depth: F32,
    prefiltered: PrefilterCache | None = None,
    harm: bool = True,
) -> DriftSample:
    """One drift sample from a raw pair of the undrifted rig and its right camera's depth.

    Args:
        dplan: the dataset's :class:`DriftPlan`.
        left, right: raw images of ``dplan.calib.image_size``, (H, W[, C]) uint8.
        d: (6,) the physical drift of the right camera, metres and radians.
        inv_depth: (H, W) float32 ``1 / Z`` of the raw right pixels, 1/metres (0: sky).
        prefiltered: a per-frame cache of the plan's prefiltered raw images.
        harm: also the harm labels (``sample.harm``; otherwise None).
    """
    d = as_disturbance(d)
    plan = dplan.plan
    plan.check_pair(left, right)
    left_out = _left(plan, left, prefiltered)
    maps = drift_right_maps(dplan, d, inv_depth)
    right_out = plan.rectify_side(right, "right", prefiltered, maps=maps)
    disparities = dplan.disparities_px if harm else None
    wode, labels = label_drift(
        dplan.calib, plan.rectification, plan.crop, d, dplan.drifts.d_thr, disparities
    )
    d.setflags(write=False)
    return DriftSample(left_out, right_out, plan.crop, d, wode, labels, plan.rectification)


def make_drifted_render_sample(
    plan: RectifyPlan,
    left: Image,
    right_drifted: Image,
    d: F64,
    d_thr: float | F64,
    disparities_px: tuple[float, ...] | None = DEFAULT_DISPARITIES_PX,
    prefiltered: PrefilterCache | None = None,
) -> DriftSample:
    """A ``drift``-split sample: a raw pair whose right camera truly drifted by ``d``,
    rectified with the stored calibration's ``plan`` (the fixed crop of a drift dataset, or
    the stored calibration's own crop of a paper dataset), labelled like a drift sample."""
    d = as_disturbance(d)
    pair = plan.apply(left, right_drifted, prefiltered)
    wode, harm = label_drift(plan.calib, plan.rectification, plan.crop, d, d_thr, disparities_px)
    d.setflags(write=False)
    return DriftSample(pair.left, pair.right, plan.crop, d, wode, harm, plan.rectification)


def rectified_calibration(
    rect: Rectification, crop: Crop, size: tuple[int, int]
) -> StereoCalibration:
    """The calibration of images rectified with ``rect``, cropped to ``crop`` and resized to
    ``size``: a rectified rig (no distortion, ``R = I``, ``T = (P2[0, 3] / f, 0, 0)``) whose
    intrinsics are ``P1``'s, shifted by the crop and scaled, pixel centres kept."""
    sx, sy = size[0] / crop.w, size[1] / crop.h
    K = np.array(rect.P1[:, :3], dtype=np.float64)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] - crop.x + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] - crop.y + 0.5) * sy - 0.5
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=K.copy(),
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([rect.P2[0, 3] / rect.P1[0, 0], 0.0, 0.0]),
        image_size=(int(size[0]), int(size[1])),
        distortion_model="radtan",
        source="rectified",
    )


def drifted_pair(
    calib: StereoCalibration,
    left: Image,
    right: Image,
    d: F64,
    inv_depth: F32,
    spec: RectificationSpec | None = None,
) -> tuple[DriftSample, StereoCalibration]:
    """What a rig whose right camera drifted by ``d`` shows, rectified with the stored
    ``calib``: the drift sample over the fixed crop valid for ``d`` (the rotation exact, the
    move by parallax from ``inv_depth``) and the rectified calibration of its images
    (:func:`rectified_calibration`), to judge them with as an already-rectified rig.

    Args:
        calib: the stored calibration; ``left``, ``right``: its raw pair.
        d: (6,) the drift, metres and radians; ``inv_depth``: (H, W) 1/Z of the raw right.
        spec: output size (default the raw size), alpha and method.
    """
    d = as_disturbance(d)
    spec = spec or RectificationSpec()
    # the crop covers the box |d_i| (at least 1e-4 m or rad, so that WODE's norm is not 0)
    dplan = plan_drift(calib, spec, np.maximum(np.abs(d), 1e-4), 1.0)
    sample = make_drift_sample(dplan, left, right, d, inv_depth)
    size = (sample.left.shape[1], sample.left.shape[0])
    return sample, rectified_calibration(dplan.rectification, dplan.crop, size)
