"""The procedural street of the synthetic sequence: one static world per seed, and the rig's path.

World frame ``W`` (metres): ``X`` along the street (the direction of travel), ``Y`` to the left,
``Z`` up, the road surface at ``Z = 0`` and the street's centre line at ``Y = 0``. The world is
endless along ``X``: it is cut into blocks of :data:`BLOCK_LENGTH_M`, and block ``k`` (covering
``[k B, (k + 1) B)``) is generated from ``(seed, k)`` alone, so a longer sequence sees the same
street as a shorter one with the same seed.

Everything but the ground plane is an axis-aligned box (:class:`Prims`): pavements with kerbs,
buildings (the face towards the street carries the facade), parked cars (body and cabin), trees
(trunk and canopy), street lamps and traffic signs. Pure computation, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

BLOCK_LENGTH_M = 50.0
N_PARAMS = 10

# Primitive kinds (index 0 of every frame's table is the ground plane).
GROUND, PAVEMENT, BUILDING, CAR_BODY, CAR_CABIN, POLE, TRUNK, CANOPY, SIGN = range(9)

# Face codes: the outward normal of the face a ray enters: 2 * axis + (1 if positive).
FACE_NEG_X, FACE_POS_X, FACE_NEG_Y, FACE_POS_Y, FACE_NEG_Z, FACE_POS_Z = range(6)
NO_FACE = -1

# Camera axes (x right, y down, z forward) expressed in the world frame at zero heading.
R_WORLD_CAM0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_WALL_COLOURS = np.array(
    [
        [0.80, 0.74, 0.62],  # sand
        [0.86, 0.82, 0.72],  # cream
        [0.72, 0.52, 0.34],  # ochre
        [0.66, 0.66, 0.64],  # concrete
        [0.62, 0.33, 0.25],  # brick red
        [0.58, 0.64, 0.70],  # grey blue
        [0.82, 0.62, 0.55],  # salmon
        [0.90, 0.88, 0.84],  # off white
        [0.48, 0.44, 0.40],  # dark stone
        [0.70, 0.74, 0.58],  # pale green
    ]
)
_CAR_COLOURS = np.array(
    [
        [0.75, 0.08, 0.07],
        [0.10, 0.22, 0.55],
        [0.86, 0.86, 0.84],
        [0.06, 0.06, 0.07],
        [0.55, 0.56, 0.58],
        [0.12, 0.35, 0.18],
        [0.80, 0.62, 0.10],
        [0.30, 0.30, 0.33],
        [0.45, 0.10, 0.30],
    ]
)
_SIGN_COLOURS = np.array([[0.80, 0.10, 0.10], [0.08, 0.25, 0.70], [0.95, 0.75, 0.05]])


@dataclass(frozen=True)
class Street:
    """Cross-section and light of one seed's street (metres, unit vectors in ``W``)."""

    seed: int
    road_half_width_m: float
    pavement_width_m: float
    curb_height_m: float
    sun_dir_w: tuple[float, float, float]  # unit vector towards the sun
    dash_phase_m: float


@dataclass(frozen=True)
class Prims:
    """A table of axis-aligned boxes in the world frame (row ``i`` is primitive ``i``).

    Attributes:
        bmin, bmax: (P, 3) float64 box corners, metres in ``W``.
        kind: (P,) int8, one of the kind constants.
        colour: (P, 3) float32 base albedo in [0, 1].
        seed: (P,) uint32 texture seed.
        params: (P, N_PARAMS) float32 kind-specific texture parameters (see ``_building``).
        street_face: (P,) int8 face code of the face looking at the street, or ``NO_FACE``.
    """

    bmin: np.ndarray
    bmax: np.ndarray
    kind: np.ndarray
    colour: np.ndarray
    seed: np.ndarray
    params: np.ndarray
    street_face: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @cached_property
    def size_f32(self) -> np.ndarray:
        """(P, 3) float32 box extents, metres."""
        return (self.bmax - self.bmin).astype(np.float32)

    @staticmethod
    def concat(parts: list[Prims]) -> Prims:
        return Prims(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PRIM_FIELDS))

    def take(self, idx: np.ndarray) -> Prims:
        return Prims(*(getattr(self, f)[idx] for f in _PRIM_FIELDS))


