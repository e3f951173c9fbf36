"""The fast validity mask of a rectified pair, from coarse lattices, and the validity crops.

:func:`lattice_validity_mask` evaluates the rectification maps' sources on a lattice of spacing
:data:`MASK_STRIDE` only. Cells of the lattice that lie inside (or outside) the raw image with a
margin bounding the interpolation error are decided at once, only the pixels of the cells the
border crosses are interpolated, and the few within that margin of the border get their exact
source, so the mask never admits an invalid pixel and in practice equals the reference mask of
:func:`~calq_datagen.geometry.maps.full_validity_masks` (so do the crops, :func:`fast_crop` and
:func:`reference_crop`).

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop, largest_valid_rectangle
from calq_datagen.geometry.maps import (
    FloatMap,
    Mask,
    bounds,
    exact_sources,
    full_validity_masks,
    lattice_sources,
)
from calq_datagen.geometry.transforms import SIDES, Matrix, Rectification

MASK_STRIDE = 16
"""Lattice spacing (full-resolution pixels) of the fast path's validity masks."""
_MARGIN_SAFETY = 2.0  # factor on the estimated lattice interpolation error
_MARGIN_FLOOR_PX = 0.01  # float32 rounding of maps and of the lattice interpolation, pixels
_EXACT_TOL_PX = 1e-7  # bound on |projectPoints - initUndistortRectifyMap| before float32 rounding

Lattice = tuple[FloatMap, FloatMap]
"""``(x, y)`` sources at the lattice nodes, each (rows, cols) float32, raw pixels."""
Cells = tuple[NDArray[np.intp], NDArray[np.intp]]
"""``(rows, cols)`` (n,) indices of lattice cells."""


@dataclass(frozen=True, eq=False)
class _SideLattice:
    """One camera's lattice and what it decides about the cells.

    Attributes:
        side: ``"left"`` or ``"right"``.
        R_rect, P_rect: (3, 3) rotation and (3, 4) projection of the rectified camera.
        lattice: its sources, with one padding node on every side.
        margin: (cells_v, cells_u) bound on the interpolation error per cell, pixels.
        valid, invalid: (cells_v, cells_u) bool: cells certainly inside / outside.
    """

    side: str
    R_rect: Matrix
    P_rect: Matrix
    lattice: Lattice
    margin: NDArray[np.float64]
    valid: Mask
    invalid: Mask


def _curvature_margin(lat: Lattice) -> NDArray[np.float64]:
    """Per-cell bound (pixels) on the bilinear interpolation error of a lattice.

    ``lat`` is ``(x, y)``, each (rows, cols), with one padding node on every side. For a C2
    map on a cell of side ``s`` the error is at most ``(s^2 / 8) (max |f_xx| + max |f_yy|)``;
    ``s^2 f''`` is estimated by the second differences at the cell's corners, times a safety
    factor.

    Returns:
        (rows - 3, cols - 3) margins of the cells between interior nodes (inf where the lattice
        is not finite).
    """
    curvatures = []
    for f in lat:
        inner = f[1:-1, 1:-1]
        d = np.abs(f[1:-1, 2:] - 2.0 * inner + f[1:-1, :-2])
        d += np.abs(f[2:, 1:-1] - 2.0 * inner + f[:-2, 1:-1])
        curvatures.append(d)
    dd = np.maximum(curvatures[0], curvatures[1])
    dd = np.maximum(np.maximum(dd[:-1, :-1], dd[:-1, 1:]), np.maximum(dd[1:, :-1], dd[1:, 1:]))
    dd[~np.isfinite(dd)] = np.inf
    margin: NDArray[np.float64] = _MARGIN_SAFETY * dd / 8.0 + _MARGIN_FLOOR_PX
    return margin


def _cell_corners(f: FloatMap) -> tuple[FloatMap, FloatMap, FloatMap, FloatMap]:
    """Corner node values (top-left, top-right, bottom-left, bottom-right) of the cells
    between interior nodes of one lattice coordinate ``f`` (rows, cols)."""
    inner = f[1:-1, 1:-1]
    return inner[:-1, :-1], inner[:-1, 1:], inner[1:, :-1], inner[1:, 1:]


