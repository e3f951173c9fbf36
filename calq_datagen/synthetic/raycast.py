"""Ray casting for the synthetic renderer: one ray per raw (distorted) pixel, tiled visibility.

Each raw pixel ``(u, v)`` (OpenCV convention: integer coordinates at pixel centres) is undistorted
once per camera (``cv2.undistortPoints`` for ``radtan``, ``cv2.fisheye.undistortPoints`` for
``equidistant``, iterated to convergence and checked by re-projection), giving the unit ray
direction of the pixel in the camera frame (x right, y down, z forward). Pixels whose
undistortion does not converge are marked invalid and render black: this happens where the
distortion polynomial folds over (no ray maps there), e.g. a few corner pixels of KITTI's
camera 03.

Rays are grouped in square tiles; a box is only tested against the tiles whose ray bounds (in
normalised image coordinates ``x / z, y / z``) overlap its projection, and boxes are visited
front to back so that tiles already closed by nearer surfaces are skipped. Pure computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calq_datagen.synthetic.street import FACE_POS_Z, Prims

TILE = 8
NEAR_M = 0.05
MAX_REPROJECTION_PX = 1e-3
_BOX_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)
# corner c of a box takes bmax along axis a where bit a of c is set
CORNER_BITS = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)], dtype=bool)


@dataclass(frozen=True)
class CameraRays:
    """The pixel rays of one camera, in tiles of ``tile x tile`` pixels.

    Attributes:
        dirs: (3, n_tiles, tile * tile) float32 unit directions in the camera frame.
        valid: (n_tiles, tile * tile) bool, False for padding and unconverged pixels.
        pixel_angle: (n_tiles, tile * tile) float32, angular size of a pixel, radians.
        tile_lo, tile_hi: (2, n_tiles) float32 bounds of ``(x / z, y / z)`` over each tile.
        image_size: ``(width, height)`` of the raw image, pixels.
        tiles_xy: ``(tiles across, tiles down)``.
        max_reprojection_px: largest re-projection error of a valid pixel's ray, pixels.
    """

    dirs: np.ndarray
    valid: np.ndarray
    pixel_angle: np.ndarray
    tile_lo: np.ndarray
    tile_hi: np.ndarray
    image_size: tuple[int, int]
    tiles_xy: tuple[int, int]
    tile: int
    max_reprojection_px: float

    @property
    def n_tiles(self) -> int:
        return self.valid.shape[0]

    def to_image(self, values: np.ndarray) -> np.ndarray:
        """Tile-major ``(n_tiles, tile * tile[, C])`` values as an ``(H, W[, C])`` image."""
        tx, ty = self.tiles_xy
        t = self.tile
        rest = values.shape[2:]
        img = values.reshape(ty, tx, t, t, *rest).swapaxes(1, 2).reshape(ty * t, tx * t, *rest)
        w, h = self.image_size
        return img[:h, :w]


def _undistort(
    pix: np.ndarray, K: np.ndarray, D: np.ndarray, model: str
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates (N, 2) of raw pixels ``pix`` (N, 2), and the error.

    The error is the re-projection distance (pixels) of each result through the forward model.
    """
    src = pix.reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    if model == "equidistant":
        xy = cv2.fisheye.undistortPoints(src, K, D, criteria=crit).reshape(-1, 2)
        pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
        back = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0]
    else:
        xy = cv2.undistortPoints(src, K, D, criteria=crit).reshape(-1, 2)
        pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        back = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0]
    err = np.linalg.norm(back.reshape(-1, 2) - pix, axis=1)
    return xy, err