_PRIM_FIELDS = ("bmin", "bmax", "kind", "colour", "seed", "params", "street_face")


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *(int(k) for k in keys)]))


def make_street(seed: int) -> Street:
    """The cross-section and sun of ``seed``'s street."""
    rng = _rng(seed, 1)
    elevation = rng.uniform(np.radians(30), np.radians(55))
    azimuth = rng.uniform(0, 2 * np.pi)
    sun = (
        float(np.cos(elevation) * np.cos(azimuth)),
        float(np.cos(elevation) * np.sin(azimuth)),
        float(np.sin(elevation)),
    )
    return Street(
        seed=int(seed),
        road_half_width_m=float(rng.uniform(6.0, 7.0)),
        pavement_width_m=float(rng.uniform(2.6, 3.8)),
        curb_height_m=float(rng.uniform(0.12, 0.16)),
        sun_dir_w=sun,
        dash_phase_m=float(rng.uniform(0, 9)),
    )


# -- the rig's path ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """A smooth drive along the street: speed and lateral sway are sums of sines.

    ``x(t)`` integrates ``v0 (1 + sum a_k sin(2 pi t / P_k + phi_k))``; the lateral position is
    ``y(x) = lane + sum b_j sin(2 pi x / L_j + psi_j)`` and the heading follows the path's
    tangent (gentle turns: headings within about +-4 degrees of the street, swaying over
    30-180 m); height, pitch and roll wobble slightly.
    """

    speed_mps: float
    speed_amp: tuple[float, ...]
    speed_period_s: tuple[float, ...]
    speed_phase: tuple[float, ...]
    lane_y_m: float
    sway_amp_m: tuple[float, ...]
    sway_wavelength_m: tuple[float, ...]
    sway_phase: tuple[float, ...]
    height_m: float
    wobble_amp: tuple[float, float, float]  # height (m), pitch (rad), roll (rad)
    wobble_period_s: tuple[float, float, float]
    wobble_phase: tuple[float, float, float]

    def state(self, t_s: np.ndarray | float) -> dict[str, np.ndarray]:
        """Position (m) and yaw/pitch/roll (rad) of the left camera at times ``t_s`` (s)."""
        t = np.asarray(t_s, dtype=np.float64)
        v0 = self.speed_mps
        x = v0 * t
        for a, p, ph in zip(self.speed_amp, self.speed_period_s, self.speed_phase, strict=True):
            w = 2 * np.pi / p
            x = x + v0 * a / w * (np.cos(ph) - np.cos(w * t + ph))
        y = np.full_like(x, self.lane_y_m)
        dy = np.zeros_like(x)
        for b, lam, ph in zip(
            self.sway_amp_m, self.sway_wavelength_m, self.sway_phase, strict=True
        ):
            k = 2 * np.pi / lam
            y = y + b * np.sin(k * x + ph)
            dy = dy + b * k * np.cos(k * x + ph)
        wob = [
            a * np.sin(2 * np.pi * t / p + ph)
            for a, p, ph in zip(
                self.wobble_amp, self.wobble_period_s, self.wobble_phase, strict=True
            )
        ]
        return {
            "x": x,
            "y": y,
            "z": self.height_m + wob[0],
            "yaw": np.arctan(dy),
            "pitch": wob[1],
            "roll": wob[2],
        }

    def pose(self, t_s: float) -> np.ndarray:
        """(4, 4) float64 camera-to-world transform of the left camera at time ``t_s``."""
        s = self.state(t_s)
        cy, sy = np.cos(s["yaw"]), np.sin(s["yaw"])
        cp, sp = np.cos(s["pitch"]), np.sin(s["pitch"])
        cr, sr = np.cos(s["roll"]), np.sin(s["roll"])
        Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        Ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])  # nose up for pitch > 0
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        M = np.eye(4)
        M[:3, :3] = Rz @ Ry @ Rx @ R_WORLD_CAM0
        M[:3, 3] = [float(s["x"]), float(s["y"]), float(s["z"])]
        return M


def make_trajectory(seed: int) -> Trajectory:
    """The drive of ``seed``: about 7-9 m/s in the right-hand lane, gentle sway."""
    rng = _rng(seed, 2)
    return Trajectory(
        speed_mps=float(rng.uniform(7.0, 9.0)),
        speed_amp=(float(rng.uniform(0.05, 0.12)), float(rng.uniform(0.02, 0.05))),
        speed_period_s=(float(rng.uniform(14, 22)), float(rng.uniform(5, 8))),
        speed_phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 2)),
        lane_y_m=-1.8,
        sway_amp_m=(
            float(rng.uniform(0.4, 0.6)),
            float(rng.uniform(0.15, 0.28)),
            float(rng.uniform(0.04, 0.1)),
        ),
        sway_wavelength_m=(
            float(rng.uniform(120, 180)),
            float(rng.uniform(50, 75)),
            float(rng.uniform(28, 40)),
        ),
        sway_phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3)),
        height_m=1.65,
        wobble_amp=(0.012, 0.005, 0.003),
        wobble_period_s=(
            float(rng.uniform(1.7, 2.5)),
            float(rng.uniform(2.1, 3.3)),
            float(rng.uniform(2.9, 4.1)),
        ),
        wobble_phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 3)),  # type: ignore[arg-type]
    )


# -- the world, block by block ------------------------------------------------------------------


class _Rows:
    """Accumulates boxes of one block before they become a :class:`Prims` table."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []

    def add(self, kind, lo, hi, colour, params=(), street_face=NO_FACE) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        p = np.zeros(N_PARAMS, np.float32)
        p[: len(params)] = params
        seed = int(self.rng.integers(0, 2**32, dtype=np.uint64))
        self.rows.append(
            (np.minimum(lo, hi), np.maximum(lo, hi), kind, colour, seed, p, street_face)
        )

    def prims(self) -> Prims:
        if not self.rows:
            return _empty_prims()
        cols = list(zip(*self.rows, strict=True))
        return Prims(
            bmin=np.array(cols[0], np.float64),
            bmax=np.array(cols[1], np.float64),
            kind=np.array(cols[2], np.int8),
            colour=np.array(cols[3], np.float32).reshape(-1, 3),
            seed=np.array(cols[4], np.uint64).astype(np.uint32),
            params=np.array(cols[5], np.float32),
            street_face=np.array(cols[6], np.int8),
        )


