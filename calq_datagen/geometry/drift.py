"""The deployment-faithful drift geometry (method section 9), pure computation.

A deployed rig keeps its stored calibration ``C`` while the right camera physically drifts by
``d``: true extrinsics ``R_t = dR @ R``, ``T_t = T + t`` (method section 3). Written in the
undrifted right camera's frame, the drifted camera is the old one rotated by ``dR`` and moved
by ``tau = (I - dR) T + t``::

    x_drift = dR @ x_right + tau

Every live frame is rectified with ``C``'s ``R1, R2, P1, P2`` and one fixed crop, so a drift
sample is: the left image exactly as the undrifted rig rectifies it, and the right image that
the drifted camera would take, rectified with the stored calibration. This module computes,
for a set of pixels of the stored rectified right image, where they come from in the
*undrifted* raw right image: the rotation is an exact re-mapping (no depth needed); the move
``tau`` needs the scene's depth (parallax ``f tau / Z``), given as an inverse-depth image of
the undrifted raw right camera (``1 / Z``, ``Z`` along its optical axis; 0 for the sky).

Inverse depth is solved per pixel by a fixed-point iteration: a ray ``v`` of the drifted camera
(``v_z = 1``) meets the scene at ``X_d = s v``; in the undrifted frame that point is
``X_r = s dR^T (v - rho tau)`` with ``rho = 1 / s``. Its depth must equal the depth image at its
own projection, ``s (dR^T (v - rho tau))_z = Z(pi(X_r))``, so
``rho <- (dR^T (v - rho tau))_z / Z(pi(X_r))``, starting from ``rho = 0`` (the pure rotation).
Three iterations reach sub-pixel agreement for the drifts calq samples (the parallax of
``tau`` is a few pixels), except at depth edges, where a drifted ray sees what the undrifted
camera could not (disocclusion): there the nearest surface's value is taken, as any single-view
warp must.

Everything here is pure: arrays in, arrays out; no files, no h5py.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop, largest_valid_rectangle
from calq_datagen.geometry.disturbance import as_disturbance, d_thr_vector, rotation_xyz

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

DEPTH_ITERATIONS = 3
CROP_STRIDE_PX = 4  # lattice spacing of the fixed-crop search, full-size rectified pixels
CROP_MARGIN_PX = 2.0  # keep sources this far inside the raw image (bilinear support + slack)


@dataclass(frozen=True)
class DriftMotion:
    """The drifted right camera relative to the undrifted one: ``x_drift = dR x_right + tau``.

    Attributes:
        rotation: (3, 3) float64 ``dR``.
        tau: (3,) float64 translation, metres.
    """

    rotation: F64
    tau: F64


def drift_motion(calib: StereoCalibration, d: NDArray[np.float64] | list[float]) -> DriftMotion:
    """The motion of the right camera that drift ``d`` (method section 3 convention) means.

    Args:
        calib: the stored (undrifted) calibration.
        d: (6,) ``(x, y, z, alpha, beta, gamma)``, metres and radians.
    """
    d = as_disturbance(d)
    dR = rotation_xyz(d[3], d[4], d[5])
    tau = (np.eye(3) - dR) @ np.asarray(calib.T_right_left, dtype=np.float64) + d[:3]
    return DriftMotion(rotation=dR, tau=tau)


def _distort(x: F64, y: F64, D: F64, model: str) -> tuple[F64, F64]:
    """OpenCV's distortion of normalised coordinates (radtan up to 8 coefficients, fisheye)."""
    if model == "equidistant":
        k = np.zeros(4)
        k[: D.size] = D.ravel()[:4]
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k[0] + th2 * (k[1] + th2 * (k[2] + th2 * k[3]))))
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 1e-12, thd / r, 1.0)
        return x * s, y * s
    c = np.zeros(8)
    c[: min(D.size, 8)] = D.ravel()[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    return xd, yd


def project_camera(K: F64, D: F64, model: str, X: F64) -> F64:
    """Raw (distorted) pixel coordinates of camera-frame points ``X``: (N, 3) -> (N, 2).

    The model of ``cv2.projectPoints`` (radtan, up to 8 coefficients) or
    ``cv2.fisheye.projectPoints`` (equidistant), vectorised; points at or behind the camera
    plane come out as NaN.
    """
    z = X[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y = X[:, 0] / z, X[:, 1] / z
    xd, yd = _distort(x, y, np.asarray(D, dtype=np.float64), model)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    out = np.column_stack([u, v])
    out[~(z > 1e-9)] = np.nan
    return out


def project_right(calib: StereoCalibration, X: F64) -> F64:
    """Raw pixel coordinates in the right image of right-camera points ``X`` (N, 3) -> (N, 2)."""
    return project_camera(calib.K_right, calib.D_right, calib.distortion_model, X)


def rectified_rays(R_rect: F64, P_rect: F64, xy: F64) -> F64:
    """Camera-frame rays (``z = 1``) of full-size rectified pixels ``xy`` (N, 2) -> (N, 3).

    ``R_rect``: (3, 3) rectifying rotation of the camera; ``P_rect``: its (3, 4) or (3, 3)
    rectified projection (only ``[:, :3]`` is used).
    """
    h = np.column_stack([xy, np.ones(len(xy))])
    v = (R_rect.T @ np.linalg.solve(P_rect[:, :3], h.T)).T
    return v / v[:, 2:3]


def nearest_inverse_depth(inv_depth: F32, uv: F64) -> F64:
    """Nearest-pixel lookup of an (H, W) inverse-depth image at raw coordinates (N, 2).

    Outside the image (or NaN) gives NaN.
    """
    H, W = inv_depth.shape
    u = np.rint(uv[:, 0])
    v = np.rint(uv[:, 1])
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    out = np.full(len(uv), np.nan)
    out[ok] = inv_depth[v[ok].astype(np.intp), u[ok].astype(np.intp)]
    return out


def drift_sources(
    calib: StereoCalibration,
    motion: DriftMotion,
    rays: F64,
    inv_depth: F32 | float,
    iterations: int = DEPTH_ITERATIONS,
) -> F64:
    """Where rays of the drifted right camera come from in the undrifted raw right image.

    Args:
        calib: the stored calibration (its right intrinsics and distortion are used).
        motion: :func:`drift_motion` of the drift.
        rays: (N, 3) float64 rays in the drifted camera's frame (any positive scale).
        inv_depth: (H, W) float32 inverse depth ``1 / Z`` of the undrifted raw right image,
            1/metres (0 for the sky), or one constant for all rays (used for bounds).
        iterations: fixed-point steps for the parallax (module docstring).

    Returns:
        (N, 2) float64 raw pixel coordinates in the undrifted right image; NaN where the point
        is behind the camera or where the depth lookup left the image.
    """
    R = motion.rotation
    with np.errstate(invalid="ignore", divide="ignore"):
        vx, vy = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2]
    # dR^T v, one coordinate at a time (faster than an (N, 3) matmul)
    base = [R[0, c] * vx + R[1, c] * vy + R[2, c] for c in range(3)]
    shift = R.T @ motion.tau
    u = np.stack(base, axis=1)
    steps = iterations if np.any(motion.tau) else 0
    for _ in range(steps):
        if isinstance(inv_depth, float | int):
            w: F64 = np.full(len(vx), float(inv_depth))
        else:
            w = nearest_inverse_depth(inv_depth, project_right(calib, u))
        rho = u[:, 2] * w  # NaN where the lookup left the image
        for c in range(3):
            u[:, c] = base[c] - rho * shift[c]
    return project_right(calib, u)


def _inside(calib: StereoCalibration, uv: F64, margin: float) -> NDArray[np.bool_]:
    W, H = calib.image_size
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= margin)
            & (uv[:, 0] <= W - 1 - margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 1] <= H - 1 - margin)
        )


