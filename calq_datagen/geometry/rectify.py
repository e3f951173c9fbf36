"""Re-rectification of a raw stereo pair (method section 4), pinhole and fisheye.

Frames: ``R1`` (``R_rect_left``) takes a point from the unrectified left camera frame into the
rectified left frame, ``R2`` (``R_rect_right``) likewise for the right camera; ``P1, P2`` (3, 4)
project rectified-frame points to rectified pixels. A rectification map gives, for each
rectified pixel, the raw-image coordinate it is sampled from; a rectified pixel is *valid* when
that coordinate lies inside the raw image, ``0 <= x <= W - 1`` and ``0 <= y <= H - 1`` (up to
:data:`VALID_TOL_PX` of float round-off), so that every bilinear tap is a real pixel.

:func:`rectify_pair` is the one function the dataset generator and ``calq-train check`` share:
rectify with the calibration the rig believes, crop both images to the largest common valid
rectangle of the raw aspect ratio (:mod:`calq_datagen.geometry.crop`), resize to the output size.
Two methods give the same images within interpolation noise:

- ``"reference"``: full-resolution ``initUndistortRectifyMap`` + ``remap`` of both images, the
  masks from those maps, the crop, then ``resize`` (area when shrinking, bilinear otherwise).
- ``"fast"``: the validity masks come from source coordinates evaluated on a coarse lattice
  (:func:`lattice_validity_mask`): cells of the lattice that lie inside (or outside) the raw
  image with a margin bounding the interpolation error are decided at once, only the pixels of
  the cells the border crosses are interpolated, and the few within that margin of the border
  get their exact source, so the mask never admits an invalid pixel and in practice equals the
  reference mask (so do the crops). The crop offset and the scale are then folded into new
  projection matrices ``P1', P2'`` (:func:`_fold_projection`) so that the maps are built
  directly for the output pixels (again from a lattice, upsampled by ``cv2.resize``), and each
  image is remapped once. When shrinking by about two (a half-size output), the raw images are
  first box-filtered over 2x2 pixels (:data:`PREFILTER`; done once per raw image when the
  caller passes a ``prefiltered`` cache) and remapped straight onto the output grid: a 2x2 box
  followed by bilinear interpolation has the same footprint as the reference's bilinear remap
  followed by a 2x area average, at a quarter of the remap work. When shrinking more, the remap
  runs on a grid ``SUPERSAMPLE`` (2) or more times the output size and is area-averaged down.
  Both keep the images within about one grey level (mean absolute difference) of the reference
  path; the labels never depend on the path.

A :class:`RectifyPlan` holds everything that depends only on the calibration and the sizes
(maps, crop). :func:`plan_rectification` builds one; passing it to :func:`rectify_pair` (or
calling :meth:`RectifyPlan.apply`) makes repeated calls with one calibration cost only the
remaps. Nothing is cached globally, so results never depend on call history or on the process.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calq_common.errors import ConfigError, ImageError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop, crop_and_resize, largest_valid_rectangle

DEFAULT_ALPHA = 0.0
"""Default free-scaling parameter: ``alpha`` of ``cv2.stereoRectify`` (radtan) or ``balance``
of ``cv2.fisheye.stereoRectify`` (equidistant). 0 zooms in so that (nearly) only valid pixels
remain; the validity crop removes the rest."""

METHODS = ("fast", "reference")

MASK_STRIDE = 16
"""Lattice spacing (full-resolution pixels) of the fast path's validity masks."""
MAP_STRIDE = 8
"""Lattice spacing of the fast path's rectification maps, in full-size rectified pixels
(bilinear interpolation error about 0.01 px for KITTI's lens)."""
SUPERSAMPLE = 2
"""When shrinking, the fast path remaps at this many times the output size, then area-averages."""
PREFILTER = 2
"""Box size of the fast path's raw-image prefilter when shrinking by about this factor."""
_PREFILTER_RANGE = (1.5, 2.5)  # shrink ratios handled by the prefilter instead of supersampling
VALID_TOL_PX = 1e-3
"""Round-off allowed at the raw image's edges: an identity map computes 319.00003 for column 319.
``cv2.remap`` quantises positions to 1/32 px, so such a source reads the edge pixel itself."""
_MARGIN_SAFETY = 2.0  # factor on the estimated lattice interpolation error
_MARGIN_FLOOR_PX = 0.01  # float32 rounding of maps and of the lattice interpolation, pixels
_EXACT_TOL_PX = 1e-7  # bound on |projectPoints - initUndistortRectifyMap| before float32 rounding


