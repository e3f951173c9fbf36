"""Depth of the undrifted right camera, estimated from the undisturbed stereo pair.

Drift geometry (:mod:`.drift`) needs the inverse depth of every raw right pixel to move the
right camera by ``tau``. The synthetic source knows it exactly; for real frames it is estimated
here from the pair itself, rectified with the stored calibration:

1. Rectify both raw images at full size (the stored ``R1, R2, P1, P2``), in grey.
2. Semi-global matching (``cv2.StereoSGBM``, 3-way) with the **right** image as the reference
   (both images mirrored, so that OpenCV's left-reference matcher measures the right view),
   at half resolution for speed (:data:`SGBM_SCALE`); disparities are scaled back.
3. Holes: pixels the matcher rejects (low texture, the left-right check, occlusions) take, per
   row, the smaller of the nearest valid disparities on either side. A hole next to a depth
   edge is usually background seen by one camera only (an occlusion), and the smaller
   disparity is the background's; a 5 x 5 median then removes speckle. Pixels with no valid
   disparity in their row get 0 (treated as far away).
4. Inverse depth in the rectified frame is ``disp / (f B)`` with ``f B = -P2[0, 3]``; it is
   carried onto the raw right pixels through the fixed raw -> rectified mapping, and turned
   into the raw camera's own ``1 / Z`` (the axes differ by ``R2``).

Where this limits fidelity: the matcher's disparity is good to about a pixel on texture and
fails on uniform surfaces (filled as above), so the parallax ``f tau / Z`` is approximate where
depth is, and thin foreground objects can be lost; occlusion edges are filled with background;
at half resolution, structures narrower than about 4 raw pixels are smoothed away. For
``tau`` of a few centimetres the parallax error stays below a pixel except at such places
(measured on the synthetic source against its exact depth: BENCHMARKS.md).

Pure computation (OpenCV on arrays); no files.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calq_datagen.geometry.calibration import StereoCalibration

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

SGBM_SCALE = 0.5
SGBM_BLOCK = 5
MAX_DISPARITY_PX = 192  # full-size rectified pixels; matched at SGBM_SCALE


@dataclass(frozen=True, eq=False)
class DepthModel:
    """The fixed mappings of one stored calibration that depth estimation needs.

    Attributes:
        maps_left, maps_right: full-size ``(map_x, map_y)`` float32 rectification maps.
        raw_to_rect: ``(x, y)`` (H, W) float32 rectified coordinates of every raw right pixel.
        z_factor: (H, W) float32 ``Z_raw / Z_rect`` of every raw right pixel's ray.
        focal_baseline: ``f B``, focal length times baseline of the rectified pair, pixels x metres.
    """

    maps_left: tuple[F32, F32]
    maps_right: tuple[F32, F32]
    raw_to_rect: tuple[F32, F32]
    z_factor: F32
    focal_baseline: float


def depth_model(
    calib: StereoCalibration,
    R2: F64,
    P2: F64,
    maps_left: tuple[F32, F32],
    maps_right: tuple[F32, F32],
) -> DepthModel:
    """Build the :class:`DepthModel` of the stored rectification (once per dataset).

    Args:
        calib: the stored calibration.
        R2, P2: its right rectifying rotation (3, 3) and projection (3, 4).
        maps_left, maps_right: its full-size float32 rectification maps.
    """
    W, H = calib.image_size
    jj, ii = np.mgrid[0:H, 0:W]
    pix = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64).reshape(-1, 1, 2)
    K, D = calib.K_right, np.asarray(calib.D_right, dtype=np.float64)
    if calib.distortion_model == "equidistant":
        rect = cv2.fisheye.undistortPoints(pix, K, D.reshape(4, 1), R=R2, P=P2[:, :3])
    else:
        rect = cv2.undistortPoints(pix, K, D if D.size else np.zeros(5), R=R2, P=P2[:, :3])
    rect = rect.reshape(-1, 2)
    h = np.column_stack([rect, np.ones(len(rect))])
    rays = (R2.T @ np.linalg.solve(P2[:, :3], h.T)).T  # rectified z = 1
    return DepthModel(
        maps_left=maps_left,
        maps_right=maps_right,
        raw_to_rect=(
            rect[:, 0].reshape(H, W).astype(np.float32),
            rect[:, 1].reshape(H, W).astype(np.float32),
        ),
        z_factor=rays[:, 2].reshape(H, W).astype(np.float32),
        focal_baseline=float(-P2[0, 3]),
    )


def _grey(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if img.ndim == 3 and img.shape[2] == 3:
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
    return np.asarray(img.reshape(img.shape[0], img.shape[1]), dtype=np.uint8)


def right_disparity(left_rect: NDArray[np.uint8], right_rect: NDArray[np.uint8]) -> F32:
    """Disparity of every rectified right pixel (``x_left = x_right + disp``), pixels.

    Semi-global matching at :data:`SGBM_SCALE` with the right image as reference; NaN where
    the matcher gave no valid value.
    """
    s = SGBM_SCALE
    size = (round(left_rect.shape[1] * s), round(left_rect.shape[0] * s))
    L = cv2.resize(_grey(left_rect), size, interpolation=cv2.INTER_AREA)
    R = cv2.resize(_grey(right_rect), size, interpolation=cv2.INTER_AREA)
    n = int(np.ceil(MAX_DISPARITY_PX * s / 16.0)) * 16
    b = SGBM_BLOCK
    sgbm = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=n,
        blockSize=b,
        P1=8 * b * b,
        P2=32 * b * b,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=50,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    # mirrored: the right image becomes OpenCV's (left) reference
    raw = sgbm.compute(np.ascontiguousarray(R[:, ::-1]), np.ascontiguousarray(L[:, ::-1]))
    disp = raw[:, ::-1].astype(np.float32) / 16.0
    disp[raw[:, ::-1] < 0] = np.nan
    size_full = (left_rect.shape[1], left_rect.shape[0])
    full = cv2.resize(disp, size_full, interpolation=cv2.INTER_NEAREST)
    return np.asarray(full / s, dtype=np.float32)


def fill_holes(disp: F32) -> F32:
    """Fill NaN disparities per row with the smaller nearest valid neighbour, then a median.

    Rows without any valid value become 0.
    """
    H, W = disp.shape
    valid = np.isfinite(disp)
    idx = np.where(valid, np.arange(W)[None, :], -1)
    left_idx = np.maximum.accumulate(idx, axis=1)
    idx_r = np.where(valid, np.arange(W)[None, :], W)
    right_idx = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(H)[:, None]
    big = np.float32(np.inf)
    from_left = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, W - 1)], big)
    from_right = np.where(right_idx < W, disp[rows, np.clip(right_idx, 0, W - 1)], big)
    filled = np.where(valid, disp, np.minimum(from_left, from_right))
    filled = np.where(np.isfinite(filled), filled, 0.0).astype(np.float32)
    return np.asarray(cv2.medianBlur(filled, 5), dtype=np.float32)


def estimate_inverse_depth(
    left_raw: NDArray[np.uint8], right_raw: NDArray[np.uint8], model: DepthModel
) -> F32:
    """(H, W) float32 ``1 / Z`` of every raw right pixel, estimated from the undisturbed pair.

    See the module docstring for the method and its limits.
    """
    left_rect = np.asarray(cv2.remap(left_raw, *model.maps_left, cv2.INTER_LINEAR), np.uint8)
    right_rect = np.asarray(cv2.remap(right_raw, *model.maps_right, cv2.INTER_LINEAR), np.uint8)
    disp = fill_holes(right_disparity(left_rect, right_rect))
    inv_rect = np.maximum(disp, 0.0) / np.float32(model.focal_baseline)
    on_raw = cv2.remap(inv_rect, *model.raw_to_rect, cv2.INTER_NEAREST)
    return np.asarray(on_raw / model.z_factor, dtype=np.float32)