def _empty_prims() -> Prims:
    return Prims(
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros(0, np.int8),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.uint32),
        np.zeros((0, N_PARAMS), np.float32),
        np.zeros(0, np.int8),
    )


def _jitter(rng: np.random.Generator, colour: np.ndarray, amount: float) -> np.ndarray:
    return np.clip(colour * rng.uniform(1 - amount, 1 + amount, 3), 0.02, 0.97)


def _building(
    out: _Rows, x0: float, x1: float, y_front: float, side: int, depth: float, back: bool
) -> None:
    """One building box; its street face carries the facade (params documented inline)."""
    rng = out.rng
    floor_h = rng.uniform(2.9, 3.5)
    ground_h = rng.uniform(3.4, 4.4)
    floors = int(rng.integers(4, 9)) if back else int(rng.integers(2, 7))
    height = ground_h + floors * floor_h + rng.uniform(0.3, 1.2)
    width = x1 - x0
    col_w = rng.uniform(2.4, 3.6)
    n_cols = max(1, int((width - 1.2) // col_w))
    u0 = (width - n_cols * col_w) / 2
    params = (
        floor_h,  # 0: upper floor height, m
        ground_h,  # 1: ground floor height, m
        col_w,  # 2: window column spacing, m
        rng.uniform(0.42, 0.68) * col_w,  # 3: window width, m
        rng.uniform(0.42, 0.58) * floor_h,  # 4: window height, m
        rng.uniform(0.75, 1.0),  # 5: sill height above the floor, m
        u0,  # 6: offset of the first column from the box's x-min, m
        n_cols,  # 7: number of window columns
        float(rng.random() < 0.3) + 2 * float(rng.random() < 0.5),  # 8: bits brick, mullion
        float(rng.random() < (0.3 if back else 0.75)),  # 9: shop ground floor
    )
    colour = _jitter(rng, _WALL_COLOURS[rng.integers(len(_WALL_COLOURS))], 0.12)
    lo = (x0, y_front, 0.0)
    hi = (x1, y_front + side * depth, height)
    out.add(BUILDING, lo, hi, colour, params, FACE_NEG_Y if side > 0 else FACE_POS_Y)


def _car(out: _Rows, x0: float, length: float, y_out: float, side: int) -> None:
    rng = out.rng
    width = rng.uniform(1.65, 1.9)
    body_h = rng.uniform(0.85, 1.0)
    van = rng.random() < 0.12
    cabin_h = rng.uniform(0.9, 1.1) if van else rng.uniform(0.45, 0.58)
    front = 1.0 if side < 0 else -1.0  # parked with the traffic on its side of the street
    f_in, b_in = (
        (rng.uniform(0.2, 0.3), rng.uniform(0.02, 0.05))
        if van
        else (
            rng.uniform(0.26, 0.34),
            rng.uniform(0.16, 0.24),
        )
    )
    colour = _jitter(rng, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], 0.08)
    y_in = y_out - side * width
    x1 = x0 + length
    params = (front, length, width, body_h)
    out.add(CAR_BODY, (x0, y_out, 0.0), (x1, y_in, body_h), colour, params)
    # the cabin sits back from the front (bonnet) and a little from the rear
    cf, cb = (f_in * length, b_in * length) if front > 0 else (b_in * length, f_in * length)
    lo = (x0 + cb, y_out - side * 0.08, body_h)
    hi = (x1 - cf, y_in + side * 0.08, body_h + cabin_h)
    out.add(CAR_CABIN, lo, hi, colour, (front, hi[0] - lo[0], width - 0.16, cabin_h))


def _furniture(out: _Rows, x: float, y: float, side: int) -> None:
    rng = out.rng
    pick = rng.random()
    grey = _jitter(rng, np.array([0.42, 0.43, 0.45]), 0.1)
    if pick < 0.45:  # tree
        h_t = rng.uniform(2.4, 3.2)
        trunk = _jitter(rng, np.array([0.36, 0.27, 0.18]), 0.15)
        out.add(TRUNK, (x - 0.15, y - 0.15, 0.0), (x + 0.15, y + 0.15, h_t + 0.2), trunk)
        sx, sy, sz = rng.uniform(2.4, 3.6), rng.uniform(2.4, 3.4), rng.uniform(2.2, 3.4)
        leaf = _jitter(rng, np.array([0.22, 0.40, 0.14]), 0.2)
        out.add(CANOPY, (x - sx / 2, y - sy / 2, h_t), (x + sx / 2, y + sy / 2, h_t + sz), leaf)
    elif pick < 0.8:  # street lamp with an arm over the road
        h = rng.uniform(5.5, 7.0)
        out.add(POLE, (x - 0.08, y - 0.08, 0.0), (x + 0.08, y + 0.08, h), grey)
        arm = rng.uniform(1.2, 1.8)
        out.add(POLE, (x - 0.05, y, h - 0.12), (x + 0.05, y - side * arm, h), grey)
        ya = y - side * arm
        out.add(POLE, (x - 0.22, ya - 0.12, h - 0.3), (x + 0.22, ya + 0.12, h - 0.1), grey)
    else:  # traffic sign facing the oncoming traffic of its side
        out.add(POLE, (x - 0.035, y - 0.035, 0.0), (x + 0.035, y + 0.035, 2.1), grey)
        plate = _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))]
        facing = -1.0 if side < 0 else 1.0
        z0 = rng.uniform(1.9, 2.2)
        size = rng.uniform(0.55, 0.75)
        out.add(
            SIGN,
            (x + 0.04, y - size / 2, z0),
            (x + 0.07, y + size / 2, z0 + size),
            plate,
            (facing,),
            FACE_NEG_X if facing < 0 else FACE_POS_X,
        )


