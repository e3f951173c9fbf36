"""Stereo ORB-SLAM3 on rectified frames, through the ``pyorbslam3`` bindings.

This is the only module of calq that imports ``pyorbslam3`` (GPL-3.0, the optional extra
``slam``); it imports it lazily, inside :func:`run_stereo_slam`, so that the rest of calq never
depends on it.

ORB-SLAM3 is told what a rig that believes its stored calibration would tell it: the rectified
left intrinsics ``P1[:, :3]`` and ``bf = fx * baseline`` of that calibration, with zero
distortion (the images are already rectified). The settings use the legacy ORB-SLAM2 key style
(``Camera.fx ... Camera.bf``, ``ThDepth``, ``ORBextractor.*``, no ``File.version``), since the
``File.version: "1.0"`` format with ``Camera.type: "Rectified"`` crashes in this build.

ORB-SLAM3 prints a lot on stdout and stderr, and ends the process (``exit``) on a vocabulary it
cannot read; check a vocabulary first (:func:`calq_datagen.odometry.vocabulary.check_vocabulary`)
and run the SLAM in a process of its own (see :mod:`calq_datagen.odometry.runner`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# TrackingState values of ORB-SLAM3 (``Tracking::eTrackingState``), as pyorbslam3 exposes them.
STATE_SYSTEM_NOT_READY = -1
STATE_NO_IMAGES_YET = 0
STATE_NOT_INITIALIZED = 1
STATE_OK = 2
STATE_RECENTLY_LOST = 3
STATE_LOST = 4
STATE_NAMES = {
    STATE_SYSTEM_NOT_READY: "SYSTEM_NOT_READY",
    STATE_NO_IMAGES_YET: "NO_IMAGES_YET",
    STATE_NOT_INITIALIZED: "NOT_INITIALIZED",
    STATE_OK: "OK",
    STATE_RECENTLY_LOST: "RECENTLY_LOST",
    STATE_LOST: "LOST",
    5: "OK_KLT",
}
_NOT_TRACKING = (STATE_LOST, STATE_NOT_INITIALIZED, STATE_NO_IMAGES_YET, STATE_SYSTEM_NOT_READY)


@dataclass(frozen=True)
class StereoRig:
    """The rectified stereo camera as ORB-SLAM3 is told it.

    Attributes:
        fx, fy, cx, cy: rectified left intrinsics (``P1[:, :3]``), pixels.
        baseline_m: distance between the rectified camera centres, metres (> 0).
        image_size: ``(width, height)`` of the rectified images, pixels.
        fps: frame rate, Hz (ORB-SLAM3 derives keyframe spacing from it).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    image_size: tuple[int, int]
    fps: float = 10.0

    @classmethod
    def from_projections(
        cls, P1: np.ndarray, P2: np.ndarray, image_size: tuple[int, int], fps: float = 10.0
    ) -> StereoRig:
        """From the rectified projections ``P1, P2`` (3, 4) of ``cv2.stereoRectify``.

        With ``CALIB_ZERO_DISPARITY`` and a horizontal baseline, ``P2[0, 3] = -fx * B`` (or
        ``+fx * B`` when the right camera sits on the left), so ``B = |P2[0, 3]| / fx``.
        """
        fx = float(P1[0, 0])
        baseline = abs(float(P2[0, 3]) - float(P1[0, 3])) / fx
        return cls(
            fx=fx,
            fy=float(P1[1, 1]),
            cx=float(P1[0, 2]),
            cy=float(P1[1, 2]),
            baseline_m=baseline,
            image_size=(int(image_size[0]), int(image_size[1])),
            fps=float(fps),
        )


@dataclass(frozen=True)
class OrbParams:
    """ORB extractor and stereo settings of ORB-SLAM3 (its KITTI example values).

    ``th_depth`` is in baselines: points closer than ``th_depth * baseline`` metres count as
    "close" (triangulated from one stereo frame).
    """

    n_features: int = 2000
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7
    th_depth: float = 35.0


def settings_text(rig: StereoRig, orb: OrbParams = OrbParams()) -> str:
    """ORB-SLAM3 settings (OpenCV YAML, legacy ORB-SLAM2 keys) for a rectified stereo rig.

    Reals are written with a decimal point: ORB-SLAM3 rejects ``Camera.k1: 0`` (an integer).
    """
    if not rig.baseline_m > 0 or not rig.fx > 0 or not rig.fy > 0:
        raise ValueError(f"expected a positive baseline and focal lengths, got {rig}")
    w, h = rig.image_size
    reals = {
        "Camera.fx": rig.fx,
        "Camera.fy": rig.fy,
        "Camera.cx": rig.cx,
        "Camera.cy": rig.cy,
        "Camera.k1": 0.0,
        "Camera.k2": 0.0,
        "Camera.p1": 0.0,
        "Camera.p2": 0.0,
    }
    lines = ["%YAML:1.0", 'Camera.type: "PinHole"']
    lines += [f"{k}: {v:.9f}" for k, v in reals.items()]
    lines += [
        f"Camera.width: {int(w)}",
        f"Camera.height: {int(h)}",
        f"Camera.fps: {rig.fps:.6f}",
        f"Camera.bf: {rig.fx * rig.baseline_m:.9f}",
        "Camera.RGB: 1",
        f"ThDepth: {orb.th_depth:.6f}",
        f"ORBextractor.nFeatures: {int(orb.n_features)}",
        f"ORBextractor.scaleFactor: {orb.scale_factor:.6f}",
        f"ORBextractor.nLevels: {int(orb.n_levels)}",
        f"ORBextractor.iniThFAST: {int(orb.ini_th_fast)}",
        f"ORBextractor.minThFAST: {int(orb.min_th_fast)}",
        # The map drawer reads these even without a viewer.
        "Viewer.KeyFrameSize: 0.6",
        "Viewer.KeyFrameLineWidth: 2.0",
        "Viewer.GraphLineWidth: 1.0",
        "Viewer.PointSize: 2.0",
        "Viewer.CameraSize: 0.7",
        "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0",
        "Viewer.ViewpointY: -100.0",
        "Viewer.ViewpointZ: -0.1",
        "Viewer.ViewpointF: 2000.0",
    ]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True, eq=False)