def camera_rays(
    K: np.ndarray, D: np.ndarray, model: str, image_size: tuple[int, int], tile: int = TILE
) -> CameraRays:
    """Undistorted unit ray directions of every raw pixel of a camera (``K`` (3, 3), pixels)."""
    w, h = image_size
    tx, ty = -(-w // tile), -(-h // tile)
    W, H = tx * tile, ty * tile
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    inside = (uu < w) & (vv < h)
    pix = np.stack([np.minimum(uu, w - 1), np.minimum(vv, h - 1)], axis=-1).reshape(-1, 2)
    xy, err = _undistort(pix, np.asarray(K, np.float64), np.asarray(D, np.float64), model)
    ok = inside.reshape(-1) & (err < MAX_REPROJECTION_PX) & np.all(np.isfinite(xy), axis=1)
    xy = np.where(ok[:, None], xy, 0.0)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d_img = d.reshape(H, W, 3)
    # angular pixel size from the neighbouring rays (mean of the horizontal and vertical steps)
    ang_x = np.arccos(np.clip(np.sum(d_img[:, 1:] * d_img[:, :-1], axis=-1), -1, 1))
    ang_y = np.arccos(np.clip(np.sum(d_img[1:] * d_img[:-1], axis=-1), -1, 1))
    ang_x = np.concatenate([ang_x, ang_x[:, -1:]], axis=1)
    ang_y = np.concatenate([ang_y, ang_y[-1:]], axis=0)
    ang = 0.5 * (ang_x + ang_y)

    def tiles(a: np.ndarray) -> np.ndarray:
        rest = a.shape[2:]
        return a.reshape(ty, tile, tx, tile, *rest).swapaxes(1, 2).reshape(tx * ty, tile**2, *rest)

    dirs_t = tiles(d_img).astype(np.float32)  # (n_tiles, T, 3)
    valid = tiles(ok.reshape(H, W))
    nx = dirs_t[..., 0] / dirs_t[..., 2]
    ny = dirs_t[..., 1] / dirs_t[..., 2]
    big = np.float32(np.inf)
    lo = np.stack([np.where(valid, nx, big).min(1), np.where(valid, ny, big).min(1)])
    hi = np.stack([np.where(valid, nx, -big).max(1), np.where(valid, ny, -big).max(1)])
    # only the rays at pixel centres are traced, so their bounds suffice (plus rounding)
    lo -= np.float32(1e-5) * (1 + np.abs(lo))
    hi += np.float32(1e-5) * (1 + np.abs(hi))
    max_err = float(err[ok].max()) if ok.any() else float("inf")
    return CameraRays(
        dirs=np.ascontiguousarray(np.moveaxis(dirs_t, -1, 0)),
        valid=valid,
        pixel_angle=tiles(ang).astype(np.float32),
        tile_lo=lo.astype(np.float32),
        tile_hi=hi.astype(np.float32),
        image_size=(int(w), int(h)),
        tiles_xy=(tx, ty),
        tile=tile,
        max_reprojection_px=max_err,
    )


@dataclass(frozen=True)
class Hits:
    """The nearest surface along every ray of one camera at one pose (tile-major arrays).

    Attributes:
        t: (n_tiles, T) float32 distance to the hit, metres (inf: sky, 0: invalid pixel).
        pid: (n_tiles, T) int32 row of the hit primitive in the frame's table, -1 for none.
        face: (n_tiles, T) int8 face code of the hit.
        dirs_w: (3, n_tiles, T) float32 world ray directions.
        origin_w: (3,) float64 camera centre in the world.
    """

    t: np.ndarray
    pid: np.ndarray
    face: np.ndarray
    dirs_w: np.ndarray
    origin_w: np.ndarray


def _projected_bounds(
    prims: Prims, R_world_cam: np.ndarray, C_w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounds (P, 2) lo and hi of each box in normalised coordinates; (P,) in front flag."""
    corners = np.where(CORNER_BITS[None], prims.bmax[:, None, :], prims.bmin[:, None, :])
    Xc = (corners - C_w) @ R_world_cam  # (P, 8, 3) in the camera frame
    z = Xc[..., 2]
    front = z > NEAR_M
    a, b = Xc[:, _BOX_EDGES[:, 0]], Xc[:, _BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - NEAR_M) * (zb - NEAR_M) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cross, (NEAR_M - za) / (zb - za), 0.0)
    q = a + s[..., None] * (b - a)
    pts = np.concatenate([Xc, q], axis=1)
    use = np.concatenate([front, cross], axis=1)
    zz = np.where(use, np.maximum(pts[..., 2], NEAR_M), 1.0)
    nx, ny = pts[..., 0] / zz, pts[..., 1] / zz
    lo = np.stack([np.where(use, nx, np.inf).min(1), np.where(use, ny, np.inf).min(1)], 1)
    hi = np.stack([np.where(use, nx, -np.inf).max(1), np.where(use, ny, -np.inf).max(1)], 1)
    return lo, hi, np.asarray(use.any(axis=1))


def _box_distance(prims: Prims, C_w: np.ndarray) -> np.ndarray:
    """(P,) distance from ``C_w`` to each box, metres (0 inside)."""
    gap = np.maximum(np.maximum(prims.bmin - C_w, C_w - prims.bmax), 0.0)
    return np.sqrt(np.sum(gap**2, axis=1))


def trace(
    rays: CameraRays,
    R_world_cam: np.ndarray,
    C_w: np.ndarray,
    prims: Prims,
    max_distance_m: float,
) -> Hits:
    """The nearest hit of every ray; row 0 of ``prims`` is the ground plane ``Z = 0``.

    Args:
        rays: the camera's pixel rays.
        R_world_cam: (3, 3) rotation camera -> world; ``C_w``: (3,) camera centre, metres.
        prims: the frame's primitives (row 0 the ground, the rest axis-aligned boxes).
        max_distance_m: boxes farther than this are not tested.
    """
    R32 = np.asarray(R_world_cam, np.float32)
    d = np.einsum("ij,jnk->ink", R32, rays.dirs)  # world directions
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    o = np.asarray(C_w, np.float64)
    t = np.where(rays.valid, np.float32(np.inf), np.float32(0.0))
    pid = np.full(t.shape, -1, np.int32)
    face = np.full(t.shape, -1, np.int8)
    # the ground plane
    down = rays.valid & (d[2] < 0)
    tg = np.float32(-o[2]) * inv[2]
    t = np.where(down, tg, t)
    pid[down] = 0
    face[down] = FACE_POS_Z
    tile_far = t.max(axis=1)
    # the boxes, nearest first
    boxes = np.arange(1, len(prims))
    dist = _box_distance(prims, o)[boxes]
    lo, hi, front = _projected_bounds(prims.take(boxes), np.asarray(R_world_cam), o)
    keep = front & (dist < max_distance_m)
    img_lo, img_hi = rays.tile_lo.min(axis=1), rays.tile_hi.max(axis=1)
    keep &= np.all(lo <= img_hi, axis=1) & np.all(hi >= img_lo, axis=1)
    order = np.argsort(dist[keep], kind="stable")
    tlx, tly = rays.tile_lo
    thx, thy = rays.tile_hi
    for j in np.flatnonzero(keep)[order]:
        p = boxes[j]
        (lx, ly), (hx, hy) = lo[j], hi[j]
        sel = np.flatnonzero(
            (tlx <= hx) & (thx >= lx) & (tly <= hy) & (thy >= ly) & (tile_far > dist[j])
        )
        if sel.size == 0:
            continue
        tmin = np.full((sel.size, t.shape[1]), -np.inf, np.float32)
        tmax = np.full((sel.size, t.shape[1]), np.inf, np.float32)
        axis_of = np.zeros((sel.size, t.shape[1]), np.int8)
        for a in range(3):
            ia = inv[a][sel]
            t1 = np.float32(prims.bmin[p, a] - o[a]) * ia
            t2 = np.float32(prims.bmax[p, a] - o[a]) * ia
            near = np.minimum(t1, t2)
            far = np.maximum(t1, t2)
            if a:
                axis_of = np.where(near > tmin, np.int8(a), axis_of)
            tmin = np.maximum(tmin, near)
            tmax = np.minimum(tmax, far)
        tsub = t[sel]
        hit = (tmin <= tmax) & (tmin > 0) & (tmin < tsub)
        if not hit.any():
            continue
        t[sel] = np.where(hit, tmin, tsub)
        pid[sel] = np.where(hit, np.int32(p), pid[sel])
        dsel = np.stack([d[0][sel], d[1][sel], d[2][sel]])
        d_axis = np.take_along_axis(dsel, axis_of[None].astype(np.intp), axis=0)[0]
        code = (2 * axis_of + (d_axis < 0)).astype(np.int8)
        face[sel] = np.where(hit, code, face[sel])
        tile_far[sel] = t[sel].max(axis=1)
    return Hits(t=t, pid=pid, face=face, dirs_w=d, origin_w=o)