def _side(out: _Rows, street: Street, segments: list[tuple[float, float]], side: int) -> None:
    """Pavement, buildings, back row, parked cars and street furniture of one side."""
    rng = out.rng
    w_r, w_p, curb = street.road_half_width_m, street.pavement_width_m, street.curb_height_m
    for a, b in segments:
        out.add(
            PAVEMENT,
            (a, side * w_r, 0.0),
            (b, side * (w_r + w_p + 4.0), curb),
            _jitter(rng, np.array([0.60, 0.58, 0.55]), 0.08),
        )
        # front row of buildings, with setbacks and narrow alleys
        x = a
        while b - x > 2.0:
            width = rng.uniform(7.0, 20.0)
            if b - (x + width) < 7.0:
                width = b - x
            setback = 0.0 if rng.random() < 0.65 else rng.uniform(0.5, 3.0)
            y_front = side * (w_r + w_p + setback)
            _building(out, x, x + width, y_front, side, rng.uniform(10, 18), back=False)
            x += width
            if rng.random() < 0.12:
                x += rng.uniform(1.5, 3.0)
        # back row: taller, further from the street, seen above and between the front row
        x = a
        while b - x > 2.0:
            width = min(b - x, rng.uniform(15.0, 35.0))
            y_front = side * (w_r + w_p + rng.uniform(20.0, 28.0))
            _building(out, x, x + width, y_front, side, 20.0, back=True)
            x += width
        # parked cars along the kerb
        x = a + rng.uniform(1.0, 5.0)
        while True:
            length = rng.uniform(3.8, 4.9)
            if x + length > b - 1.0:
                break
            if rng.random() < 0.75:
                _car(out, x, length, side * (w_r - 0.25), side)
            x += length + (rng.uniform(6, 15) if rng.random() < 0.15 else rng.uniform(0.8, 4.0))
        # trees, lamps and signs on the pavement
        x = a + rng.uniform(2.0, 8.0)
        while x < b - 1.5:
            _furniture(out, x, side * (w_r + rng.uniform(0.6, 0.9)), side)
            x += rng.uniform(9.0, 18.0)


