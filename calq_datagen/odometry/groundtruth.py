"""Ground-truth poses of a stereo sequence's left camera, from the files next to its frames.

Three layouts are understood (the first one found wins)::

    <drive>/                                  KITTI layout (raw, synthetic)
        image_02/data/0000000000.png ...      frames; image_02/timestamps.txt (optional)
        poses.txt                             synthetic: KITTI odometry format, one line per frame
                                              index: 12 numbers, row-major (3, 4) camera-to-world
        oxts/data/0000000000.txt ...          KITTI raw GPS/IMU: lat lon alt roll pitch yaw ...
        oxts/timestamps.txt
    <date>/calib_imu_to_velo.txt, calib_velo_to_cam.txt, calib_cam_to_cam.txt   (for oxts)

    <sequence>/mav0/                          EuRoC ASL
        cam0/data/<t_ns>.png, cam0/sensor.yaml (T_BS: camera -> body)
        state_groundtruth_estimate0/data.csv  t_ns, p_RS_R (3), q_RS_R (w, x, y, z), ...

Poses are ``T_world_cam`` (4, 4), camera to world, metres, of the left camera of the frames'
calibration: the raw left camera for raw frames (KITTI ``_extract``, synthetic, EuRoC cam0),
the rectified left camera for KITTI ``_sync`` frames. KITTI OXTS poses use the standard
conversion of the KITTI devkit (Mercator projection with the scale of the first latitude,
``R = Rz(yaw) Ry(pitch) Rx(roll)``), then ``T_world_cam = T_world_imu @ inv(T_cam_imu)`` with
``T_cam_imu = T_cam_cam00 @ T_cam00_velo @ T_velo_imu``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import yaml

from calq_common.errors import SourceError

EARTH_RADIUS_M = 6378137.0


class _FrameLike(Protocol):
    frame_id: str
    left_path: Path
    timestamp: float


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground-truth poses of a sequence and the times of its frames on the same clock.

    Attributes:
        times: (M,) float64 seconds of the poses.
        T_world_cam: (M, 4, 4) float64 left camera to world, metres.
        frame_times: (N,) float64 seconds of the N frames asked for, on the clock of ``times``.
        kind: ``"poses.txt"``, ``"kitti-oxts"``, ``"kitti-odometry"`` or ``"euroc"``.
        path: the file the poses came from.
        max_diff: largest time difference (s) at which a pose and a frame are associated.
    """

    times: np.ndarray
    T_world_cam: np.ndarray
    frame_times: np.ndarray
    kind: str
    path: Path
    max_diff: float


def kitti_drive(left_path: Path) -> Path | None:
    """``<drive>`` of ``<drive>/image_XX/data/<n>.png``, or None for another layout."""
    p = Path(left_path)
    if p.parent.name == "data" and p.parents[1].name.startswith("image_"):
        return p.parents[2]
    return None


def euroc_mav0(left_path: Path) -> Path | None:
    """``<sequence>/mav0`` of ``mav0/camX/data/<t_ns>.png``, or None for another layout."""
    p = Path(left_path)
    if p.parent.name == "data" and len(p.parents) > 3 and p.parents[2].name == "mav0":
        return p.parents[2]
    return None


def parse_kitti_timestamps(path: Path) -> np.ndarray:
    """KITTI ``timestamps.txt`` lines (``2011-09-26 14:14:10.911916288``) as (n,) seconds."""
    out = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            t = np.datetime64(line.strip().replace(" ", "T"), "ns")
        except ValueError as exc:
            raise SourceError(
                f"{path}: line {lineno}: expected a time like 2011-09-26 14:14:10.911916288, "
                f"got {line.strip()[:40]!r}"
            ) from exc
        out.append(t.astype(np.int64) * 1e-9)
    return np.asarray(out, dtype=np.float64)


def _frame_index(frame: _FrameLike) -> int:
    stem = Path(frame.left_path).stem
    if not stem.isdigit():
        raise SourceError(f"{frame.left_path}: expected a numbered frame file like 0000000005.png")
    return int(stem)


