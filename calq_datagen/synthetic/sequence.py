"""The embedded synthetic stereo sequence: a procedural street seen by a known, distorted rig.

A new user has no KITTI or EuRoC data, so calq renders its own: an endless textured street
(road with markings, pavements and kerbs, building facades with windows, shops, signs and doors,
parked cars, trees, lamps, traffic signs, sky with clouds; see :mod:`.street` and
:mod:`.shading`) driven through at 10 Hz on a smooth path with gentle turns. One static world
per seed, so stereo odometry can track hundreds of frames.

Every raw pixel is rendered by casting the ray of its *distorted* pixel coordinate (undistorted
once per camera, :mod:`.raycast`) into the scene, so the images carry the calibration's true
lens distortion and extrinsics; the right camera sits at ``x_right = R_right_left @ x_left +
T_right_left``. Ground truth is exact: the calibration written next to the images is the one
rendered, and ``poses.txt`` holds the left camera's true poses.

Output (KITTI raw layout, read back by :class:`~calq_datagen.sources.kitti.KittiSource`)::

    DIR/2011_09_26/
        calib_cam_to_cam.txt                  the rig, KITTI writer (cameras 02 / 03)
        2011_09_26_drive_0001_extract/
            image_02/data/0000000000.png ...  left, RGB uint8, raw (distorted)
            image_02/timestamps.txt           "2011-09-26 12:00:00.000000000", 10 Hz
            image_03/data/...                 right
            image_03/timestamps.txt
            depth_02/data/0000000000.png ...  left inverse depth, 16-bit, round(16384 / Z[m]),
            depth_03/data/...                 0 = sky (:mod:`.depthmap`); right
            poses.txt                         KITTI odometry: 12 numbers (3x4 row-major) per
                                              line, left camera -> frame-0 left camera
            synthetic.json                    what was rendered (seed, frames, calibration)

The tree is built in a temporary folder and renamed into place at the end, so an interrupted
render never looks complete. Rendering functions are pure; only :func:`render_sequence` and
:func:`ensure_synthetic` write.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from calq_common.errors import SourceError
from calq_common.images import write_image
from calq_common.progress import Progress
from calq_common.workers import init_worker
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.synthetic.depthmap import write_inverse_depth
from calq_datagen.synthetic.render import (
    FRAME_RATE_HZ,
    RENDERER_VERSION,
    StereoRenderer,
    default_calibration,
    left_poses,
    scale_calibration,
)

DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0001_extract"
CAMERAS = ("02", "03")
MARKER = "synthetic.json"
POSES = "poses.txt"
_START = datetime(2011, 9, 26, 12, 0, 0)


# -- writing ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticSequence:
    """A rendered sequence on disk (see the module docstring for the layout)."""

    root: Path
    frames: int
    seed: int
    calibration: StereoCalibration
    seconds: float  # rendering wall time, 0 when reused

    @property
    def date_dir(self) -> Path:
        return self.root / DATE

    @property
    def drive_dir(self) -> Path:
        return self.root / DATE / DRIVE


def _spec(frames: int, seed: int, calib: StereoCalibration) -> dict:
    return {
        "renderer_version": RENDERER_VERSION,
        "frames": int(frames),
        "seed": int(seed),
        "rate_hz": FRAME_RATE_HZ,
        "calibration": calib.to_dict(include_source=False),
    }


def _resolve_calibration(
    calibration: StereoCalibration | None, image_size: tuple[int, int] | None
) -> StereoCalibration:
    calib = calibration if calibration is not None else default_calibration()
    if image_size is not None:
        calib = scale_calibration(calib, image_size)
    return calib


def timestamp_text(index: int, rate_hz: float = FRAME_RATE_HZ) -> str:
    """KITTI ``timestamps.txt`` line of frame ``index`` (nanosecond digits)."""
    ns = round(index * 1e9 / rate_hz)
    t = _START + timedelta(microseconds=ns // 1000)
    return t.strftime("%Y-%m-%d %H:%M:%S") + f".{t.microsecond:06d}{ns % 1000:03d}"


def pose_lines(poses: np.ndarray) -> str:
    """KITTI odometry text of (N, 4, 4) poses: the top 3 x 4 of each, row-major, one per line."""
    return "".join(" ".join(f"{v:.12e}" for v in M[:3].reshape(-1)) + "\n" for M in poses)


def read_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) poses from a KITTI odometry ``poses.txt`` (12 numbers per line)."""
    path = Path(path)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise SourceError(f"{path}: cannot read poses ({exc.strerror or exc})") from exc
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, r in enumerate(rows):
        try:
            vals = [float(v) for v in r]
        except ValueError:
            vals = []
        if len(vals) != 12:
            raise SourceError(f"{path}: line {i + 1}: expected 12 numbers (a 3x4 pose)")
        out[i, :3] = np.reshape(vals, (3, 4))
    return out


