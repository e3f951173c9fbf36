"""The synthetic street renderer (pure): the embedded default rig, true poses, and the
per-pixel ray caster that renders a stereo pair through a distorted calibration.

See :mod:`calq_datagen.synthetic.sequence` for the scene, the rig and the on-disk layout;
:mod:`.street` builds the world, :mod:`.shading` and :mod:`.environment` its textures (from the
primitives of :mod:`.texture`), :mod:`.raycast` the rays.
"""

from __future__ import annotations

import copy

import cv2
import numpy as np

import calq_datagen.synthetic.environment as env
import calq_datagen.synthetic.shading as sh
import calq_datagen.synthetic.street as st
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.synthetic.raycast import CORNER_BITS, CameraRays, Hits, camera_rays, trace
from calq_datagen.synthetic.texture import hash2

RENDERER_VERSION = 2  # 2: the sequence also holds each frame's inverse depth
FRAME_RATE_HZ = 10.0
MAX_DISTANCE_M = 220.0
BLUR_SIGMA_PX = 0.35
NOISE_DN = 1.0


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


def first_unseen_frame(seed: int, last: int, rate_hz: float = FRAME_RATE_HZ) -> int:
    """The first frame after ``last`` that shows nothing frames ``0..last`` could see.

    The drive goes on past any rendered sequence (the street is endless and the trajectory is
    defined for every time). A camera sees at most :data:`MAX_DISTANCE_M` ahead and, looking
    forward along ``+X``, nothing behind itself, so the first frame whose left camera lies that
    far past frame ``last``'s (about 28 s of drive, 280 frames at 8 m/s) sees only street that
    no earlier frame saw.
    """
    traj = st.make_trajectory(seed)
    x_last = float(traj.pose(last / rate_hz)[0, 3])
    i = int(last) + 1
    while float(traj.pose(i / rate_hz)[0, 3]) < x_last + MAX_DISTANCE_M:
        i += 1
    return i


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
        self._light = env.face_light(self.street.sun_dir_w)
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

    def scene_corners(self, index: int) -> np.ndarray:
        """(N, 3) world corners of the boxes near frame ``index`` (exact scene points, m)."""
        x = self.camera_pose(index)[0, 3]
        prims = st.prims_near(self.street, x - 10.0, x + MAX_DISTANCE_M)
        lo, hi = prims.bmin[1:], prims.bmax[1:]
        return np.where(CORNER_BITS[None], hi[:, None], lo[:, None]).reshape(-1, 3)

    # images --------------------------------------------------------------------------------

    def render(self, index: int, camera: str = "left") -> np.ndarray:
        """The raw (distorted) image of ``camera`` at frame ``index``: (H, W, 3) RGB uint8."""
        return self.render_with_depth(index, camera)[0]

    def render_with_depth(self, index: int, camera: str = "left") -> tuple[np.ndarray, np.ndarray]:
        """The raw image of ``camera`` at frame ``index`` and its inverse depth, from one trace:
        ``(image (H, W, 3) RGB uint8, 1/Z (H, W) float32)`` (see :meth:`inverse_depth`)."""
        hits, prims, rays = self._trace(index, camera)
        rgb = self._shade(hits, prims, rays)
        img = rays.to_image(rgb.reshape(rays.n_tiles, rays.tile**2, 3))
        img = cv2.GaussianBlur(np.ascontiguousarray(img), (0, 0), BLUR_SIGMA_PX)
        noise = self._sensor_noise(index, 0 if camera == "left" else 1)
        image = np.clip(img * 255.0 + noise + 0.5, 0, 255).astype(np.uint8)
        return image, self._inverse_depth(hits, rays)

    def _trace(self, index: int, camera: str) -> tuple[Hits, st.Prims, CameraRays]:
        M = self.camera_pose(index, camera)
        R, C = M[:3, :3], M[:3, 3]
        rays = self.rays[camera]
        prims = st.prims_near(self.street, C[0] - 30.0, C[0] + MAX_DISTANCE_M)
        return trace(rays, R, C, prims, MAX_DISTANCE_M), prims, rays

    def render_pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Left and right raw images of frame ``index``, each (H, W, 3) RGB uint8."""
        return self.render(index, "left"), self.render(index, "right")

    def drifted(self, d: np.ndarray) -> StereoRenderer:
        """A renderer of the same street through the rig whose right camera drifted by ``d``.

        ``d`` (6,) follows method section 3 (:func:`~calq_datagen.geometry.disturbance.
        apply_disturbance`): the true extrinsics become ``dR @ R``, ``T + t``; the intrinsics,
        the scene and the sensor noise stay, so the pixel rays are shared (no set-up cost).
        """
        out = copy.copy(self)
        out.calibration = apply_disturbance(self.calibration, d)
        out._T_left_right = np.linalg.inv(out.calibration.T_right_left_4x4)
        return out

    def inverse_depth(self, index: int, camera: str = "left") -> np.ndarray:
        """(H, W) float32 ``1 / Z`` of ``camera``'s raw pixels at frame ``index``, 1/metres.

        ``Z`` is the depth along the camera's optical axis of the surface each raw (distorted)
        pixel's ray hits; 0 for the sky and for pixels without a ray.
        """
        hits, _, rays = self._trace(index, camera)
        return self._inverse_depth(hits, rays)

    @staticmethod
    def _inverse_depth(hits: Hits, rays: CameraRays) -> np.ndarray:
        z = hits.t * rays.dirs[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(np.isfinite(z) & (z > 0), 1.0 / z, 0.0).astype(np.float32)
        return np.asarray(rays.to_image(inv))

    def _sensor_noise(self, index: int, cam: int) -> np.ndarray:
        """(H, W, 3) float32 uniform noise in [-NOISE_DN, NOISE_DN], fixed per frame and camera."""
        key = np.uint32((self.seed * 0x9E3779B1 + index * 2 + cam) & 0xFFFFFFFF)
        h = hash2(self._pixel_ids, np.uint32(cam + 1), key)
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
            out[sky] = env.sky(d[:, sky], ang[sky], np.uint32(self.seed & 0xFFFFFFFF))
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
            albedo = env.ground(x, y, fpx, fpy, anchor, prims.params[0], prims.seed[0])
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
        haze = np.where(pid >= 0, env.fog(np.where(pid >= 0, t, F32(0)), MAX_DISTANCE_M), F32(0))
        out += (env.HAZE[None] - out) * haze[:, None]
        return out