def _kitti_frame_times(frames: Sequence[_FrameLike], drive: Path) -> np.ndarray:
    """Frame times from ``image_XX/timestamps.txt`` (by frame number) or the frames' own."""
    cam_dir = Path(frames[0].left_path).parents[1]
    stamps = cam_dir / "timestamps.txt"
    if not stamps.is_file():
        return np.asarray([f.timestamp for f in frames], dtype=np.float64)
    table = parse_kitti_timestamps(stamps)
    idx = np.asarray([_frame_index(f) for f in frames])
    if idx.max() >= len(table):
        raise SourceError(
            f"{stamps}: expected a line for frame {idx.max()}, found {len(table)} lines"
        )
    return table[idx]


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI odometry ``poses.txt``: (n, 4, 4) camera-to-world poses, one per line."""
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 12 or not np.all(np.isfinite(values)):
            raise SourceError(f"{path}: line {lineno}: expected 12 numbers (a 3x4 pose)")
        T = np.eye(4)
        T[:3, :4] = np.reshape(values, (3, 4))
        rows.append(T)
    if not rows:
        raise SourceError(f"{path}: expected one pose per line, found none")
    return np.asarray(rows)


def _from_poses_txt(frames: Sequence[_FrameLike], drive: Path) -> GroundTruth:
    path = drive / "poses.txt"
    poses = read_kitti_poses(path)
    idx = np.asarray([_frame_index(f) for f in frames])
    if idx.max() >= len(poses):
        raise SourceError(f"{path}: expected a pose for frame {idx.max()}, found {len(poses)}")
    times = _kitti_frame_times(frames, drive)
    return GroundTruth(times, poses[idx], times, "poses.txt", path, max_diff=1e-6)


def _read_key_values(path: Path) -> dict[str, np.ndarray]:
    """``key: numbers`` lines of a KITTI calibration file (non-numeric values skipped)."""
    if not path.is_file():
        raise SourceError(f"{path}: calibration file not found (needed with oxts ground truth)")
    out = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.asarray([float(v) for v in value.split()])
        except ValueError:
            continue
    return out


def _rt(values: dict[str, np.ndarray], r: str, t: str, path: Path) -> np.ndarray:
    if r not in values or t not in values or values[r].size != 9 or values[t].size != 3:
        raise SourceError(f"{path}: expected keys {r} (9 numbers) and {t} (3 numbers)")
    T = np.eye(4)
    T[:3, :3] = values[r].reshape(3, 3)
    T[:3, 3] = values[t]
    return T


def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """KITTI OXTS rows (n, >= 6: lat, lon [deg], alt [m], roll, pitch, yaw [rad]) -> T_world_imu.

    Mercator projection scaled by the first latitude (the KITTI devkit's ``convertOxtsToPose``);
    the world origin is the first position. Returns (n, 4, 4).
    """
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    roll, pitch, yaw = oxts[:, 3], oxts[:, 4], oxts[:, 5]
    scale = np.cos(np.radians(lat[0]))
    tx = scale * EARTH_RADIUS_M * np.radians(lon)
    ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    t = np.stack([tx, ty, alt], axis=1)
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    n = len(oxts)
    Rx = np.tile(np.eye(3), (n, 1, 1))
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = cr, -sr, sr, cr
    Ry = np.tile(np.eye(3), (n, 1, 1))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = cp, sp, -sp, cp
    Rz = np.tile(np.eye(3), (n, 1, 1))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = cy, -sy, sy, cy
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rz @ Ry @ Rx
    T[:, :3, 3] = t - t[0]
    return T


def _T_cam_imu(date_dir: Path, camera: str, rectified: bool) -> np.ndarray:
    """(4, 4) IMU -> left camera (``camera``, raw or rectified) from the KITTI calib files."""
    imu_velo = date_dir / "calib_imu_to_velo.txt"
    velo_cam = date_dir / "calib_velo_to_cam.txt"
    cam_cam = date_dir / "calib_cam_to_cam.txt"
    T_velo_imu = _rt(_read_key_values(imu_velo), "R", "T", imu_velo)
    T_cam00_velo = _rt(_read_key_values(velo_cam), "R", "T", velo_cam)
    cc = _read_key_values(cam_cam)
    if rectified:
        if f"P_rect_{camera}" not in cc or "R_rect_00" not in cc:
            raise SourceError(f"{cam_cam}: expected keys R_rect_00 and P_rect_{camera}")
        P = cc[f"P_rect_{camera}"].reshape(3, 4)
        T_rect00_cam00 = np.eye(4)
        T_rect00_cam00[:3, :3] = cc["R_rect_00"].reshape(3, 3)
        T_cam_rect00 = np.eye(4)
        T_cam_rect00[0, 3] = P[0, 3] / P[0, 0]
        T_cam_cam00 = T_cam_rect00 @ T_rect00_cam00
    else:
        T_cam_cam00 = _rt(cc, f"R_{camera}", f"T_{camera}", cam_cam)
    return T_cam_cam00 @ T_cam00_velo @ T_velo_imu


def _from_oxts(frames: Sequence[_FrameLike], drive: Path) -> GroundTruth:
    data_dir = drive / "oxts" / "data"
    files = sorted(data_dir.glob("*.txt"))
    stamps = drive / "oxts" / "timestamps.txt"
    if not stamps.is_file():
        raise SourceError(f"{stamps}: missing (needed to associate oxts poses with frames)")
    rows = []
    for f in files:
        values = np.asarray(f.read_text().split(), dtype=np.float64)
        if values.size < 6:
            raise SourceError(f"{f}: expected at least 6 numbers (lat lon alt roll pitch yaw)")
        rows.append(values[:6])
    times = parse_kitti_timestamps(stamps)
    if len(times) != len(rows):
        raise SourceError(f"{stamps}: expected {len(rows)} lines (one per oxts file)")
    camera = Path(frames[0].left_path).parents[1].name.removeprefix("image_")
    rectified = drive.name.endswith("_sync")
    T_world_imu = oxts_to_poses(np.asarray(rows))
    T_imu_cam = np.linalg.inv(_T_cam_imu(drive.parent, camera, rectified))
    return GroundTruth(
        times=times,
        T_world_cam=T_world_imu @ T_imu_cam,
        frame_times=_kitti_frame_times(frames, drive),
        kind="kitti-oxts",
        path=data_dir,
        max_diff=0.02,
    )


def _quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) -> (n, 3, 3) rotations."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _euroc_T_BS(sensor_yaml: Path) -> np.ndarray:
    if not sensor_yaml.is_file():
        raise SourceError(f"{sensor_yaml}: missing (T_BS of the camera is needed)")
    text = "\n".join(ln for ln in sensor_yaml.read_text().splitlines() if not ln.startswith("%"))
    try:
        data = np.asarray(yaml.safe_load(text)["T_BS"]["data"], dtype=np.float64)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise SourceError(f"{sensor_yaml}: expected T_BS with 16 numbers in 'data'") from exc
    if data.size != 16:
        raise SourceError(f"{sensor_yaml}: expected T_BS with 16 numbers, got {data.size}")
    return data.reshape(4, 4)


def _from_euroc(frames: Sequence[_FrameLike], mav0: Path) -> GroundTruth:
    path = mav0 / "state_groundtruth_estimate0" / "data.csv"
    try:
        table = np.loadtxt(path, delimiter=",", comments="#", ndmin=2, usecols=range(8))
    except ValueError as exc:
        raise SourceError(
            f"{path}: expected rows 't_ns, p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...'"
        ) from exc
    if len(table) == 0:
        raise SourceError(f"{path}: no ground-truth rows")
    # Integer nanoseconds exceed float64's exact range; re-read the time column as integers.
    t_ns = np.asarray(
        [int(ln.split(",")[0]) for ln in path.read_text().splitlines() if ln and ln[0] != "#"]
    )
    T_world_body = np.tile(np.eye(4), (len(table), 1, 1))
    T_world_body[:, :3, :3] = _quat_wxyz_to_R(table[:, 4:8])
    T_world_body[:, :3, 3] = table[:, 1:4]
    cam = Path(frames[0].left_path).parents[1]
    T_body_cam = _euroc_T_BS(cam / "sensor.yaml")
    frame_ns = []
    for f in frames:
        stem = Path(f.left_path).stem
        if not stem.isdigit():
            raise SourceError(f"{f.left_path}: expected an EuRoC image named <t_ns>.png")
        frame_ns.append(int(stem))
    t0 = min(int(t_ns[0]), min(frame_ns))
    return GroundTruth(
        times=(t_ns - t0) * 1e-9,
        T_world_cam=T_world_body @ T_body_cam,
        frame_times=(np.asarray(frame_ns) - t0) * 1e-9,
        kind="euroc",
        path=path,
        max_diff=0.01,
    )


def _from_kitti_odometry(frames: Sequence[_FrameLike], path: Path) -> GroundTruth:
    """KITTI odometry: one pose per frame number (the file stem) in ``path``."""
    poses = read_kitti_poses(path)
    idx = np.asarray([_frame_index(f) for f in frames])
    if idx.max() >= len(poses):
        raise SourceError(f"{path}: expected a pose for frame {idx.max()}, found {len(poses)}")
    times = np.asarray([f.timestamp for f in frames], dtype=np.float64)
    return GroundTruth(times, poses[idx], times, "kitti-odometry", path, max_diff=1e-6)


def kitti_odometry_poses(left_path: Path) -> Path | None:
    """The poses of the KITTI odometry sequence ``<seq>/<image folder>/<n>.png`` belongs to."""
    from calq_datagen.formats.kitti_odometry import FILE_NAME
    from calq_datagen.sources.kitti_odometry import poses_path

    seq = Path(left_path).parents[1]
    return poses_path(seq) if (seq / FILE_NAME).is_file() else None


def load_ground_truth(frames: Sequence[_FrameLike]) -> GroundTruth:
    """Ground-truth left-camera poses for ``frames`` (one sequence), found next to them.

    Raises :class:`SourceError` naming the sequence when no ground truth is found.
    """
    if not frames:
        raise SourceError("no frames given, expected at least one to find ground truth")
    first = Path(frames[0].left_path)
    odometry = kitti_odometry_poses(first)
    if odometry is not None:
        return _from_kitti_odometry(frames, odometry)
    drive = kitti_drive(first)
    if drive is not None:
        if (drive / "poses.txt").is_file():
            return _from_poses_txt(frames, drive)
        if (drive / "oxts" / "data").is_dir():
            return _from_oxts(frames, drive)
        where = drive
        expected = "poses.txt or oxts/data/*.txt"
    else:
        mav0 = euroc_mav0(first)
        if mav0 is not None and (mav0 / "state_groundtruth_estimate0" / "data.csv").is_file():
            return _from_euroc(frames, mav0)
        where = mav0 if mav0 is not None else first.parent
        expected = "mav0/state_groundtruth_estimate0/data.csv"
    raise SourceError(
        f"{where}: no ground-truth poses for this sequence (expected {expected}); "
        "odometry evaluation needs them"
    )
