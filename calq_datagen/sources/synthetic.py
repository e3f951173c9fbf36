"""The embedded synthetic stereo sequence: a procedural street seen by a known, distorted rig.

A new user has no KITTI or EuRoC data, so calq renders its own: an endless textured street
(road with markings, pavements and kerbs, building facades with windows, shops, signs and doors,
parked cars, trees, lamps, traffic signs, sky with clouds; see :mod:`._street` and
:mod:`._shading`) driven through at 10 Hz on a smooth path with gentle turns. One static world
per seed, so stereo odometry can track hundreds of frames.

Every raw pixel is rendered by casting the ray of its *distorted* pixel coordinate (undistorted
once per camera, :mod:`._raycast`) into the scene, so the images carry the calibration's true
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
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np

from calq_datagen.calibration import StereoCalibration
from calq_datagen.errors import SourceError
from calq_datagen.images import write_image
from calq_datagen.sources import _shading as sh
from calq_datagen.sources import _street as st
from calq_datagen.sources._raycast import CORNER_BITS, CameraRays, camera_rays, trace

RENDERER_VERSION = 1
FRAME_RATE_HZ = 10.0
MAX_DISTANCE_M = 220.0
BLUR_SIGMA_PX = 0.35
NOISE_DN = 1.0
DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0001_extract"
CAMERAS = ("02", "03")
MARKER = "synthetic.json"
POSES = "poses.txt"
_START = datetime(2011, 9, 26, 12, 0, 0)


# -- the embedded default rig: KITTI 2011_09_26, colour cameras 02 (left) and 03 (right) ------

# The camera 02 / 03 lines of KITTI's 2011_09_26 calib_cam_to_cam.txt (calib_time 09-Jan-2012).
_KITTI_0926 = """
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0 0 1
D_02: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02
R_02: 9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03
      4.570332e-03 3.389843e-03 9.999838e-01
T_02: 5.956621e-02 2.900141e-04 2.577209e-03
K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 0 0 1
D_03: -3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02
R_03: 9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03
      2.427880e-02 2.223358e-03 9.997028e-01