def range_corners(d_thr: float | F64 | list[float], range_factor: float) -> F64:
    """(64, 6) the corners ``(+-f d_thr_i)`` of the sampled disturbance box."""
    half = float(range_factor) * d_thr_vector(d_thr)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=6)), dtype=np.float64)
    corners: F64 = signs * half[None, :]
    return corners


def _left_validity(calib: StereoCalibration, R1: F64, P1: F64, xy: F64) -> NDArray[np.bool_]:
    rays = rectified_rays(R1, P1, xy)
    uv = project_camera(calib.K_left, calib.D_left, calib.distortion_model, rays)
    return _inside(calib, uv, CROP_MARGIN_PX)


@dataclass(frozen=True)
class DriftRange:
    """The drifts a dataset samples and the nearest depth it must stay valid for.

    Attributes:
        d_thr: (6,) thresholds, metres / radians.
        range_factor: samples lie in ``[-f d_thr, f d_thr]`` per degree of freedom.
        max_inverse_depth: 1 / nearest depth that the fixed crop accounts for, 1/metres.
    """

    d_thr: F64
    range_factor: float
    max_inverse_depth: float


def fixed_drift_crop(
    calib: StereoCalibration, R1: F64, P1: F64, R2: F64, P2: F64, drifts: DriftRange
) -> Crop:
    """The one crop of a drift-mode dataset: valid for the left image and for every drift.

    A full-size rectified pixel is kept when the stored left rectification maps it inside the
    raw left image, and when, for every corner of the sampled drift box and for the two depth
    extremes (the sky and the nearest depth), its drifted right source lies inside the raw
    right image, :data:`CROP_MARGIN_PX` from the border. The parallax is monotone in the
    inverse depth, so the extremes bound every depth between them. Checked on a lattice of
    :data:`CROP_STRIDE_PX`; the rectangle is shrunk by one lattice step on each side so that
    no pixel between lattice nodes can fall outside.

    Returns:
        :class:`~calq_datagen.geometry.crop.Crop` in the full-size rectified image, with the
        raw image's aspect ratio.
    """
    W, H = calib.image_size
    s = CROP_STRIDE_PX
    gx, gy = np.arange(0, W, s, dtype=np.float64), np.arange(0, H, s, dtype=np.float64)
    yy, xx = np.meshgrid(gy, gx, indexing="ij")
    xy = np.column_stack([xx.ravel(), yy.ravel()])
    valid = _left_validity(calib, R1, P1, xy)
    rays = rectified_rays(R2, P2, xy)
    for d in range_corners(drifts.d_thr, drifts.range_factor):
        motion = drift_motion(calib, d)
        for w in (0.0, float(drifts.max_inverse_depth)):
            valid &= _inside(calib, drift_sources(calib, motion, rays, w), CROP_MARGIN_PX)
    mask = valid.reshape(len(gy), len(gx))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
    c = largest_valid_rectangle(inner, aspect=W / H)
    x0, y0 = c.x * s, c.y * s
    h = c.h * s
    w = max(1, round(h * W / H))
    return Crop(int(x0), int(y0), int(min(w, W - x0)), int(min(h, H - y0)))


