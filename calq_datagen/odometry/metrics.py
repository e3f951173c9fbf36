"""Trajectory errors of an odometry run against ground truth, computed by evo.

evo (``evo.core.sync``, ``evo.core.trajectory``, ``evo.core.metrics``) associates the estimated
poses with the ground truth by timestamp, aligns them with Umeyama's method in SE(3) (no scale:
stereo odometry is metric, so a wrong baseline shows as error), and computes:

- ATE: RMSE of the translation part of the absolute pose error after alignment, metres;
- RPE: RMSE of the translation part of the relative pose error over ``rpe_delta`` frames,
  metres (drift per ``rpe_delta`` frames; at 10 Hz and ``rpe_delta = 10``: per second);
- the path length of the associated ground truth, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calq_datagen.odometry.groundtruth import GroundTruth

DEFAULT_RPE_DELTA = 10
MIN_POSES = 3


@dataclass(frozen=True)
class TrajectoryErrors:
    """ATE and RPE (metres) of an estimated trajectory; NaN when too few poses matched."""

    ate_rmse: float
    rpe: float
    path_length: float
    matched: int


def _trajectory(times: np.ndarray, poses: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D  # evo is heavy: imported when used

    return PoseTrajectory3D(poses_se3=list(poses), timestamps=np.asarray(times, dtype=np.float64))


def _rigid(T: np.ndarray) -> np.ndarray:
    """(n, 4, 4) poses with the rotation re-orthonormalised (evo checks SE(3) strictly)."""
    out = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(out[:, :3, :3])
    out[:, :3, :3] = U @ Vt
    return out


def trajectory_errors(
    frame_times: np.ndarray,
    T_world_cam_est: np.ndarray,
    gt: GroundTruth,
    rpe_delta: int = DEFAULT_RPE_DELTA,
) -> TrajectoryErrors:
    """ATE RMSE, RPE and path length of an estimate against ground truth (evo, SE(3) alignment).

    Args:
        frame_times: (N,) seconds of the frames, on the clock of ``gt.times``.
        T_world_cam_est: (N, 4, 4) estimated left-camera poses (camera to world, metres, the
            same camera as the ground truth); rows with NaN (untracked frames) are left out.
        gt: the ground truth.
        rpe_delta: frame distance of the relative pose error.
    """
    from evo.core import geometry, metrics, sync  # evo is heavy: imported when used

    valid = np.all(np.isfinite(T_world_cam_est.reshape(len(T_world_cam_est), -1)), axis=1)
    nan = TrajectoryErrors(float("nan"), float("nan"), float("nan"), int(valid.sum()))
    if valid.sum() < MIN_POSES:
        return nan
    est = _trajectory(np.asarray(frame_times)[valid], _rigid(T_world_cam_est[valid]))
    ref = _trajectory(gt.times, _rigid(gt.T_world_cam))
    try:
        ref, est = sync.associate_trajectories(ref, est, max_diff=gt.max_diff)
    except sync.SyncException:
        return TrajectoryErrors(float("nan"), float("nan"), float("nan"), 0)
    if est.num_poses < MIN_POSES:
        return TrajectoryErrors(float("nan"), float("nan"), float("nan"), est.num_poses)
    try:
        est.align(ref, correct_scale=False)
    except geometry.GeometryException:  # the estimate never moved: no alignment exists
        return TrajectoryErrors(float("nan"), float("nan"), float("nan"), est.num_poses)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe_value = float("nan")
    delta = min(int(rpe_delta), est.num_poses - 1)
    if delta >= 1:
        rpe = metrics.RPE(
            metrics.PoseRelation.translation_part, delta=delta, delta_unit=metrics.Unit.frames
        )
        rpe.process_data((ref, est))
        rpe_value = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    return TrajectoryErrors(
        ate_rmse=float(ape.get_statistic(metrics.StatisticsType.rmse)),
        rpe=rpe_value,
        path_length=float(ref.path_length),
        matched=int(est.num_poses),
    )
