"""The pair validity crop (method section 4): the largest aspect-preserving valid rectangle.

The rectified images of a pair contain invalid (unmapped) pixels whose shape depends on the
disturbance. One axis-aligned rectangle is taken for the pair: the largest one that is valid in
every mask at once and has a given aspect ratio (the raw image's). Both images are then cropped
to it and resized to the output size.

The search uses an integral image of the invalid pixels: a rectangle is valid iff its box sum
is zero, which is four array reads per position. Feasibility is monotone in the height (a
rectangle of height ``h`` contains one of every smaller height with the same top-left corner,
because the width ``round(h * aspect)`` never decreases with ``h``), so the largest height is
found by galloping down from the tallest rectangle that fits the image, then bisecting. Checks
near the optimum are cheap because few positions remain for a tall rectangle.

Pure computation; no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_common.errors import CalibrationError, ImageError


class Crop(NamedTuple):
    """An axis-aligned rectangle in pixels: top-left ``(x, y)``, width ``w``, height ``h``."""

    x: int
    y: int
    w: int
    h: int

    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` slices that cut the rectangle out of an ``(H, W, ...)`` array."""
        return slice(self.y, self.y + self.h), slice(self.x, self.x + self.w)


def aspect_width(h: int, aspect: float) -> int:
    """Width (at least 1) of the rectangle of height ``h`` with ratio ``aspect = w / h``."""
    return int(max(1, round(h * aspect)))


def _invalid_map(masks: NDArray[Any] | Sequence[NDArray[Any]]) -> NDArray[np.uint8]:
    """(H, W) uint8, 1 where any mask is zero (the pixel is invalid somewhere)."""
    if isinstance(masks, np.ndarray):
        if masks.ndim == 2 and masks.dtype == bool:  # the common case: one pass
            invalid_one: NDArray[np.uint8] = np.logical_not(masks).view(np.uint8)
            return invalid_one
        masks = [masks]
    if len(masks) == 0:
        raise ValueError("expected at least one mask")
    shape = np.asarray(masks[0]).shape
    invalid = np.zeros(shape, dtype=bool)
    for m in masks:
        m = np.asarray(m)
        if m.ndim != 2 or m.shape != shape:
            raise ValueError(f"expected 2-D masks of one shape {shape}, got {m.shape}")
        invalid |= m == 0
    return invalid.view(np.uint8)


def _fits(integral: NDArray[np.int32], h: int, w: int) -> NDArray[np.bool_]:
    """(H-h+1, W-w+1) bool: True where the h x w rectangle with that top-left is valid.

    ``integral`` is the (H+1, W+1) int32 integral image of the invalid pixels.
    """
    S = integral
    fits: NDArray[np.bool_] = (S[h:, w:] - S[:-h, w:] - S[h:, :-w] + S[:-h, :-w]) == 0
    return fits


def largest_valid_rectangle(
    masks: NDArray[Any] | Sequence[NDArray[Any]], aspect: float | None = None
) -> Crop:
    """The largest rectangle of ratio ``aspect`` (width / height) valid in all ``masks``.

    Args:
        masks: one (H, W) mask or a sequence of them (bool or integer, non-zero = valid).
        aspect: ``w / h`` of the rectangle; default ``W / H`` of the masks. The width for a
            height ``h`` is ``round(h * aspect)`` (at least 1); heights whose width exceeds
            ``W`` are not considered.

    Returns:
        :class:`Crop` with the largest feasible height (exact for that width rule); among the
        top-left corners that fit, the one nearest their centroid (then the top-most, then
        the left-most). Every pixel inside is valid in every mask.

    Raises:
        CalibrationError: when no rectangle of that ratio, not even one pixel high, is valid.
    """
    invalid = _invalid_map(masks)
    H, W = invalid.shape
    if aspect is None:
        aspect = W / H
    if not np.isfinite(aspect) or aspect <= 0:
        raise ValueError(f"expected a positive aspect ratio, got {aspect!r}")
    integral = np.asarray(cv2.integral(invalid, sdepth=cv2.CV_32S), dtype=np.int32)

    def fits(h: int) -> bool:
        return bool(_fits(integral, h, aspect_width(h, aspect)).any())

    h_top = H
    while h_top > 1 and aspect_width(h_top, aspect) > W:
        h_top -= 1
    if aspect_width(h_top, aspect) > W:
        raise CalibrationError(f"no rectangle of aspect ratio {aspect:.4g} fits a {W}x{H} image")
    if fits(h_top):
        best = h_top
    else:
        # Gallop down from the top (checks of tall rectangles are cheap: few positions), then
        # bisect between the last height that failed and the first that fits.
        bad, step, good = h_top, 1, 0
        while True:
            h = max(1, h_top - step)
            if fits(h):
                good = h
                break
            bad = h
            if h == 1:
                break
            step *= 2
        if good == 0:
            raise CalibrationError(
                "no rectified pixel region of the raw aspect ratio is valid in both images "
                "(disturbance too large?)"
            )
        while bad - good > 1:
            mid = (good + bad) // 2
            if fits(mid):
                good = mid
            else:
                bad = mid
        best = good
    w = aspect_width(best, aspect)
    ys, xs = np.nonzero(_fits(integral, best, w))
    # The feasible top-left corners form a small region; its centroid is stable when the mask
    # changes by a pixel (an extreme point, e.g. the one nearest the image centre, is not:
    # along a slanted border it slides far). Take the feasible corner nearest the centroid.
    dist2 = (xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2
    k = int(np.argmin(dist2))
    return Crop(int(xs[k]), int(ys[k]), int(w), int(best))


def largest_common_rect(
    mask_left: NDArray[Any], mask_right: NDArray[Any], image_size: tuple[int, int]
) -> Crop:
    """The pair crop: :func:`largest_valid_rectangle` of both masks with the raw aspect ratio
    ``image_size = (W, H)``."""
    return largest_valid_rectangle([mask_left, mask_right], aspect=image_size[0] / image_size[1])


def resize_interpolation(src_size: tuple[int, int], dst_size: tuple[int, int]) -> int:
    """``cv2.INTER_AREA`` when shrinking in both directions, else ``cv2.INTER_LINEAR``.

    Sizes are ``(width, height)`` in pixels.
    """
    shrinking = dst_size[0] <= src_size[0] and dst_size[1] <= src_size[1]
    return cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR


def crop_and_resize(
    img: NDArray[np.uint8], crop: Crop, output_size: tuple[int, int]
) -> NDArray[np.uint8]:
    """``img`` (H, W[, C]) cut to ``crop`` and resized to ``output_size = (width, height)``.

    Area interpolation when shrinking, bilinear otherwise; no resampling at equal size.
    """
    x, y, w, h = crop
    if x < 0 or y < 0 or w <= 0 or h <= 0 or y + h > img.shape[0] or x + w > img.shape[1]:
        raise ImageError(f"crop {tuple(crop)} does not fit an image of shape {img.shape}")
    part = img[y : y + h, x : x + w]
    ow, oh = (int(v) for v in output_size)
    if (ow, oh) == (w, h):
        return np.ascontiguousarray(part)
    out = cv2.resize(part, (ow, oh), interpolation=resize_interpolation((w, h), (ow, oh)))
    if img.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return np.asarray(out, dtype=np.uint8)