def _render_chunk(
    calib_json: str, seed: int, start: int, stop: int, drive_dir: str
) -> tuple[int, float]:
    """Render frames ``[start, stop)`` into ``drive_dir`` (a worker task); (count, seconds)."""
    t0 = time.perf_counter()
    renderer = _cached_renderer(calib_json, seed)
    base = Path(drive_dir)
    for i in range(start, stop):
        for cam, side in zip(CAMERAS, ("left", "right"), strict=True):
            # the image and its inverse depth from one ray trace
            image, inv = renderer.render_with_depth(i, side)
            write_image(base / f"image_{cam}" / "data" / f"{i:010d}.png", image)
            write_inverse_depth(base / f"depth_{cam}" / "data" / f"{i:010d}.png", inv)
    return stop - start, time.perf_counter() - t0


_RENDERERS: dict[tuple[str, int], StereoRenderer] = {}


def _cached_renderer(calib_json: str, seed: int) -> StereoRenderer:
    key = (calib_json, seed)
    if key not in _RENDERERS:
        _RENDERERS.clear()
        _RENDERERS[key] = StereoRenderer(StereoCalibration.from_json(calib_json), seed)
    return _RENDERERS[key]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale(root: Path) -> None:
    """Remove temporary folders of renders whose process no longer runs."""
    for p in root.glob(".*-synth-*"):
        try:
            pid = int(p.name.split("-")[2])
        except (IndexError, ValueError):
            continue
        if p.is_dir() and not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def render_sequence(
    out_dir: str | Path,
    frames: int = 100,
    seed: int = 0,
    calibration: StereoCalibration | None = None,
    image_size: tuple[int, int] | None = None,
    workers: int = 1,
    progress: Progress | None = None,
) -> SyntheticSequence:
    """Render ``frames`` stereo pairs into ``out_dir`` in KITTI raw layout (atomic).

    Args:
        out_dir: the dataset root; ``out_dir/2011_09_26`` is (re)placed as a whole.
        frames: number of pairs (10 Hz).
        seed: the world and the drive.
        calibration: the rig (default: :func:`default_calibration`); radial-tangential only,
            since the KITTI calibration file has no other model.
        image_size: ``(width, height)`` to render at, scaling the intrinsics.
        workers: processes rendering in parallel.
        progress: called with the number of pairs finished after each chunk.

    Raises:
        SourceError: ``out_dir/2011_09_26`` exists but is not a synthetic render.
    """
    # imported here: the formats package imports nothing from sources, but keep the edge clear
    from calq_datagen.formats import load_calibration, write_kitti_cam_to_cam

    if frames < 1:
        raise SourceError(f"frames: expected a positive number of frames, got {frames}")
    if workers < 1:
        raise SourceError(f"workers: expected at least 1 worker, got {workers}")
    calib = _resolve_calibration(calibration, image_size)
    if calib.distortion_model != "radtan":
        raise SourceError(
            f"calibration ({calib.source}): the KITTI layout holds radial-tangential "
            f"calibrations only, got {calib.distortion_model!r}"
        )
    root = Path(out_dir)
    final = root / DATE
    if final.exists() and not (final / DRIVE / MARKER).is_file():
        raise SourceError(
            f"{final}: exists and is not a synthetic render (no {DRIVE}/{MARKER}); "
            "expected an empty or synthetic --out folder"
        )
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-synth-{os.getpid()}-", dir=root))
    except OSError as exc:
        raise SourceError(f"{root}: cannot create the output folder ({exc.strerror})") from exc
    _remove_stale(root)
    t0 = time.perf_counter()
    try:
        date_dir = tmp / DATE
        drive = date_dir / DRIVE
        for cam in CAMERAS:
            (drive / f"image_{cam}" / "data").mkdir(parents=True)
            (drive / f"depth_{cam}" / "data").mkdir(parents=True)
        calib_path = write_kitti_cam_to_cam(date_dir / "calib_cam_to_cam.txt", calib, CAMERAS)
        rendered = load_calibration(calib_path, format="kitti", cameras=CAMERAS)
        _render_all(rendered, seed, frames, drive, workers, progress)
        stamps = "".join(timestamp_text(i) + "\n" for i in range(frames))
        for cam in CAMERAS:
            (drive / f"image_{cam}" / "timestamps.txt").write_text(stamps)
        (drive / POSES).write_text(pose_lines(left_poses(seed, frames)))
        (drive / MARKER).write_text(json.dumps(_spec(frames, seed, calib), indent=1) + "\n")
        old = root / f".old-synth-{os.getpid()}"
        if final.exists():
            os.replace(final, old)
        os.replace(date_dir, final)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        raise SourceError(f"{root}: cannot write the synthetic sequence ({exc})") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return SyntheticSequence(root, frames, seed, rendered, time.perf_counter() - t0)


