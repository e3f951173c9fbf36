"""Re-rectification of a raw stereo pair (method section 4): the plan and :func:`rectify_pair`.

:func:`rectify_pair` is the one function the dataset generator and ``calq-train check`` share:
rectify with the calibration the rig believes (:mod:`~calq_datagen.geometry.transforms`), crop
both images to the largest common valid rectangle of the raw aspect ratio
(:mod:`~calq_datagen.geometry.mask`, :mod:`~calq_datagen.geometry.crop`), resize to the output
size. A :class:`RectificationSpec` names the output size, ``alpha`` and the method. Two methods
give the same images within interpolation noise:

- ``"reference"``: full-resolution ``initUndistortRectifyMap`` + ``remap`` of both images, the
  masks from those maps, the crop, then ``resize`` (area when shrinking, bilinear otherwise).
- ``"fast"``: the validity masks come from source coordinates evaluated on a coarse lattice
  (:func:`~calq_datagen.geometry.mask.lattice_validity_mask`), which never admits an invalid
  pixel and in practice equals the reference mask (so do the crops). The crop offset and the
  scale are then folded into new projection matrices ``P1', P2'`` (:func:`_fold_projection`) so
  that the maps are built directly for the output pixels (again from a lattice, upsampled by
  ``cv2.resize``: :func:`~calq_datagen.geometry.maps.grid_maps`), and each image is remapped
  once. When shrinking by about two (a half-size output), the raw images are first
  box-filtered over 2x2 pixels (:data:`PREFILTER`; done once per raw image when the caller
  passes a ``prefiltered`` cache) and remapped straight onto the output grid: a 2x2 box
  followed by bilinear interpolation has the same footprint as the reference's bilinear remap
  followed by a 2x area average, at a quarter of the remap work. When shrinking more, the remap
  runs on a grid ``SUPERSAMPLE`` (2) or more times the output size and is area-averaged down.
  Both keep the images within about one grey level (mean absolute difference) of the reference
  path; the labels never depend on the path.

A :class:`RectifyPlan` holds everything that depends only on the calibration and the spec
(maps, crop). :func:`plan_rectification` builds one; passing it to :func:`rectify_pair` (or
calling :meth:`RectifyPlan.apply`) makes repeated calls with one calibration cost only the
remaps. Nothing is cached globally, so results never depend on call history or on the process.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ConfigError, ImageError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop, crop_and_resize, largest_valid_rectangle
from calq_datagen.geometry.maps import (
    MAP_STRIDE,
    RemapMaps,
    grid_maps,
    rectification_maps,
    validity_mask,
)
from calq_datagen.geometry.mask import fast_crop
from calq_datagen.geometry.transforms import (
    DEFAULT_ALPHA,
    SIDES,
    Matrix,
    Rectification,
    check_alpha,
    stereo_rectify,
)

METHODS = ("fast", "reference")

SUPERSAMPLE = 2
"""When shrinking, the fast path remaps at this many times the output size, then area-averages."""
PREFILTER = 2
"""Box size of the fast path's raw-image prefilter when shrinking by about this factor."""
MILD_SHRINK = 1.5  # below this shrink ratio a given-crop plan samples the output grid directly
_PREFILTER_RANGE = (1.5, 2.5)  # shrink ratios handled by the prefilter instead of supersampling

Image = NDArray[np.uint8]
"""An (H, W) or (H, W, C) uint8 image."""
PrefilterCache = dict[tuple[str, int], tuple[Image, Image]]
"""Per raw pair: ``(side, box) -> (raw image, its prefiltered copy)``."""


def _check_output_size(output_size: Any) -> tuple[int, int] | None:
    if output_size is None:
        return None
    try:
        ow, oh = (int(v) for v in output_size)
        ok = [ow, oh] == [float(v) for v in output_size]
    except (TypeError, ValueError):
        ok = False
    if not ok or ow <= 0 or oh <= 0:
        raise ConfigError(
            f"output_size: expected (width, height) as two positive integers, got {output_size!r}"
        )
    return ow, oh


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ConfigError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    return method