@lru_cache(maxsize=64)
def block_prims(street: Street, k: int) -> Prims:
    """All boxes of block ``k`` (``[k B, (k + 1) B)`` along ``X``) of ``street``."""
    x0, x1 = k * BLOCK_LENGTH_M, (k + 1) * BLOCK_LENGTH_M
    rng_block = _rng(street.seed, 3, k + 2**20)
    segments = [(x0, x1)]
    if rng_block.random() < 0.25:  # a cross street: a gap in both rows of buildings
        g0 = x0 + rng_block.uniform(8.0, BLOCK_LENGTH_M - 24.0)
        g1 = g0 + rng_block.uniform(12.0, 16.0)
        segments = [(x0, g0), (g1, x1)]
    parts = []
    for side in (1, -1):
        rows = _Rows(_rng(street.seed, 4, k + 2**20, side + 1))
        _side(rows, street, segments, side)
        parts.append(rows.prims())
    return Prims.concat(parts)


def ground_prim(street: Street) -> Prims:
    """The one-row table of the ground plane (primitive 0 of every frame)."""
    p = np.zeros((1, N_PARAMS), np.float32)
    p[0, 0] = street.road_half_width_m
    p[0, 1] = street.dash_phase_m
    return Prims(
        bmin=np.array([[-np.inf, -np.inf, 0.0]]),
        bmax=np.array([[np.inf, np.inf, 0.0]]),
        kind=np.array([GROUND], np.int8),
        colour=np.array([[0.27, 0.27, 0.28]], np.float32),
        seed=np.array([np.uint32(street.seed * 2654435761 % 2**32)], np.uint32),
        params=p,
        street_face=np.array([NO_FACE], np.int8),
    )


def prims_near(street: Street, x_min: float, x_max: float) -> Prims:
    """The ground plane (row 0) and every box of the blocks overlapping ``[x_min, x_max]``."""
    k0 = int(np.floor(x_min / BLOCK_LENGTH_M))
    k1 = int(np.floor(x_max / BLOCK_LENGTH_M))
    parts = [ground_prim(street)] + [block_prims(street, k) for k in range(k0, k1 + 1)]
    return Prims.concat(parts)