def _render_all(
    calib: StereoCalibration,
    seed: int,
    frames: int,
    drive: Path,
    workers: int,
    progress: Progress | None,
) -> None:
    chunk = max(1, min(8, -(-frames // (4 * workers))))
    starts = list(range(0, frames, chunk))
    calib_json = calib.to_json(include_source=False)
    tasks = [(calib_json, seed, a, min(a + chunk, frames), str(drive)) for a in starts]
    if workers == 1:
        for task in tasks:
            n, _ = _render_chunk(*task)
            if progress:
                progress(n)
        return
    from joblib import Parallel, delayed

    pool = Parallel(
        n_jobs=workers,
        backend="loky",
        return_as="generator_unordered",
        initializer=init_worker,
        initargs=(os.getpid(),),
    )
    for n, _ in pool(delayed(_render_chunk)(*task) for task in tasks):
        if progress:
            progress(n)


def synthetic_status(root: str | Path, frames: int, seed: int, calib: StereoCalibration) -> str:
    """``"current"``, ``"missing"`` or why the render under ``root`` does not match."""
    drive = Path(root) / DATE / DRIVE
    marker = drive / MARKER
    if not marker.is_file():
        return "missing"
    try:
        found = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return "unreadable marker"
    want = _spec(frames, seed, calib)
    for key in want:
        if found.get(key) != want[key]:
            return f"different {key}"
    if not (Path(root) / DATE / "calib_cam_to_cam.txt").is_file():
        return "no calibration file"
    for folder in (f"{kind}_{cam}" for kind in ("image", "depth") for cam in CAMERAS):
        n = sum(1 for _ in (drive / folder / "data").glob("*.png"))
        if n != frames:
            return f"{folder} holds {n} of {frames} frames"
    return "current"


def ensure_synthetic(
    root: str | Path,
    frames: int = 100,
    seed: int = 0,
    calibration: StereoCalibration | None = None,
    image_size: tuple[int, int] | None = None,
    workers: int = 1,
    progress: Progress | None = None,
) -> SyntheticSequence:
    """The synthetic sequence under ``root``: reused when it matches, else rendered (atomic)."""
    from calq_datagen.formats import load_calibration

    calib = _resolve_calibration(calibration, image_size)
    if synthetic_status(root, frames, seed, calib) == "current":
        calib_path = Path(root) / DATE / "calib_cam_to_cam.txt"
        rendered = load_calibration(calib_path, format="kitti", cameras=CAMERAS)
        return SyntheticSequence(Path(root), frames, seed, rendered, 0.0)
    return render_sequence(root, frames, seed, calib, None, workers, progress)