class SlamRun:
    """What ORB-SLAM3 reported for each frame of a stereo sequence.

    Attributes:
        timestamps: (N,) float64 seconds, as fed.
        states: (N,) int64 ORB-SLAM3 tracking states (:data:`STATE_NAMES`).
        T_world_rect: (N, 4, 4) float64 pose of the rectified left camera in the SLAM world
            frame (camera to world, metres); NaN where ORB-SLAM3 gave no valid pose.
        tracked_points: (N,) int64 map points tracked in each frame.
        seconds: wall time of the run, seconds.
    """

    timestamps: np.ndarray
    states: np.ndarray
    T_world_rect: np.ndarray
    tracked_points: np.ndarray
    seconds: float

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: frames tracked (state OK)."""
        return self.states == STATE_OK

    @property
    def tracked_fraction(self) -> float:
        """Fraction of the frames whose state is OK."""
        return float(self.ok.mean()) if len(self) else 0.0

    @property
    def first_lost(self) -> int:
        """Index of the first frame that is not tracked after initialisation (``N`` if none).

        A frame counts as lost when ORB-SLAM3 is not initialised at the first frame, or when the
        state becomes LOST (ORB-SLAM3 then starts a new map, whose poses are in another frame).
        """
        bad = np.flatnonzero(np.isin(self.states, _NOT_TRACKING))
        return int(bad[0]) if len(bad) else len(self)

    @property
    def tracked_to_end(self) -> bool:
        """True when tracking started at the first frame, was never LOST and is OK at the end.

        Frames RECENTLY_LOST in between (ORB-SLAM3 then predicts the pose and may recover in the
        same map) lower :attr:`tracked_fraction` but do not end the run.
        """
        return len(self) > 0 and self.first_lost == len(self) and bool(self.ok[-1])


def slam_available() -> tuple[bool, str]:
    """Whether ``pyorbslam3`` imports here, and why not (for a clear skip or error)."""
    try:
        import pyorbslam3  # noqa: F401  (optional extra, GPL: imported only when asked)
    except Exception as exc:  # an ImportError, or a missing system library (OSError)
        return False, (
            f"pyorbslam3 (ORB-SLAM3, the optional extra 'slam', Linux x86-64 wheels only) "
            f"cannot be imported: {type(exc).__name__}: {exc}"
        )
    return True, ""


@contextlib.contextmanager
def redirect_output_fds(path: str | os.PathLike | None) -> Iterator[None]:
    """Send this process's stdout and stderr, at the file-descriptor level, to ``path``.

    ORB-SLAM3 writes through C++ ``cout``/``cerr``, which Python's ``sys.stdout`` does not see.
    ``None`` leaves the descriptors alone.
    """
    if path is None:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    target = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(target, 1)
        os.dup2(target, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, target):
            os.close(fd)


def run_stereo_slam(
    pairs: Iterable[tuple[np.ndarray, np.ndarray, float]],
    rig: StereoRig,
    vocabulary: str | os.PathLike,
    workdir: str | os.PathLike,
    orb: OrbParams = OrbParams(),
    log_path: str | os.PathLike | None = None,
) -> SlamRun:
    """Run stereo ORB-SLAM3 over rectified pairs and record every frame's state and pose.

    Args:
        pairs: ``(left, right, timestamp)``: rectified images (H, W) or (H, W, 3) uint8 RGB of
            ``rig.image_size``, timestamps in seconds, increasing.
        rig: what ORB-SLAM3 is told about the cameras.
        vocabulary: a DBoW2 ORB text vocabulary, already checked (ORB-SLAM3 ends the process on
            a file it cannot read).
        workdir: where the settings file is written.
        log_path: where ORB-SLAM3's own output goes (None: this process's stdout/stderr).
    """
    import pyorbslam3  # the optional extra ``slam``: lazy, so the package imports without it

    settings = Path(workdir) / "orbslam3_settings.yaml"
    settings.write_text(settings_text(rig, orb), encoding="ascii")
    times: list[float] = []
    states: list[int] = []
    poses: list[np.ndarray] = []
    points: list[int] = []
    start = time.perf_counter()
    with redirect_output_fds(log_path):
        slam = pyorbslam3.Slam(
            vocab_file=os.fspath(vocabulary),
            settings_file=os.fspath(settings),
            sensor=pyorbslam3.Sensor.STEREO,
            use_viewer=False,
        )
        try:
            for left, right, t in pairs:
                res = slam.track_stereo(left, right, float(t))
                times.append(float(t))
                states.append(int(res.state))
                pose = res.pose_wc if res.pose_valid and res.pose_wc is not None else None
                poses.append(np.full((4, 4), np.nan) if pose is None else np.asarray(pose))
                points.append(int(res.num_tracked_points))
        finally:
            slam.shutdown()
    return SlamRun(
        timestamps=np.asarray(times, dtype=np.float64),
        states=np.asarray(states, dtype=np.int64),
        T_world_rect=np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4),
        tracked_points=np.asarray(points, dtype=np.int64),
        seconds=time.perf_counter() - start,
    )