# -- rectifying transforms --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Rectification:
    """Output of ``stereoRectify`` for one calibration.

    Attributes:
        R1, R2: (3, 3) float64 rectifying rotations ``R_rect_left``, ``R_rect_right``
            (unrectified camera frame -> rectified frame). They depend only on the extrinsics.
        P1, P2: (3, 4) float64 projection matrices of the rectified cameras, pixels; ``P2[0, 3]
            = fx * Tx`` (Tx the rectified baseline, metres). ``CALIB_ZERO_DISPARITY``: both
            share the principal point.
        Q: (4, 4) float64 disparity-to-depth matrix.
        image_size: ``(width, height)`` of the rectified images (the raw size), pixels.
        alpha: the free-scaling parameter (``balance`` for fisheye) used.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    image_size: tuple[int, int]
    alpha: float


def _check_alpha(alpha: float) -> float:
    a = float(alpha)
    if not np.isfinite(a) or not 0.0 <= a <= 1.0:
        raise ConfigError(f"alpha: expected a number in [0, 1], got {alpha!r}")
    return a


def _distortion(calib: StereoCalibration, D: np.ndarray) -> np.ndarray:
    if calib.distortion_model == "equidistant":
        return D.reshape(4, 1)
    return D if D.size else np.zeros(5)


def _camera(calib: StereoCalibration, side: str) -> tuple[np.ndarray, np.ndarray]:
    """``(K, D)`` of the ``"left"`` or ``"right"`` camera, D shaped for OpenCV."""
    if side == "left":
        return calib.K_left, _distortion(calib, calib.D_left)
    if side == "right":
        return calib.K_right, _distortion(calib, calib.D_right)
    raise ValueError(f"side: expected 'left' or 'right', got {side!r}")


def _stereo_rectify_cv(
    calib: StereoCalibration, R_right_left: np.ndarray, T_right_left: np.ndarray, alpha: float
) -> tuple[np.ndarray, ...]:
    """``(R1, R2, P1, P2, Q)`` of ``calib``'s intrinsics with the given extrinsics."""
    size = calib.image_size
    D1 = _distortion(calib, calib.D_left)
    D2 = _distortion(calib, calib.D_right)
    T = np.asarray(T_right_left, dtype=np.float64).reshape(3, 1)
    R = np.asarray(R_right_left, dtype=np.float64)
    if calib.distortion_model == "equidistant":
        return cv2.fisheye.stereoRectify(
            calib.K_left,
            D1,
            calib.K_right,
            D2,
            size,
            R,
            T,
            cv2.fisheye.CALIB_ZERO_DISPARITY,
            newImageSize=size,
            balance=alpha,
            fov_scale=1.0,
        )
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        calib.K_left,
        D1,
        calib.K_right,
        D2,
        size,
        R,
        T,
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
    )
    return R1, R2, P1, P2, Q


