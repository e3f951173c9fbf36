"""Rectification maps and pixel validity, pinhole and fisheye.

A rectification map gives, for each rectified pixel, the raw-image coordinate it is sampled
from; a rectified pixel is *valid* when that coordinate lies inside the raw image,
``0 <= x <= W - 1`` and ``0 <= y <= H - 1`` (up to :data:`VALID_TOL_PX` of float round-off), so
that every bilinear tap is a real pixel.

Maps come at full resolution (:func:`rectification_maps`, the reference definition) or from a
coarse lattice of exact sources upsampled bilinearly (:func:`lattice_sources`,
:func:`grid_maps`, the fast path); :func:`exact_sources` evaluates the maps' formula at single
pixels in float64.

Pure computation on arrays; no file I/O.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.transforms import SIDES, Matrix, Rectification, camera

VALID_TOL_PX = 1e-3
"""Round-off allowed at the raw image's edges: an identity map computes 319.00003 for column 319.
``cv2.remap`` quantises positions to 1/32 px, so such a source reads the edge pixel itself."""
MAP_STRIDE = 8
"""Lattice spacing of the fast path's rectification maps, in full-size rectified pixels
(bilinear interpolation error about 0.01 px for KITTI's lens)."""

FloatMap = NDArray[np.float32]
"""(h, w) float32 source coordinate (x or y) in the raw image, pixels."""
Mask = NDArray[np.bool_]
"""(h, w) bool validity of rectified pixels."""
RemapMaps = tuple[NDArray[Any], NDArray[Any]]
"""``(map1, map2)`` for :func:`cv2.remap`: two (h, w) float32 maps, or OpenCV's fixed-point
pair ((h, w, 2) int16, (h, w) uint16)."""


def undistort_rectify_map(
    calib: StereoCalibration,
    side: str,
    R_rect: Matrix,
    P_rect: Matrix,
    size: tuple[int, int],
    m1type: int = cv2.CV_32FC1,
) -> RemapMaps:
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
    K, D = camera(calib, side)
    P = np.ascontiguousarray(P_rect[:, :3], dtype=np.float64)
    size = (int(size[0]), int(size[1]))
    if calib.distortion_model == "equidistant":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, R_rect, P, size, m1type)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(K, D, R_rect, P, size, m1type)
    return np.asarray(m1), np.asarray(m2)


def bounds(n: int) -> tuple[np.float32, np.float32]:
    """Valid source range ``[lo, hi]`` along a raw axis of ``n`` pixels (float32, as the maps)."""
    return np.float32(-VALID_TOL_PX), np.float32(n - 1 + VALID_TOL_PX)


def validity_mask(map_x: FloatMap, map_y: FloatMap, raw_size: tuple[int, int]) -> Mask:
    """(h, w) bool: rectified pixels whose source lies inside the raw image.

    Args:
        map_x, map_y: (h, w) float source coordinates in the raw image, pixels.
        raw_size: ``(W, H)`` of the raw image; inside is ``[0, W-1] x [0, H-1]`` up to
            :data:`VALID_TOL_PX`.
    """
    (x_lo, x_hi), (y_lo, y_hi) = bounds(raw_size[0]), bounds(raw_size[1])
    return (map_x >= x_lo) & (map_x <= x_hi) & (map_y >= y_lo) & (map_y <= y_hi)


def rectification_maps(
    calib: StereoCalibration, rect: Rectification, m1type: int = cv2.CV_32FC1
) -> tuple[RemapMaps, RemapMaps]:
    """Full-size maps ``((map_x, map_y) left, (map_x, map_y) right)`` of ``rect``.

    With ``cv2.CV_32FC1`` each map is (H, W) float32 raw-image coordinates, pixels.
    """
    left, right = (
        undistort_rectify_map(calib, side, *rect.side(side), calib.image_size, m1type)
        for side in SIDES
    )
    return left, right


def full_validity_masks(calib: StereoCalibration, rect: Rectification) -> tuple[Mask, Mask]:
    """(H, W) bool validity masks of the left and right full-size rectified images.

    Built from the full-resolution float maps (the reference definition of validity).
    """
    (lx, ly), (rx, ry) = rectification_maps(calib, rect)
    return validity_mask(lx, ly, calib.image_size), validity_mask(rx, ry, calib.image_size)


def exact_sources(
    calib: StereoCalibration,
    side: str,
    R_rect: Matrix,
    P_rect: Matrix,
    xs: NDArray[Any],
    ys: NDArray[Any],
) -> Matrix:
    """(N, 2) float64 raw-image sources of rectified pixels ``(xs, ys)``, as the maps define them.

    The ray ``(P_rect[:, :3] @ R_rect)^-1 (x, y, 1)`` projected with the camera's intrinsics and
    distortion (``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``): the same formula
    :func:`undistort_rectify_map` evaluates, before its rounding to float32.
    """
    iR = np.linalg.inv(P_rect[:, :3] @ R_rect)
    pts = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)
    rays = pts @ iR.T
    K, D = camera(calib, side)
    zero = np.zeros(3)
    if calib.distortion_model == "equidistant":
        img, _ = cv2.fisheye.projectPoints(rays.reshape(1, -1, 3), zero, zero, K, D)
    else:
        img, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, K, D)
    return np.asarray(img, dtype=np.float64).reshape(-1, 2)


def lattice_sources(
    calib: StereoCalibration,
    side: str,
    R_rect: Matrix,
    P_grid: Matrix,
    stride: int,
    offset: float,
    shape: tuple[int, int],
) -> tuple[FloatMap, FloatMap]:
    """Source coordinates at the nodes ``X = stride * j + offset`` (same rule in y).

    Args:
        calib, side, R_rect: the camera and its rectifying rotation (3, 3).
        P_grid: (3, 3+) projection onto the grid the nodes live on (rectified pixels).
        stride: node spacing, grid pixels.
        offset: grid position of node 0, grid pixels.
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


def grid_maps(
    calib: StereoCalibration,
    side: str,
    R_rect: Matrix,
    P_grid: Matrix,
    grid_size: tuple[int, int],
    stride: int = MAP_STRIDE,
) -> tuple[FloatMap, FloatMap]:
    """Source ``x`` and ``y`` ((gh, gw) float32 each) for every pixel of a grid, from a lattice.

    Nodes sit at grid ``X = stride * j + (stride - 1) / 2 - stride`` so that an exact
    ``stride``-fold bilinear ``cv2.resize`` of the lattice lands on the grid pixels; one node of
    padding on each side keeps the image borders interpolated, not clamped.
    """
    gw, gh = grid_size
    s = int(stride)
    off = (s - 1) / 2.0 - s
    cols, rows = -(-gw // s) + 2, -(-gh // s) + 2
    mx, my = (
        # one coordinate at a time: faster than a two-channel resize
        np.asarray(cv2.resize(f, (cols * s, rows * s), interpolation=cv2.INTER_LINEAR))
        for f in lattice_sources(calib, side, R_rect, P_grid, s, off, (rows, cols))
    )
    return (
        np.asarray(mx[s : s + gh, s : s + gw], dtype=np.float32),
        np.asarray(my[s : s + gh, s : s + gw], dtype=np.float32),
    )
