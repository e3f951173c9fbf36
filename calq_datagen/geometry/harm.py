"""Harm labels (method section 10): what a drift does to stereo, in pixels and in depth.

``S`` is the calibration the images are rectified with and ``T`` the calibration that formed
them (paper geometry: ``S = C + d``, ``T = C``; drift geometry: ``S = C``, ``T = C + d``). For
a grid of pixels over the sample's crop in the full-size rectified left image and a set of
disparities (so depths ``Z = f B / disp``, with ``f B = -P2[0, 3]`` of ``S``), each scene point
``X = Z inv(P1[:, :3]) (x, y, 1)`` is carried into the right camera with ``T``'s true
extrinsics and projected into ``S``'s rectified right image. Then:

- ``misalignment_px = sqrt(mean(dy^2))``, ``dy = y_r - y``: the vertical misalignment a stereo
  matcher meets, in full-size rectified pixels;
- ``depth_error = median(|Z' - Z| / Z)``, ``Z' = f B / (x - x_r)``: the relative depth error
  that stereo would report (a point with no positive disparity counts as infinitely wrong).

Both are 0 for ``d = 0``. Pure computation, vectorised: a few hundred microseconds a sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.transforms import Rectification

F64 = NDArray[np.float64]

GRID = (32, 12)  # columns, rows of the label grid over the crop
DEFAULT_DISPARITIES_PX = (8.0, 16.0, 32.0, 64.0)
HARM_LABELS = ("misalignment_px", "depth_error")


@dataclass(frozen=True)
class HarmLabels:
    """The two harm labels of one sample.

    Attributes:
        misalignment_px: RMS vertical misalignment, full-size rectified pixels.
        depth_error: median relative depth error (0.02 = 2 %).
    """

    misalignment_px: float
    depth_error: float


@dataclass(frozen=True)
class RectifiedRig:
    """The rectification ``S`` a sample was made with and the true extrinsics ``T``.

    Attributes:
        R1, R2: (3, 3) rectifying rotations of ``S``.
        P1, P2: (3, 4) rectified projections of ``S``.
        R_true, T_true: (3, 3), (3,) the extrinsics that formed the images, left -> right.
    """

    R1: F64
    R2: F64
    P1: F64
    P2: F64
    R_true: F64
    T_true: F64

    @classmethod
    def of(cls, rect: Rectification, formed_by: StereoCalibration) -> RectifiedRig:
        """The rig of images rectified with ``rect`` and formed by ``formed_by``'s extrinsics
        (paper geometry: ``rect`` of ``C + d``, formed by ``C``; drift: the reverse)."""
        return cls(
            R1=rect.R1,
            R2=rect.R2,
            P1=rect.P1,
            P2=rect.P2,
            R_true=np.asarray(formed_by.R_right_left, dtype=np.float64),
            T_true=np.asarray(formed_by.T_right_left, dtype=np.float64).reshape(3),
        )


@lru_cache(maxsize=64)
def _grid(crop: Crop, grid: tuple[int, int]) -> F64:
    nx, ny = grid
    i = np.arange(nx, dtype=np.float64)
    j = np.arange(ny, dtype=np.float64)
    xs = crop.x + (i + 0.5) * crop.w / nx
    ys = crop.y + (j + 0.5) * crop.h / ny
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    out = np.column_stack([xx.ravel(), yy.ravel()])
    out.flags.writeable = False
    return out


def grid_pixels(crop: Crop, grid: tuple[int, int] = GRID) -> F64:
    """(n, 2) pixel centres ``x = cx + (i + 0.5) cw / nx``, ``y = cy + (j + 0.5) ch / ny``."""
    return _grid(Crop(*(int(v) for v in crop)), (int(grid[0]), int(grid[1])))


def point_errors(rig: RectifiedRig, xy: F64, depths: F64) -> tuple[F64, F64]:
    """Vertical misalignment ``dy`` (px) and relative depth error ``e`` of points.

    Args:
        rig: the rectification and the true extrinsics.
        xy: (n, 2) full-size rectified left pixels.
        depths: (n,) depths ``Z`` in the rectified left frame, metres.

    Returns:
        ``(dy, e)``, each (n,) float64; ``e`` is ``inf`` where the disparity is not positive.
    """
    # p = P2' R2 (R_T R1^T Z inv(P1') h + T_T) = Z A h + b, one (3, 3) product for all points
    A = rig.P2[:, :3] @ rig.R2 @ rig.R_true @ rig.R1.T @ np.linalg.inv(rig.P1[:, :3])
    b = rig.P2[:, :3] @ (rig.R2 @ rig.T_true)
    x, y = xy[:, 0], xy[:, 1]
    px = depths * (A[0, 0] * x + A[0, 1] * y + A[0, 2]) + b[0]
    py = depths * (A[1, 0] * x + A[1, 1] * y + A[1, 2]) + b[1]
    pz = depths * (A[2, 0] * x + A[2, 1] * y + A[2, 2]) + b[2]
    x_r, y_r = px / pz, py / pz
    dy = y_r - xy[:, 1]
    disp = xy[:, 0] - x_r
    fB = -float(rig.P2[0, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        Z_meas = fB / disp
        e = np.where(disp > 0, np.abs(Z_meas - depths) / depths, np.inf)
    return dy, e


@lru_cache(maxsize=64)
def _grid_points(crop: Crop, disparities_px: tuple[float, ...]) -> tuple[F64, F64]:
    """The grid repeated per disparity, and ``1 / disp`` for each point."""
    xy = _grid(crop, GRID)
    disp = np.asarray(disparities_px, dtype=np.float64)
    return np.repeat(xy, len(disp), axis=0), np.tile(1.0 / disp, len(xy))


def harm_labels(
    rig: RectifiedRig,
    crop: Crop,
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
) -> HarmLabels:
    """``misalignment_px`` and ``depth_error`` over the grid and the disparity set.

    Args:
        rig: ``S``'s rectification and ``T``'s extrinsics (module docstring).
        crop: the sample's crop ``(x, y, w, h)`` in the full-size rectified left image.
        disparities_px: disparities of the scene points, full-size rectified pixels.
    """
    pts, inv_disp = _grid_points(Crop(*(int(v) for v in crop)), tuple(disparities_px))
    dy, e = point_errors(rig, pts, -float(rig.P2[0, 3]) * inv_disp)
    return HarmLabels(
        misalignment_px=float(np.sqrt(np.mean(dy * dy))), depth_error=float(np.median(e))
    )


def harm_labels_at_depths(rig: RectifiedRig, crop: Crop, depth_at: F64) -> HarmLabels:
    """The same statistics over the scene's own depths at the grid pixels.

    Args:
        depth_at: (ny, nx) depths in the rectified left frame at :func:`grid_pixels` (row-major
            as that function orders them), metres; non-finite entries (sky) are left out.
    """
    xy = grid_pixels(crop)
    Z = np.asarray(depth_at, dtype=np.float64).ravel()
    keep = np.isfinite(Z) & (Z > 0)
    if not np.any(keep):
        return HarmLabels(misalignment_px=float("nan"), depth_error=float("nan"))
    dy, e = point_errors(rig, xy[keep], Z[keep])
    return HarmLabels(
        misalignment_px=float(np.sqrt(np.mean(dy * dy))), depth_error=float(np.median(e))
    )