def _classify_cells(
    lat: Lattice, margin: NDArray[np.float64], raw_size: tuple[int, int]
) -> tuple[Mask, Mask]:
    """``(valid, invalid)`` (cells_v, cells_u) bool: cells certainly inside / outside.

    Inside: every corner source at least ``margin`` inside the raw image. Outside: all four
    corners beyond the same edge by more than ``margin``. NaN corners are neither.
    """
    valid = np.ones(margin.shape, dtype=bool)
    invalid = np.zeros(margin.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        for f, n in zip(lat, raw_size, strict=True):
            a, b, c, d = _cell_corners(f)
            lo = np.minimum(np.minimum(a, b), np.minimum(c, d))
            hi = np.maximum(np.maximum(a, b), np.maximum(c, d))
            b_lo, b_hi = bounds(n)
            valid &= (lo >= b_lo + margin) & (hi <= b_hi - margin)
            invalid |= (hi < b_lo - margin) | (lo > b_hi + margin)
    return valid, invalid


def _side_lattice(
    calib: StereoCalibration, rect: Rectification, side: str, stride: int
) -> _SideLattice:
    """The lattice of one camera: nodes at ``x = stride * (j - 1)``, ``j = 0 .. cells + 2``."""
    W, H = calib.image_size
    nu, nv = (W - 1) // stride + 1, (H - 1) // stride + 1
    R_rect, P_rect = rect.side(side)
    lat = lattice_sources(calib, side, R_rect, P_rect, stride, -float(stride), (nv + 3, nu + 3))
    margin = _curvature_margin(lat)
    valid, invalid = _classify_cells(lat, margin, calib.image_size)
    return _SideLattice(side, R_rect, P_rect, lat, margin, valid, invalid)


def _bilinear_weights(s: int) -> NDArray[np.float32]:
    """(4, s*s) bilinear weights of a cell's pixels with respect to its four corners
    (top-left, top-right, bottom-left, bottom-right); pixels in row-major order."""
    t = np.arange(s, dtype=np.float32) / s
    wy, wx = (a.reshape(-1) for a in np.meshgrid(t, t, indexing="ij"))
    return np.stack([(1 - wy) * (1 - wx), (1 - wy) * wx, wy * (1 - wx), wy * wx])


def lattice_validity_mask(
    calib: StereoCalibration,
    rect: Rectification,
    sides: tuple[str, ...] = SIDES,
    stride: int = MASK_STRIDE,
) -> Mask:
    """(H, W) bool validity of the full-size rectified image(s), from coarse lattices.

    The source coordinates are computed on a lattice of spacing ``stride`` only. Cells whose
    four corners are all valid (or all beyond one edge of the raw image) with a margin that
    bounds the interpolation error (:func:`_curvature_margin`) are filled at once; in the cells
    the border crosses, each pixel is classified from the interpolated source, and the few
    pixels within the margin of the border are decided by their exact source
    (:func:`~calq_datagen.geometry.maps.exact_sources`), rounded to float32 like the maps, with
    a guard of ``_EXACT_TOL_PX`` against the two double computations differing. The result is
    therefore never larger than the reference mask of
    :func:`~calq_datagen.geometry.maps.full_validity_masks` and in practice equal to it. With
    several ``sides`` the result is the intersection.
    """
    W, H = calib.image_size
    s = int(stride)
    nu, nv = (W - 1) // s + 1, (H - 1) // s + 1  # cells
    per_side = [_side_lattice(calib, rect, side, s) for side in sides]
    cells_valid = np.logical_and.reduce([p.valid for p in per_side])
    cells_invalid = np.logical_or.reduce([p.invalid for p in per_side])
    mask = np.empty((nv, s, nu, s), dtype=bool)
    mask[:] = cells_valid[:, None, :, None]
    vs, js = np.nonzero(~cells_valid & ~cells_invalid)
    if vs.size:
        weights = _bilinear_weights(s)
        pix = np.ones((vs.size, s * s), dtype=bool)
        for p in per_side:
            todo = np.flatnonzero(~p.valid[vs, js])  # border cells not already valid for p
            if todo.size:
                pix[todo] &= _border_pixels(calib, p, (vs[todo], js[todo]), weights, s)
        mask[vs, :, js, :] = pix.reshape(-1, s, s)
    return np.ascontiguousarray(mask.reshape(nv * s, nu * s)[:H, :W])


def _border_pixels(
    calib: StereoCalibration,
    p: _SideLattice,
    cells: Cells,
    weights: NDArray[np.float32],
    s: int,
) -> NDArray[np.bool_]:
    """(n, s*s) bool validity, for camera ``p``, of the pixels of the n ``cells`` (rows, cols).

    ``weights`` (4, s*s) are the bilinear weights of the pixels with respect to the cell's
    corners; ``p.margin`` bounds the interpolation error in each cell.
    """
    cv, cu = cells
    m = p.margin[cells][:, None]
    sure = np.ones((cv.size, s * s), dtype=bool)
    maybe = np.ones((cv.size, s * s), dtype=bool)
    with np.errstate(invalid="ignore"):
        for f, n in zip(p.lattice, calib.image_size, strict=True):
            inner = f[1:-1, 1:-1]
            corners = np.stack(
                [inner[cv, cu], inner[cv, cu + 1], inner[cv + 1, cu], inner[cv + 1, cu + 1]], 1
            )
            b_lo, b_hi = bounds(n)
            mid, half = (float(b_lo) + float(b_hi)) / 2.0, (float(b_hi) - float(b_lo)) / 2.0
            dist = np.abs(corners @ weights - mid)  # from the raw image's centre line
            sure &= dist <= half - m
            maybe &= dist <= half + m
    k_cell, k_pix = np.nonzero(maybe & ~sure)
    if k_cell.size:
        xs = cu[k_cell] * s + k_pix % s
        ys = cv[k_cell] * s + k_pix // s
        exact = exact_sources(calib, p.side, p.R_rect, p.P_rect, xs, ys)
        (x_lo, x_hi), (y_lo, y_hi) = (bounds(n) for n in calib.image_size)
        with np.errstate(invalid="ignore"):
            lo32 = (exact - _EXACT_TOL_PX).astype(np.float32)
            hi32 = (exact + _EXACT_TOL_PX).astype(np.float32)
            sure[k_cell, k_pix] = (
                (lo32[:, 0] >= x_lo)
                & (hi32[:, 0] <= x_hi)
                & (lo32[:, 1] >= y_lo)
                & (hi32[:, 1] <= y_hi)
            )
    return sure


def fast_crop(calib: StereoCalibration, rect: Rectification) -> Crop:
    """The common valid rectangle from lattice masks (never contains an invalid pixel)."""
    mask = lattice_validity_mask(calib, rect)
    W, H = calib.image_size
    return largest_valid_rectangle(mask, aspect=W / H)


def reference_crop(calib: StereoCalibration, rect: Rectification) -> Crop:
    """The common valid rectangle from the full-resolution masks."""
    W, H = calib.image_size
    return largest_valid_rectangle(list(full_validity_masks(calib, rect)), aspect=W / H)