def stereo_rectify(calib: StereoCalibration, alpha: float = DEFAULT_ALPHA) -> Rectification:
    """Rectifying rotations and projections of ``calib`` (``CALIB_ZERO_DISPARITY``).

    ``radtan``: ``cv2.stereoRectify(..., alpha=alpha)``; ``equidistant``:
    ``cv2.fisheye.stereoRectify(..., balance=alpha, fov_scale=1)``. The rectified size is the
    raw size.

    Args:
        calib: the calibration (the one the rig believes).
        alpha: free scaling in [0, 1], default :data:`DEFAULT_ALPHA`.
    """
    alpha = _check_alpha(alpha)
    R1, R2, P1, P2, Q = _stereo_rectify_cv(calib, calib.R_right_left, calib.T_right_left, alpha)
    return Rectification(
        R1=np.asarray(R1, dtype=np.float64),
        R2=np.asarray(R2, dtype=np.float64),
        P1=np.asarray(P1, dtype=np.float64),
        P2=np.asarray(P2, dtype=np.float64),
        Q=np.asarray(Q, dtype=np.float64),
        image_size=calib.image_size,
        alpha=alpha,
    )


def rectifying_rotations(
    calib: StereoCalibration, R_right_left: np.ndarray, T_right_left: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(R1, R2)`` of ``stereoRectify`` for ``calib``'s cameras with other extrinsics.

    Equal to ``stereo_rectify(calib.with_extrinsics(R, T)).R1, .R2`` without building a
    calibration; the rotations depend neither on ``alpha`` nor on the intrinsics.
    """
    R1, R2, *_ = _stereo_rectify_cv(calib, R_right_left, T_right_left, DEFAULT_ALPHA)
    return np.asarray(R1, dtype=np.float64), np.asarray(R2, dtype=np.float64)


# -- maps and validity ------------------------------------------------------------------------


def undistort_rectify_map(
    calib: StereoCalibration,
    side: str,
    R_rect: np.ndarray,
    P_rect: np.ndarray,
    size: tuple[int, int],
    m1type: int = cv2.CV_32FC1,
) -> tuple[np.ndarray, np.ndarray]:
    """``initUndistortRectifyMap`` (or its fisheye counterpart) for one camera of ``calib``.

    Args:
        calib: the calibration.
        side: ``"left"`` or ``"right"``.
        R_rect: (3, 3) rectifying rotation of that camera.
        P_rect: (3, 3) or (3, 4) projection of the rectified camera; only ``[:, :3]`` is used.
        size: ``(width, height)`` of the map, pixels.
        m1type: ``cv2.CV_32FC1`` (two (h, w) float32 maps: source x, source y) or
            ``cv2.CV_16SC2`` (fixed-point maps for :func:`cv2.remap`).
    """
    K, D = _camera(calib, side)
    P = np.ascontiguousarray(P_rect[:, :3], dtype=np.float64)
    size = (int(size[0]), int(size[1]))
    if calib.distortion_model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(K, D, R_rect, P, size, m1type)
    return cv2.initUndistortRectifyMap(K, D, R_rect, P, size, m1type)


def _bounds(n: int) -> tuple[np.float32, np.float32]:
    """Valid source range ``[lo, hi]`` along a raw axis of ``n`` pixels (float32, as the maps)."""
    return np.float32(-VALID_TOL_PX), np.float32(n - 1 + VALID_TOL_PX)


def validity_mask(map_x: np.ndarray, map_y: np.ndarray, raw_size: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: rectified pixels whose source lies inside the raw image.

    Args:
        map_x, map_y: (h, w) float source coordinates in the raw image, pixels.
        raw_size: ``(W, H)`` of the raw image; inside is ``[0, W-1] x [0, H-1]`` up to
            :data:`VALID_TOL_PX`.
    """
    (x_lo, x_hi), (y_lo, y_hi) = _bounds(raw_size[0]), _bounds(raw_size[1])
    return (map_x >= x_lo) & (map_x <= x_hi) & (map_y >= y_lo) & (map_y <= y_hi)


valid_mask = validity_mask  # the name bench/ and others use


# -- the result -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RectifiedPair:
    """A rectified, cropped and resized pair.

    Attributes:
        left, right: (h, w[, C]) uint8 images at the output size.
        crop: ``(x, y, w, h)`` of the common valid rectangle in the full-size rectified image.
    """

    left: np.ndarray
    right: np.ndarray
    crop: Crop


def _check_size(img: np.ndarray, calib: StereoCalibration, which: str) -> None:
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


def _output_size(calib: StereoCalibration, output_size: tuple[int, int] | None) -> tuple[int, int]:
    if output_size is None:
        return calib.image_size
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


# -- the reference path -----------------------------------------------------------------------


def _side_transform(rect: Rectification, side: str) -> tuple[np.ndarray, np.ndarray]:
    return (rect.R1, rect.P1) if side == "left" else (rect.R2, rect.P2)


def rectification_maps(
    calib: StereoCalibration, rect: Rectification, m1type: int = cv2.CV_32FC1
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Full-size maps ``((map_x, map_y) left, (map_x, map_y) right)`` of ``rect``.

    With ``cv2.CV_32FC1`` each map is (H, W) float32 raw-image coordinates, pixels.
    """
    out = []
    for side in ("left", "right"):
        R_rect, P_rect = _side_transform(rect, side)
        out.append(undistort_rectify_map(calib, side, R_rect, P_rect, calib.image_size, m1type))
    return out[0], out[1]


def full_validity_masks(
    calib: StereoCalibration, rect: Rectification
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool validity masks of the left and right full-size rectified images.

    Built from the full-resolution float maps (the reference definition of validity).
    """
    (lx, ly), (rx, ry) = rectification_maps(calib, rect)
    return validity_mask(lx, ly, calib.image_size), validity_mask(rx, ry, calib.image_size)


def _remap(img: np.ndarray, map1: np.ndarray, map2: np.ndarray | None) -> np.ndarray:
    out = cv2.remap(
        img, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    if img.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return out


# -- the fast path: lattices ------------------------------------------------------------------


def _lattice(
    calib: StereoCalibration,
    side: str,
    R_rect: np.ndarray,
    P_grid: np.ndarray,
    stride: int,
    offset: float,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates at the nodes ``X = stride * j + offset`` (same rule in y).

    Args:
        P_grid: (3, 3+) projection onto the grid the nodes live on (rectified pixels).
        shape: ``(rows, cols)`` of the lattice.

    Returns:
        ``(x, y)``, each (rows, cols) float32: the source in the raw image, pixels.
    """
    B = np.array(
        [[1.0 / stride, 0.0, -offset / stride], [0.0, 1.0 / stride, -offset / stride], [0, 0, 1]]
    )
    return undistort_rectify_map(
        calib, side, R_rect, B @ P_grid[:, :3], (shape[1], shape[0]), cv2.CV_32FC1
    )


def _curvature_margin(lat: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Per-cell bound (pixels) on the bilinear interpolation error of a lattice.

    ``lat`` is ``(x, y)``, each (rows, cols), with one padding node on every side. For a C2
    map on a cell of side ``s`` the error is at most ``(s^2 / 8) (max |f_xx| + max |f_yy|)``;
    ``s^2 f''`` is estimated by the second differences at the cell's corners, times a safety
    factor.

    Returns:
        (rows - 3, cols - 3) margins of the cells between interior nodes (inf where the lattice
        is not finite).
    """
    dd = None
    for f in lat:
        inner = f[1:-1, 1:-1]
        d = np.abs(f[1:-1, 2:] - 2.0 * inner + f[1:-1, :-2])
        d += np.abs(f[2:, 1:-1] - 2.0 * inner + f[:-2, 1:-1])
        dd = d if dd is None else np.maximum(dd, d)
    dd = np.maximum(np.maximum(dd[:-1, :-1], dd[:-1, 1:]), np.maximum(dd[1:, :-1], dd[1:, 1:]))
    dd[~np.isfinite(dd)] = np.inf
    return _MARGIN_SAFETY * dd / 8.0 + _MARGIN_FLOOR_PX


def _cell_corners(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Corner node values (top-left, top-right, bottom-left, bottom-right) of the cells
    between interior nodes of one lattice coordinate ``f`` (rows, cols)."""
    inner = f[1:-1, 1:-1]
    return inner[:-1, :-1], inner[:-1, 1:], inner[1:, :-1], inner[1:, 1:]


def _classify_cells(
    lat: tuple[np.ndarray, np.ndarray], margin: np.ndarray, raw_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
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
            b_lo, b_hi = _bounds(n)
            valid &= (lo >= b_lo + margin) & (hi <= b_hi - margin)
            invalid |= (hi < b_lo - margin) | (lo > b_hi + margin)
    return valid, invalid


def exact_sources(
    calib: StereoCalibration,
    side: str,
    R_rect: np.ndarray,
    P_rect: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
) -> np.ndarray:
    """(N, 2) float64 raw-image sources of rectified pixels ``(xs, ys)``, as the maps define them.

    The ray ``(P_rect[:, :3] @ R_rect)^-1 (x, y, 1)`` projected with the camera's intrinsics and
    distortion (``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``): the same formula
    :func:`undistort_rectify_map` evaluates, before its rounding to float32.
    """
    iR = np.linalg.inv(P_rect[:, :3] @ R_rect)
    pts = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)
    rays = pts @ iR.T
    K, D = _camera(calib, side)
    zero = np.zeros(3)
    if calib.distortion_model == "equidistant":
        img, _ = cv2.fisheye.projectPoints(rays.reshape(1, -1, 3), zero, zero, K, D)
    else:
        img, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, D)
    return img.reshape(-1, 2)


def lattice_validity_mask(
    calib: StereoCalibration,
    rect: Rectification,
    sides: tuple[str, ...] = ("left", "right"),
    stride: int = MASK_STRIDE,
) -> np.ndarray:
    """(H, W) bool validity of the full-size rectified image(s), from coarse lattices.

    The source coordinates are computed on a lattice of spacing ``stride`` only. Cells whose
    four corners are all valid (or all beyond one edge of the raw image) with a margin that
    bounds the interpolation error (:func:`_curvature_margin`) are filled at once; in the cells
    the border crosses, each pixel is classified from the interpolated source, and the few
    pixels within the margin of the border are decided by their exact source
    (:func:`exact_sources`), rounded to float32 like the maps, with a guard of
    ``_EXACT_TOL_PX`` against the two double computations differing. The result is therefore
    never larger than the reference mask of :func:`full_validity_masks` and in practice equal
    to it. With several ``sides`` the result is the intersection.
    """
    W, H = calib.image_size
    s = int(stride)
    nu, nv = (W - 1) // s + 1, (H - 1) // s + 1  # cells; nodes at x = s * (j - 1), j = 0..nu+2
    per_side = []
    for side in sides:
        R_rect, P_rect = _side_transform(rect, side)
        lat = _lattice(calib, side, R_rect, P_rect, s, -float(s), (nv + 3, nu + 3))
        margin = _curvature_margin(lat)
        valid, invalid = _classify_cells(lat, margin, calib.image_size)
        per_side.append((side, R_rect, P_rect, lat, margin, valid, invalid))
    cells_valid = np.logical_and.reduce([p[5] for p in per_side])
    cells_invalid = np.logical_or.reduce([p[6] for p in per_side])
    mask = np.empty((nv, s, nu, s), dtype=bool)
    mask[:] = cells_valid[:, None, :, None]
    vs, js = np.nonzero(~cells_valid & ~cells_invalid)
    if vs.size:
        t = np.arange(s, dtype=np.float32) / s
        wy, wx = (a.reshape(-1) for a in np.meshgrid(t, t, indexing="ij"))
        weights = np.stack([(1 - wy) * (1 - wx), (1 - wy) * wx, wy * (1 - wx), wy * wx])
        pix = np.ones((vs.size, s * s), dtype=bool)
        for side, R_rect, P_rect, lat, margin, valid, _ in per_side:
            todo = np.flatnonzero(~valid[vs, js])  # border cells not already valid for this side
            if todo.size:
                cells = (vs[todo], js[todo])
                pix[todo] &= _border_pixels(
                    calib, side, R_rect, P_rect, lat, margin[cells], weights, cells, s
                )
        mask[vs, :, js, :] = pix.reshape(-1, s, s)
    return np.ascontiguousarray(mask.reshape(nv * s, nu * s)[:H, :W])


def _border_pixels(
    calib: StereoCalibration,
    side: str,
    R_rect: np.ndarray,
    P_rect: np.ndarray,
    lat: tuple[np.ndarray, np.ndarray],
    margin: np.ndarray,
    weights: np.ndarray,
    cells: tuple[np.ndarray, np.ndarray],
    s: int,
) -> np.ndarray:
    """(n, s*s) bool validity, for one camera, of the pixels of the n ``cells`` (rows, cols).

    ``margin`` (n,) bounds the interpolation error in each cell; ``weights`` (4, s*s) are the
    bilinear weights of the pixels with respect to the cell's corners.
    """
    cv, cu = cells
    m = margin[:, None]
    sure = np.ones((cv.size, s * s), dtype=bool)
    maybe = np.ones((cv.size, s * s), dtype=bool)
    with np.errstate(invalid="ignore"):
        for f, n in zip(lat, calib.image_size, strict=True):
            inner = f[1:-1, 1:-1]
            corners = np.stack(
                [inner[cv, cu], inner[cv, cu + 1], inner[cv + 1, cu], inner[cv + 1, cu + 1]], 1
            )
            b_lo, b_hi = _bounds(n)
            mid, half = (float(b_lo) + float(b_hi)) / 2.0, (float(b_hi) - float(b_lo)) / 2.0
            dist = np.abs(corners @ weights - mid)  # from the raw image's centre line
            sure &= dist <= half - m
            maybe &= dist <= half + m
    k_cell, k_pix = np.nonzero(maybe & ~sure)
    if k_cell.size:
        xs = cu[k_cell] * s + k_pix % s
        ys = cv[k_cell] * s + k_pix // s
        exact = exact_sources(calib, side, R_rect, P_rect, xs, ys)
        (x_lo, x_hi), (y_lo, y_hi) = (_bounds(n) for n in calib.image_size)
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


def _fold_projection(P_rect: np.ndarray, crop: Crop, grid_size: tuple[int, int]) -> np.ndarray:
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
    return A @ P_rect[:, :3]


def _map_stride(crop: Crop, grid_size: tuple[int, int]) -> int:
    """Lattice spacing in grid pixels that spans about :data:`MAP_STRIDE` rectified pixels."""
    scale = min(grid_size[0] / crop.w, grid_size[1] / crop.h)
    return max(2, round(MAP_STRIDE * scale))


def grid_maps(
    calib: StereoCalibration,
    side: str,
    R_rect: np.ndarray,
    P_grid: np.ndarray,
    grid_size: tuple[int, int],
    stride: int = MAP_STRIDE,
) -> tuple[np.ndarray, np.ndarray]:
    """Source ``x`` and ``y`` ((gh, gw) float32 each) for every pixel of a grid, from a lattice.

    Nodes sit at grid ``X = stride * j + (stride - 1) / 2 - stride`` so that an exact
    ``stride``-fold bilinear ``cv2.resize`` of the lattice lands on the grid pixels; one node of
    padding on each side keeps the image borders interpolated, not clamped.
    """
    gw, gh = grid_size
    s = int(stride)
    off = (s - 1) / 2.0 - s
    cols, rows = -(-gw // s) + 2, -(-gh // s) + 2
    maps = []
    for f in _lattice(calib, side, R_rect, P_grid, s, off, (rows, cols)):
        # one coordinate at a time: faster than a two-channel resize
        up = cv2.resize(f, (cols * s, rows * s), interpolation=cv2.INTER_LINEAR)
        maps.append(up[s : s + gh, s : s + gw])
    return maps[0], maps[1]


# -- the plan ---------------------------------------------------------------------------------


def prefilter_size(crop: Crop, output_size: tuple[int, int]) -> int:
    """Box prefilter of the fast path: :data:`PREFILTER` when shrinking by about 2, else 1."""
    ow, oh = output_size
    ratio = min(crop.w / ow, crop.h / oh)
    lo, hi = _PREFILTER_RANGE
    return PREFILTER if lo <= ratio < hi else 1


def prefilter(img: np.ndarray, k: int) -> np.ndarray:
    """``img`` averaged over ``k x k`` boxes; pixel ``p`` holds the box ending at ``p``.

    For even ``k`` the box centre sits half a pixel before ``p``: the fast path's maps add that
    half pixel back.
    """
    out = cv2.blur(img, (k, k), borderType=cv2.BORDER_REPLICATE)
    if img.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return out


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


@dataclass(frozen=True, eq=False)
class RectifyPlan:
    """Everything :func:`rectify_pair` needs that does not depend on the pixels.

    Build with :func:`plan_rectification`; reuse for many pairs taken with one calibration.

    Attributes:
        calib: the calibration used to rectify (the one the rig believes).
        rectification: its :class:`Rectification`.
        crop: ``(x, y, w, h)`` common valid rectangle in the full-size rectified image.
        output_size: ``(width, height)`` of the result.
        method: ``"fast"`` or ``"reference"``.
        supersample: remap-grid factor (fast path; 1 for the reference).
        prefilter: box size applied to the raw images before the remap (fast path; 1: none).
        maps_left, maps_right: ``(map1, map2)`` for :func:`cv2.remap` (fast: fixed-point maps of
            the remap grid; reference: full-size float32 maps).
    """

    calib: StereoCalibration
    rectification: Rectification
    crop: Crop
    output_size: tuple[int, int]
    method: str
    supersample: int
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    prefilter: int = 1

    def matches(
        self,
        calib: StereoCalibration,
        output_size: tuple[int, int] | None,
        alpha: float,
        method: str,
    ) -> bool:
        """Whether this plan is the one :func:`plan_rectification` would build for the args."""
        return (
            self.method == method
            and self.output_size == _output_size(calib, output_size)
            and self.rectification.alpha == float(alpha)
            and (self.calib is calib or self.calib == calib)
        )

    def _source(self, img: np.ndarray, side: str, prefiltered: dict | None) -> np.ndarray:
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

    def apply(
        self, left: np.ndarray, right: np.ndarray, prefiltered: dict | None = None
    ) -> RectifiedPair:
        """Rectify, crop and resize one raw pair (see :func:`rectify_pair`)."""
        _check_size(left, self.calib, "left")
        _check_size(right, self.calib, "right")
        out = []
        sides = (("left", left, self.maps_left), ("right", right, self.maps_right))
        for side, img, (m1, m2) in sides:
            rect = _remap(self._source(img, side, prefiltered), m1, m2)
            if self.method == "reference":
                rect = crop_and_resize(rect, self.crop, self.output_size)
            elif self.supersample > 1:
                rect = cv2.resize(rect, self.output_size, interpolation=cv2.INTER_AREA)
                if img.ndim == 3 and rect.ndim == 2:
                    rect = rect[:, :, None]
            out.append(rect)
        return RectifiedPair(left=out[0], right=out[1], crop=self.crop)


def fast_crop(calib: StereoCalibration, rect: Rectification) -> Crop:
    """The common valid rectangle from lattice masks (never contains an invalid pixel)."""
    mask = lattice_validity_mask(calib, rect)
    W, H = calib.image_size
    return largest_valid_rectangle(mask, aspect=W / H)


def reference_crop(calib: StereoCalibration, rect: Rectification) -> Crop:
    """The common valid rectangle from the full-resolution masks."""
    W, H = calib.image_size
    return largest_valid_rectangle(list(full_validity_masks(calib, rect)), aspect=W / H)


def plan_rectification(
    calib: StereoCalibration,
    output_size: tuple[int, int] | None = None,
    alpha: float = DEFAULT_ALPHA,
    method: str = "fast",
) -> RectifyPlan:
    """The maps and the crop of :func:`rectify_pair` for one calibration.

    Args:
        calib: the calibration to rectify with.
        output_size: ``(width, height)`` of the result, default the raw size.
        alpha: free scaling of ``stereoRectify`` (``balance`` for fisheye), in [0, 1].
        method: ``"fast"`` (lattice masks, maps folded onto the output grid) or
            ``"reference"`` (full-resolution maps, crop, resize).
    """
    method = _check_method(method)
    out_size = _output_size(calib, output_size)
    rect = stereo_rectify(calib, alpha)
    if method == "reference":
        maps_left, maps_right = rectification_maps(calib, rect)
        masks = [validity_mask(*m, calib.image_size) for m in (maps_left, maps_right)]
        W, H = calib.image_size
        crop = largest_valid_rectangle(masks, aspect=W / H)
        return RectifyPlan(calib, rect, crop, out_size, method, 1, maps_left, maps_right)
    crop = fast_crop(calib, rect)
    box = prefilter_size(crop, out_size)
    k = 1 if box > 1 else supersample_factor(crop, out_size)
    grid = (out_size[0] * k, out_size[1] * k)
    shift = np.float32(0.5 if box % 2 == 0 else 0.0)  # the even box's centre, see prefilter()
    maps = []
    for side in ("left", "right"):
        R_rect, P_rect = _side_transform(rect, side)
        P_grid = _fold_projection(P_rect, crop, grid)
        mx, my = grid_maps(calib, side, R_rect, P_grid, grid, _map_stride(crop, grid))
        if shift:
            mx += shift
            my += shift
        maps.append(cv2.convertMaps(mx, my, cv2.CV_16SC2))
    return RectifyPlan(calib, rect, crop, out_size, method, k, maps[0], maps[1], box)


def rectify_pair(
    left: np.ndarray,
    right: np.ndarray,
    calib: StereoCalibration,
    output_size: tuple[int, int] | None = None,
    alpha: float = DEFAULT_ALPHA,
    method: str = "fast",
    plan: RectifyPlan | None = None,
    prefiltered: dict | None = None,
) -> RectifiedPair:
    """Rectify a raw pair with ``calib``, crop to the common valid rectangle, resize.

    This is the one function the dataset generator and ``calq-train check`` share.

    Args:
        left, right: raw images, (H, W) or (H, W, C) uint8, ``(W, H) == calib.image_size``.
        calib: the calibration the rig believes (possibly disturbed).
        output_size: ``(width, height)`` of the result, default the raw size.
        alpha: free scaling of ``stereoRectify`` / fisheye ``balance``, default
            :data:`DEFAULT_ALPHA`.
        method: ``"fast"`` (default) or ``"reference"``; see the module docstring.
        plan: a :class:`RectifyPlan` from :func:`plan_rectification` for these arguments, to
            skip building maps again; one built for other arguments is rebuilt, not misused.
        prefiltered: a dict the caller keeps while it rectifies one raw pair many times (one
            frame, many disturbances): the fast path's prefiltered raw images are kept there
            and reused instead of being recomputed; it never changes the result.

    Returns:
        :class:`RectifiedPair` with images at ``output_size`` and the crop ``(x, y, w, h)`` in
        the full-size rectified image.

    Raises:
        ImageError: when an image is not uint8 or its size differs from ``calib.image_size``.
    """
    _check_size(left, calib, "left")
    _check_size(right, calib, "right")
    if plan is None or not plan.matches(calib, output_size, alpha, method):
        plan = plan_rectification(calib, output_size, alpha, method)
    return plan.apply(left, right, prefiltered)