T_03: -4.731050e-01 5.551470e-03 -5.250882e-03
"""


def _embedded_values() -> dict[str, np.ndarray]:
    values: dict[str, list[float]] = {}
    key = ""
    for line in _KITTI_0926.strip().splitlines():
        head, sep, rest = line.partition(":")
        if sep:
            key = head.strip()
            values[key] = []
        else:
            rest = line
        values[key].extend(float(v) for v in rest.split())
    return {k: np.asarray(v) for k, v in values.items()}


def default_calibration() -> StereoCalibration:
    """The KITTI 2011_09_26 raw calibration of cameras 02 / 03 (1392 x 512, radtan).

    The values of ``calib_cam_to_cam.txt`` (09-Jan-2012), combined as in method section 2:
    ``R = R_03 @ R_02.T`` and ``T = T_03 - R @ T_02`` (the file's rotations are orthonormalised
    by :class:`StereoCalibration`).
    """
    c = _embedded_values()
    R_02 = np.reshape(c["R_02"], (3, 3))
    R_03 = np.reshape(c["R_03"], (3, 3))
    R = R_03 @ R_02.T
    T = np.asarray(c["T_03"]) - R @ np.asarray(c["T_02"])
    return StereoCalibration(
        K_left=np.reshape(c["K_02"], (3, 3)),
        D_left=np.asarray(c["D_02"]),
        K_right=np.reshape(c["K_03"], (3, 3)),
        D_right=np.asarray(c["D_03"]),
        R_right_left=R,
        T_right_left=T,
        image_size=(int(c["S_02"][0]), int(c["S_02"][1])),
        distortion_model="radtan",
        source="embedded KITTI 2011_09_26 calib_cam_to_cam.txt, cameras 02/03 (raw)",
    )


def scale_calibration(calib: StereoCalibration, image_size: tuple[int, int]) -> StereoCalibration:
    """The same rig imaged at ``image_size`` ``(width, height)``: intrinsics scaled, the rest kept.

    Pixel centres map onto pixel centres: ``c' = (c + 0.5) s - 0.5``, ``f' = f s``.
    """
    w, h = (int(v) for v in image_size)
    if (w, h) == calib.image_size:
        return calib
    sx, sy = w / calib.width, h / calib.height

    def scaled(K: np.ndarray) -> np.ndarray:
        K2 = np.array(K, dtype=np.float64)
        K2[0, 0] *= sx
        K2[0, 1] *= sx
        K2[1, 1] *= sy
        K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return K2

    return StereoCalibration(
        K_left=scaled(calib.K_left),
        D_left=calib.D_left,
        K_right=scaled(calib.K_right),
        D_right=calib.D_right,
        R_right_left=calib.R_right_left,
        T_right_left=calib.T_right_left,
        image_size=(w, h),
        distortion_model=calib.distortion_model,
        source=f"{calib.source} scaled to {w}x{h}",
    )


# -- rendering (pure) -------------------------------------------------------------------------


def left_poses(seed: int, frames: int, rate_hz: float = FRAME_RATE_HZ) -> np.ndarray:
    """(frames, 4, 4) true left camera poses (camera -> frame-0 left camera), metres.

    These are what ``poses.txt`` holds (KITTI odometry convention).
    """
    traj = st.make_trajectory(seed)
    M = [traj.pose(i / rate_hz) for i in range(frames)]
    M0_inv = np.linalg.inv(M[0])
    return np.stack([M0_inv @ Mi for Mi in M])


class StereoRenderer:
    """Renders frames of seed ``seed``'s street through the rig ``calib``.

    Construction precomputes the undistorted ray of every raw pixel of both cameras (1-2 s at
    1392 x 512); :meth:`render_pair` then costs about 0.65 s of one core per 1392 x 512 pair.
    """

    def __init__(self, calib: StereoCalibration, seed: int = 0, rate_hz: float = FRAME_RATE_HZ):
        self.calibration = calib
        self.seed = int(seed)
        self.rate_hz = float(rate_hz)
        self.street = st.make_street(self.seed)
        self.trajectory = st.make_trajectory(self.seed)
        model = calib.distortion_model
        self.rays = {
            "left": camera_rays(calib.K_left, calib.D_left, model, calib.image_size),
            "right": camera_rays(calib.K_right, calib.D_right, model, calib.image_size),
        }
        self._light = sh.face_light(self.street.sun_dir_w)
        self._pixel_ids = np.arange(calib.width * calib.height, dtype=np.uint32).reshape(
            calib.height, calib.width
        )
        T_left_right = np.linalg.inv(calib.T_right_left_4x4)
        self._T_left_right = T_left_right

    # poses ---------------------------------------------------------------------------------

    def timestamp_s(self, index: int) -> float:
        """Seconds since frame 0."""
        return index / self.rate_hz

    def camera_pose(self, index: int, camera: str = "left") -> np.ndarray:
        """(4, 4) camera-to-world transform of ``camera`` ("left", "right") at frame ``index``."""
        M = self.trajectory.pose(self.timestamp_s(index))
        if camera == "right":
            return M @ self._T_left_right
        if camera != "left":
            raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
        return M

    def relative_poses(self, frames: int) -> np.ndarray:
        """(frames, 4, 4) left camera poses in the frame-0 left camera's coordinates."""
        return left_poses(self.seed, frames, self.rate_hz)

    def scene_corners(self, index: int) -> np.ndarray:
        """(N, 3) world corners of the boxes near frame ``index`` (exact scene points, m)."""
        x = self.camera_pose(index)[0, 3]
        prims = st.prims_near(self.street, x - 10.0, x + MAX_DISTANCE_M)
        lo, hi = prims.bmin[1:], prims.bmax[1:]
        return np.where(CORNER_BITS[None], hi[:, None], lo[:, None]).reshape(-1, 3)

    # images --------------------------------------------------------------------------------

    def render(self, index: int, camera: str = "left") -> np.ndarray:
        """The raw (distorted) image of ``camera`` at frame ``index``: (H, W, 3) RGB uint8."""
        M = self.camera_pose(index, camera)
        R, C = M[:3, :3], M[:3, 3]
        rays = self.rays[camera]
        prims = st.prims_near(self.street, C[0] - 30.0, C[0] + MAX_DISTANCE_M)
        hits = trace(rays, R, C, prims, MAX_DISTANCE_M)
        rgb = self._shade(hits, prims, rays)
        img = rays.to_image(rgb.reshape(rays.n_tiles, rays.tile**2, 3))
        img = cv2.GaussianBlur(np.ascontiguousarray(img), (0, 0), BLUR_SIGMA_PX)
        noise = self._sensor_noise(index, 0 if camera == "left" else 1)
        return np.clip(img * 255.0 + noise + 0.5, 0, 255).astype(np.uint8)

    def render_pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Left and right raw images of frame ``index``, each (H, W, 3) RGB uint8."""
        return self.render(index, "left"), self.render(index, "right")

    def _sensor_noise(self, index: int, cam: int) -> np.ndarray:
        """(H, W, 3) float32 uniform noise in [-NOISE_DN, NOISE_DN], fixed per frame and camera."""
        key = np.uint32((self.seed * 0x9E3779B1 + index * 2 + cam) & 0xFFFFFFFF)
        h = sh.hash2(self._pixel_ids, np.uint32(cam + 1), key)
        b = np.stack([(h >> np.uint32(s)) & np.uint32(255) for s in (0, 8, 16)], axis=-1)
        return (b.astype(np.float32) * np.float32(2.0 / 255.0) - 1.0) * np.float32(NOISE_DN)

    def _shade(self, hits, prims: st.Prims, rays: CameraRays) -> np.ndarray:
        """(N, 3) float32 colour of every ray (tile-major order)."""
        F32 = np.float32
        t = hits.t.reshape(-1)
        pid = hits.pid.reshape(-1)
        face = hits.face.reshape(-1)
        d = hits.dirs_w.reshape(3, -1)
        ang = rays.pixel_angle.reshape(-1)
        valid = rays.valid.reshape(-1)
        C = hits.origin_w
        out = np.zeros((t.size, 3), F32)
        kind = np.where(pid >= 0, prims.kind[np.maximum(pid, 0)], -1)
        sky = np.flatnonzero(valid & (pid < 0))
        if sky.size:
            out[sky] = sh.sky(d[:, sky], ang[sky], np.uint32(self.seed & 0xFFFFFFFF))
        g = np.flatnonzero(kind == st.GROUND)
        if g.size:
            anchor = int(np.floor(C[0] / 64.0))
            tg, dg = t[g], d[:, g]
            x = F32(C[0] - anchor * 64.0) + tg * dg[0]
            y = F32(C[1]) + tg * dg[1]
            dz = np.maximum(np.abs(dg[2]), F32(0.02))
            base = tg * ang[g]
            fpx = base * np.sqrt(1 + (dg[0] / dz) ** 2)
            fpy = base * np.sqrt(1 + (dg[1] / dz) ** 2)
            albedo = sh.ground(x, y, fpx, fpy, anchor, prims.params[0], prims.seed[0])
            out[g] = albedo * self._light[st.FACE_POS_Z]
        rel = (C[None] - prims.bmin).astype(F32)  # camera relative to each box's min corner
        box = np.flatnonzero(kind > st.GROUND)
        p_box = pid[box]
        street = prims.street_face[p_box] == face[box]
        group = kind[box].astype(np.int16)
        group[(group == st.BUILDING) & street] = sh.FACADE
        order = np.argsort(group, kind="stable")
        keys = np.array(list(sh.MATERIALS), np.int16)
        starts = np.searchsorted(group[order], keys)
        stops = np.searchsorted(group[order], keys + 1)
        for k, a, b in zip(keys, starts, stops, strict=True):
            if a == b:
                continue
            sel = order[a:b]
            idx = box[sel]
            p, f, tt, dd = p_box[sel], face[idx], t[idx], d[:, idx]
            local = [rel[p, a] + tt * dd[a] for a in range(3)]
            axis = f // 2
            u = np.where(axis == 0, local[1], local[0])
            v = np.where(axis == 2, local[1], local[2])
            dn = np.maximum(np.abs(np.choose(axis, dd)), F32(0.02))
            du = np.where(axis == 0, dd[1], dd[0])
            dv = np.where(axis == 2, dd[1], dd[2])
            base = tt * ang[idx]
            surf = sh.Surface(
                u=u,
                v=v,
                fpu=base * np.sqrt(1 + (du / dn) ** 2),
                fpv=base * np.sqrt(1 + (dv / dn) ** 2),
                face=f,
                street=street[sel],
                z=F32(C[2]) + tt * dd[2],
                prim=p,
                table=prims,
            )
            out[idx] = sh.MATERIALS[int(k)](surf) * self._light[f][:, None]
        haze = np.where(pid >= 0, sh.fog(np.where(pid >= 0, t, F32(0)), MAX_DISTANCE_M), F32(0))
        out += (sh.HAZE[None] - out) * haze[:, None]
        return out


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

    @property
    def poses_path(self) -> Path:
        return self.drive_dir / POSES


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
        left, right = renderer.render_pair(i)
        write_image(base / "image_02" / "data" / f"{i:010d}.png", left)
        write_image(base / "image_03" / "data" / f"{i:010d}.png", right)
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
    progress: Callable[[int], None] | None = None,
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
    progress: Callable[[int], None] | None,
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

    pool = Parallel(n_jobs=workers, backend="loky", return_as="generator_unordered")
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
    for cam in CAMERAS:
        n = sum(1 for _ in (drive / f"image_{cam}" / "data").glob("*.png"))
        if n != frames:
            return f"image_{cam} holds {n} of {frames} frames"
    return "current"


def ensure_synthetic(
    root: str | Path,
    frames: int = 100,
    seed: int = 0,
    calibration: StereoCalibration | None = None,
    image_size: tuple[int, int] | None = None,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> SyntheticSequence:
    """The synthetic sequence under ``root``: reused when it matches, else rendered (atomic)."""
    from calq_datagen.formats import load_calibration

    calib = _resolve_calibration(calibration, image_size)
    if synthetic_status(root, frames, seed, calib) == "current":
        calib_path = Path(root) / DATE / "calib_cam_to_cam.txt"
        rendered = load_calibration(calib_path, format="kitti", cameras=CAMERAS)
        return SyntheticSequence(Path(root), frames, seed, rendered, 0.0)
    return render_sequence(root, frames, seed, calib, None, workers, progress)


def synthetic_source(
    root: str | Path,
    frames: int = 100,
    seed: int = 0,
    image_size: tuple[int, int] | None = None,
    calibration: str | Path | StereoCalibration | None = None,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
):
    """The KITTI source over the synthetic sequence in ``root``, rendered first if needed.

    ``calibration`` may be a calibration file (any supported format) or a StereoCalibration.
    """
    from calq_datagen.formats import load_calibration
    from calq_datagen.sources.kitti import KittiSource

    calib = calibration
    if calib is not None and not isinstance(calib, StereoCalibration):
        calib = load_calibration(calib)
    ensure_synthetic(root, frames, seed, calib, image_size, workers, progress)
    return KittiSource(root, drives=[DRIVE], cameras=CAMERAS)