@dataclass(frozen=True)
class RectificationSpec:
    """How a raw pair becomes a sample pair: the settings :func:`rectify_pair` takes.

    Checked at construction (:class:`ConfigError` naming the value); ``output_size`` is stored
    as a tuple of ints, ``alpha`` as a float.

    Attributes:
        output_size: ``(width, height)`` of the result, pixels; None: the raw size.
        alpha: free scaling of ``stereoRectify`` (fisheye ``balance``), in [0, 1].
        method: ``"fast"`` (lattice masks, maps folded onto the output grid) or
            ``"reference"`` (full-resolution maps, crop, resize); see the module docstring.
    """

    output_size: tuple[int, int] | None = None
    alpha: float = DEFAULT_ALPHA
    method: str = "fast"

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", _check_method(self.method))
        object.__setattr__(self, "output_size", _check_output_size(self.output_size))
        object.__setattr__(self, "alpha", check_alpha(self.alpha))

    def size_for(self, calib: StereoCalibration) -> tuple[int, int]:
        """``(width, height)`` of the result for ``calib``'s raw images."""
        return calib.image_size if self.output_size is None else self.output_size


DEFAULT_SPEC = RectificationSpec()
"""The raw size, :data:`~calq_datagen.geometry.transforms.DEFAULT_ALPHA`, ``"fast"``."""


@dataclass(frozen=True, eq=False)
class RectifiedPair:
    """A rectified, cropped and resized pair.

    Attributes:
        left, right: (h, w[, C]) uint8 images at the output size.
        crop: ``(x, y, w, h)`` of the common valid rectangle in the full-size rectified image.
    """

    left: Image
    right: Image
    crop: Crop


def _check_size(img: Image, calib: StereoCalibration, which: str) -> None:
    img = np.asarray(img)
    if img.ndim not in (2, 3) or img.dtype != np.uint8:
        raise ImageError(
            f"{which} image: expected an (H, W) or (H, W, C) uint8 array, "
            f"got shape {img.shape} dtype {img.dtype}"
        )
    h, w = img.shape[:2]
    if (w, h) != calib.image_size:
        W, H = calib.image_size
        raise ImageError(
            f"{which} image: expected {W}x{H} (the calibration's image size), got {w}x{h}"
        )


def _keep_channels(out: NDArray[Any], img: Image) -> Image:
    """``out`` with the channel axis OpenCV drops from (H, W, 1) images put back."""
    if img.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return np.asarray(out, dtype=np.uint8)