# -- the per-sample maps (fast) ---------------------------------------------------------------

LATTICE_STRIDE = 8  # grid pixels between the nodes where the smooth fields are evaluated exactly


@dataclass(frozen=True)
class _Fields:
    """Smooth per-grid-pixel fields of one drift: the source is ``A + rho (B + rho C)``.

    ``A``: ``(x, y)`` (gh, gw) float32 fields on the whole grid; ``B``, ``C``: ``(x, y)`` and
    ``bz`` on every ``stride``-th grid pixel (the parallax is solved there); ``bz``, ``sz``: the
    ``z`` parts of ``dR^T v`` and of ``dR^T tau`` (a float), so that the inverse depth ``w``
    found at the source gives the drifted ray's ``rho = w bz / (1 + w sz)``.
    """

    A: tuple[F32, F32]
    B: tuple[F32, F32]
    C: tuple[F32, F32]
    bz: F32
    sz: float
    stride: int = 1


def _lattice_points(grid_size: tuple[int, int], s: int) -> tuple[F64, tuple[int, int]]:
    gw, gh = grid_size
    off = (s - 1) / 2.0 - s
    cols, rows = -(-gw // s) + 2, -(-gh // s) + 2
    jj, ii = np.mgrid[0:rows, 0:cols]
    xy = np.column_stack([(s * ii + off).ravel(), (s * jj + off).ravel()]).astype(np.float64)
    return xy, (rows, cols)


def _upsample(f: F64, s: int, grid_size: tuple[int, int]) -> F32:
    """The lattice field on every grid pixel (the node rule of ``rectify.grid_maps``)."""
    gw, gh = grid_size
    rows, cols = f.shape
    up = cv2.resize(f.astype(np.float32), (cols * s, rows * s), interpolation=cv2.INTER_LINEAR)
    return np.asarray(up[s : s + gh, s : s + gw], dtype=np.float32)


def _fields(
    calib: StereoCalibration,
    R_rect: F64,
    P_grid: F64,
    grid_size: tuple[int, int],
    motion: DriftMotion,
    depth: DepthLookup,
) -> _Fields:
    """Evaluate the source exactly at three inverse depths on a lattice, fit the quadratic.

    ``A`` is resampled onto the whole grid; ``B``, ``C`` and ``bz`` only onto the strided grid
    of the parallax (nodes placed by the same rule at ``LATTICE_STRIDE / stride``: a quarter
    of a grid pixel off for stride 2, where these smooth fields change by far less than
    0.01 px).
    """
    rho_max = depth.rho_max
    k = max(1, int(depth.stride))
    k = k if LATTICE_STRIDE % k == 0 else 1
    gw, gh = grid_size
    coarse = (-(-gw // k), -(-gh // k))
    s = LATTICE_STRIDE
    xy, shape = _lattice_points(grid_size, s)
    rays = rectified_rays(R_rect, P_grid, xy)
    R, tau = motion.rotation, motion.tau
    base = rays @ R  # dR^T v, (n, 3)
    shift = R.T @ tau
    srcs = []
    for rho in (0.0, 0.5 * rho_max, rho_max):
        srcs.append(project_right(calib, base - rho * shift[None, :]))
    s0, s1, s2 = srcs
    h = 0.5 * rho_max
    B = (4.0 * s1 - 3.0 * s0 - s2) / (2.0 * h)
    C = (s2 - 2.0 * s1 + s0) / (2.0 * h * h)

    def up(a: F64, step: int, size: tuple[int, int]) -> tuple[F32, F32]:
        return _upsample(a[:, 0].reshape(shape), step, size), _upsample(
            a[:, 1].reshape(shape), step, size
        )

    sc = s // k
    bz = _upsample(base[:, 2].reshape(shape), sc, coarse)
    return _Fields(
        A=up(s0, s, grid_size),
        B=up(B, sc, coarse),
        C=up(C, sc, coarse),
        bz=bz,
        sz=float(shift[2]),
        stride=k,
    )


def _lookup(inv_depth: F32, x: F32, y: F32) -> F32:
    """Nearest-pixel inverse depth at raw coordinates (0 outside the image)."""
    return np.asarray(
        cv2.remap(inv_depth, x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT),
        dtype=np.float32,
    )


@dataclass(frozen=True)
class DepthLookup:
    """The depth a drift map needs.

    Attributes:
        inv_depth: (H, W) float32 ``1 / Z`` of the undrifted raw right image (0: sky).
        rho_max: the largest inverse depth accounted for (nearer surfaces are clipped to it).
        stride: the parallax is solved on every ``stride``-th grid pixel and shared by its
            ``stride x stride`` block (1: every pixel); a supersampled remap grid needs no
            finer depth than the output grid.
    """

    inv_depth: F32
    rho_max: float
    stride: int = 1


def _iterate(f: _Fields, depth: DepthLookup) -> tuple[F32, F32]:
    """Fixed-point steps on the strided grid: the parallax ``rho (B + rho C)``, ``(x, y)``."""
    k = f.stride
    Ax, Ay = (np.ascontiguousarray(a[::k, ::k]) for a in f.A)  # cv2.remap needs contiguous
    (Bx, By), (Cx, Cy), bz = f.B, f.C, f.bz
    sz, rho_max = np.float32(f.sz), np.float32(depth.rho_max)
    mx, my = Ax, Ay
    rho = np.zeros(mx.shape, np.float32)
    px, py = np.zeros_like(rho), np.zeros_like(rho)
    for _ in range(DEPTH_ITERATIONS):
        w = _lookup(depth.inv_depth, mx, my)
        # rho = min(w bz / (1 + w sz), rho_max); parallax = rho (B + rho C), in place
        den = w * sz
        den += 1.0
        np.multiply(w, bz, out=rho)
        rho /= den
        np.minimum(rho, rho_max, out=rho)
        np.multiply(Cx, rho, out=px)
        px += Bx
        px *= rho
        np.multiply(Cy, rho, out=py)
        py += By
        py *= rho
        mx, my = Ax + px, Ay + py
    return px, py


def drift_grid_maps(
    calib: StereoCalibration,
    R_rect: F64,
    P_grid: F64,
    grid_size: tuple[int, int],
    motion: DriftMotion,
    depth: DepthLookup,
) -> tuple[F32, F32]:
    """``cv2.remap`` maps of a rectified grid of the drifted right camera: the sources of
    :func:`drift_sources` for every grid pixel, fast (smooth fields on a lattice, depth per
    pixel).

    The source of a grid pixel depends smoothly on the pixel and, through the parallax, on the
    drifted ray's inverse depth ``rho``; the dependence on ``rho`` is a quadratic fitted from
    exact evaluations at ``0, rho_max / 2, rho_max`` on a lattice of :data:`LATTICE_STRIDE`
    (third-order error in ``rho tau``, under 0.01 px for calq's drifts); only the depth lookup
    is done per pixel (per ``depth.stride`` block). ``rho`` above ``rho_max`` is clipped.

    Args:
        calib: the stored calibration.
        R_rect: (3, 3) the stored right rectifying rotation ``R2``.
        P_grid: (3, 3) projection onto the grid: ``P2`` with the crop and the output scale
            folded in (grid pixel ``(i, j)`` is the rectified pixel that ``P_grid`` maps to it).
        grid_size: ``(width, height)`` of the grid, pixels.
        motion: the drift (:func:`drift_motion`).
        depth: the inverse depth of the undrifted raw right image (:class:`DepthLookup`).

    Returns:
        ``(map_x, map_y)``, (gh, gw) float32 sources in the undrifted raw right image.
    """
    f = _fields(calib, R_rect, P_grid, grid_size, motion, depth)
    if not np.any(motion.tau):
        return f.A[0], f.A[1]
    px, py = _iterate(f, depth)
    k = f.stride
    if k > 1:  # each strided pixel's parallax for its k x k block
        gh, gw = f.A[0].shape
        px, py = (np.repeat(np.repeat(p, k, axis=0), k, axis=1)[:gh, :gw] for p in (px, py))
    return f.A[0] + px, f.A[1] + py