def _remap(img: Image, maps: RemapMaps) -> Image:
    map1, map2 = maps
    out = cv2.remap(
        img, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return _keep_channels(np.asarray(out), img)


# -- the fast path's grid ---------------------------------------------------------------------


def _fold_projection(P_rect: Matrix, crop: Crop, grid_size: tuple[int, int]) -> Matrix:
    """(3, 3) projection onto a grid of ``grid_size`` pixels spanning ``crop``.

    Grid pixel ``u`` covers full-size rectified ``x = x0 - 0.5 + (u + 0.5) * w / gw`` (the pixel
    area convention of ``cv2.resize``), likewise in y: the crop offset and the scale folded into
    the projection.
    """
    x0, y0, w, h = crop
    sx, sy = grid_size[0] / w, grid_size[1] / h
    A = np.array(
        [[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5], [0.0, 0.0, 1.0]]
    )
    folded: Matrix = A @ P_rect[:, :3]
    return folded


def _map_stride(crop: Crop, grid_size: tuple[int, int]) -> int:
    """Lattice spacing in grid pixels that spans about :data:`MAP_STRIDE` rectified pixels."""
    scale = min(grid_size[0] / crop.w, grid_size[1] / crop.h)
    return max(2, round(MAP_STRIDE * scale))


def prefilter_size(crop: Crop, output_size: tuple[int, int]) -> int:
    """Box prefilter of the fast path: :data:`PREFILTER` when shrinking by about 2, else 1."""
    ow, oh = output_size
    ratio = min(crop.w / ow, crop.h / oh)
    lo, hi = _PREFILTER_RANGE
    return PREFILTER if lo <= ratio < hi else 1


def prefilter(img: Image, k: int) -> Image:
    """``img`` averaged over ``k x k`` boxes; pixel ``p`` holds the box ending at ``p``.

    For even ``k`` the box centre sits half a pixel before ``p``: the fast path's maps add that
    half pixel back.
    """
    out = cv2.blur(img, (k, k), borderType=cv2.BORDER_REPLICATE)
    return _keep_channels(np.asarray(out), img)


def supersample_factor(crop: Crop, output_size: tuple[int, int]) -> int:
    """Remap-grid factor of the fast path for a crop resized to ``output_size``.

    1 unless shrinking (where the reference would area-average: the output no larger than the
    crop in both directions); then :data:`SUPERSAMPLE`, raised for strong shrinking so that the
    remap grid stays within about 2x of the crop's own resolution.
    """
    ow, oh = output_size
    if ow > crop.w or oh > crop.h or (ow, oh) == (crop.w, crop.h):
        return 1
    ratio = min(crop.w / ow, crop.h / oh)
    return max(SUPERSAMPLE, int(np.ceil(ratio / 2.0)))


# -- the plan ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RectifyPlan:
    """Everything :func:`rectify_pair` needs that does not depend on the pixels.

    Build with :func:`plan_rectification`; reuse for many pairs taken with one calibration.

    Attributes:
        calib: the calibration used to rectify (the one the rig believes).
        spec: the :class:`RectificationSpec` it was built for.
        rectification: its :class:`~calq_datagen.geometry.transforms.Rectification`.
        crop: ``(x, y, w, h)`` common valid rectangle in the full-size rectified image.
        output_size: ``(width, height)`` of the result (``spec``'s, or the raw size).
        supersample: remap-grid factor (fast path; 1 for the reference).
        maps_left, maps_right: ``(map1, map2)`` for :func:`cv2.remap` (fast: fixed-point maps of
            the remap grid; reference: full-size float32 maps).
        prefilter: box size applied to the raw images before the remap (fast path; 1: none).
        crop_given: True when the crop was given to :func:`plan_rectification` (a drift
            dataset's fixed crop) instead of computed from the masks.
    """

    calib: StereoCalibration
    spec: RectificationSpec
    rectification: Rectification
    crop: Crop
    output_size: tuple[int, int]
    supersample: int
    maps_left: RemapMaps
    maps_right: RemapMaps
    prefilter: int = 1
    crop_given: bool = False

    def matches(self, calib: StereoCalibration, spec: RectificationSpec) -> bool:
        """Whether this plan is the one :func:`plan_rectification` would build for the args."""
        return (
            self.spec.method == spec.method
            and self.output_size == spec.size_for(calib)
            and self.rectification.alpha == spec.alpha
            and not self.crop_given
            and (self.calib is calib or self.calib == calib)
        )

    def _source(self, img: Image, side: str, prefiltered: PrefilterCache | None) -> Image:
        if self.prefilter == 1:
            return img
        if prefiltered is None:
            return prefilter(img, self.prefilter)
        key = (side, self.prefilter)
        hit = prefiltered.get(key)
        # The cache holds the raw array itself, so its memory cannot be reused by another image
        # while the entry lives: the identity test is exact.
        if hit is None or hit[0] is not img:
            hit = (img, prefilter(img, self.prefilter))
            prefiltered[key] = hit
        return hit[1]

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(width, height)`` of the remap grid: the raw size (reference), else the output
        size times :attr:`supersample`."""
        if self.spec.method == "reference":
            return self.calib.image_size
        k = self.supersample
        return self.output_size[0] * k, self.output_size[1] * k

    @property
    def map_shift(self) -> float:
        """Half a pixel for an even prefilter box (see :func:`prefilter`), else 0."""
        return 0.5 if self.prefilter % 2 == 0 else 0.0

    def grid_projection(self, side: str) -> Matrix:
        """(3, 3) projection of ``side``'s rectified camera onto the remap grid: ``P[:, :3]``
        (reference), else with the crop and the scale folded in (:func:`_fold_projection`)."""
        P_rect = self.rectification.side(side)[1]
        if self.spec.method == "reference":
            full: Matrix = P_rect[:, :3]
            return full
        return _fold_projection(P_rect, self.crop, self.grid_size)

    def rectify_side(
        self,
        img: Image,
        side: str,
        prefiltered: PrefilterCache | None = None,
        maps: RemapMaps | None = None,
    ) -> Image:
        """One raw image prefiltered, remapped (with ``side``'s maps, or ``maps`` of the same
        grid, to which the caller has added :attr:`map_shift`), cropped or area-averaged to
        the output size: what :meth:`apply` does to each image."""
        own = self.maps_left if side == "left" else self.maps_right
        rect = _remap(self._source(img, side, prefiltered), own if maps is None else maps)
        if self.spec.method == "reference":
            return crop_and_resize(rect, self.crop, self.output_size)
        if self.supersample > 1:
            small = cv2.resize(rect, self.output_size, interpolation=cv2.INTER_AREA)
            return _keep_channels(np.asarray(small), img)
        return rect

    def check_pair(self, left: Image, right: Image) -> None:
        """Raise :class:`ImageError` unless both images are uint8 of the calibration's size."""
        _check_size(left, self.calib, "left")
        _check_size(right, self.calib, "right")

    def apply(
        self, left: Image, right: Image, prefiltered: PrefilterCache | None = None
    ) -> RectifiedPair:
        """Rectify, crop and resize one raw pair (see :func:`rectify_pair`)."""
        self.check_pair(left, right)
        return RectifiedPair(
            left=self.rectify_side(left, "left", prefiltered),
            right=self.rectify_side(right, "right", prefiltered),
            crop=self.crop,
        )


def _reference_plan(
    calib: StereoCalibration, spec: RectificationSpec, given: Crop | None
) -> RectifyPlan:
    """Full-size float maps, the masks from them, the crop; resize after the remap."""
    rect = stereo_rectify(calib, spec.alpha)
    maps_left, maps_right = rectification_maps(calib, rect)
    crop = given
    if crop is None:
        masks = [validity_mask(*m, calib.image_size) for m in (maps_left, maps_right)]
        W, H = calib.image_size
        crop = largest_valid_rectangle(masks, aspect=W / H)
    out_size = spec.size_for(calib)
    return RectifyPlan(
        calib, spec, rect, crop, out_size, 1, maps_left, maps_right, crop_given=given is not None
    )


def _fast_plan(
    calib: StereoCalibration, spec: RectificationSpec, given: Crop | None
) -> RectifyPlan:
    """Lattice masks and crop; fixed-point maps straight onto the remap grid."""
    rect = stereo_rectify(calib, spec.alpha)
    out_size = spec.size_for(calib)
    crop = fast_crop(calib, rect) if given is None else given
    box = prefilter_size(crop, out_size)
    k = 1 if box > 1 else supersample_factor(crop, out_size)
    if given is not None and min(crop.w / out_size[0], crop.h / out_size[1]) < MILD_SHRINK:
        # a drift dataset's fixed crop: its right maps are made per sample on this grid, so a
        # mild shrink is sampled directly (bilinear) instead of on a 2x grid, at a quarter of
        # the cost; left and right are processed alike
        k = 1
    grid = (out_size[0] * k, out_size[1] * k)
    shift = np.float32(0.5 if box % 2 == 0 else 0.0)  # the even box's centre, see prefilter()
    maps = []
    for side in SIDES:
        R_rect, P_rect = rect.side(side)
        P_grid = _fold_projection(P_rect, crop, grid)
        mx, my = grid_maps(calib, side, R_rect, P_grid, grid, _map_stride(crop, grid))
        if shift:
            mx += shift
            my += shift
        m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        maps.append((np.asarray(m1), np.asarray(m2)))
    return RectifyPlan(
        calib, spec, rect, crop, out_size, k, maps[0], maps[1], box, given is not None
    )


def plan_rectification(
    calib: StereoCalibration, spec: RectificationSpec = DEFAULT_SPEC, crop: Crop | None = None
) -> RectifyPlan:
    """The maps and the crop of :func:`rectify_pair` for one calibration.

    Args:
        calib: the calibration to rectify with.
        spec: output size, alpha and method, default :data:`DEFAULT_SPEC`.
        crop: a crop ``(x, y, w, h)`` in the full-size rectified image to use instead of the
            computed common valid rectangle (a drift dataset's fixed crop); such a plan never
            :meth:`~RectifyPlan.matches` a spec, so :func:`rectify_pair` does not take it.
    """
    if spec.method == "reference":
        return _reference_plan(calib, spec, crop)
    return _fast_plan(calib, spec, crop)


def rectify_pair(
    left: Image,
    right: Image,
    calib: StereoCalibration,
    spec: RectificationSpec = DEFAULT_SPEC,
    plan: RectifyPlan | None = None,
    prefiltered: PrefilterCache | None = None,
) -> RectifiedPair:
    """Rectify a raw pair with ``calib``, crop to the common valid rectangle, resize.

    This is the one function the dataset generator and ``calq-train check`` share.

    Args:
        left, right: raw images, (H, W) or (H, W, C) uint8, ``(W, H) == calib.image_size``.
        calib: the calibration the rig believes (possibly disturbed).
        spec: output size, alpha and method, default :data:`DEFAULT_SPEC`.
        plan: a :class:`RectifyPlan` from :func:`plan_rectification` for these arguments, to
            skip building maps again; one built for other arguments is rebuilt, not misused.
        prefiltered: a dict the caller keeps while it rectifies one raw pair many times (one
            frame, many disturbances): the fast path's prefiltered raw images are kept there
            and reused instead of being recomputed; it never changes the result.

    Returns:
        :class:`RectifiedPair` with images at the output size and the crop ``(x, y, w, h)`` in
        the full-size rectified image.

    Raises:
        ImageError: when an image is not uint8 or its size differs from ``calib.image_size``.
    """
    _check_size(left, calib, "left")
    _check_size(right, calib, "right")
    if plan is None or not plan.matches(calib, spec):
        plan = plan_rectification(calib, spec)
    return plan.apply(left, right, prefiltered)
