"""Procedural textures and shading of the synthetic street (pure numpy, float32).

Every texture is a function of surface coordinates: ``(u, v)`` metres on a box face (measured
from the box's minimum corner) or world ``(x, y)`` on the ground, never of the pixel, so both
cameras of the rig and all frames see the same surfaces. Detail comes from hash-based value
noise at several octaves (integer hashing of the lattice, deterministic per seed) and from
structured patterns (windows, bricks, slabs, lane markings, glyphs).

Anti-aliasing is analytic: each pixel carries its footprint on the surface along ``u`` and ``v``
(metres); a noise octave fades out as its lattice spacing drops from 4 to 2 footprints, and every
edge of a pattern is box-filtered over the footprint (:func:`pulse`), so distant detail averages
instead of aliasing.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from calq_datagen.synthetic import street as st

F32 = np.float32
_M_A = np.uint32(0x9E3779B1)
_M_B = np.uint32(0x85EBCA77)
_M_C = np.uint32(0x7FEB352D)
_M_D = np.uint32(0x846CA68B)
_TO_UNIT = F32(1.0 / 2**24)
HAZE = np.array([0.78, 0.81, 0.86], F32)
ZENITH = np.array([0.33, 0.52, 0.82], F32)


def _finalise(h: np.ndarray) -> np.ndarray:
    h = h ^ (h >> np.uint32(16))
    h = h * _M_C
    h = h ^ (h >> np.uint32(15))
    h = h * _M_D
    return h ^ (h >> np.uint32(16))


def _lattice(x: np.ndarray) -> np.ndarray:
    return np.floor(x).astype(np.int32).view(np.uint32)


def hash2(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """uint32 hash of integer lattice coordinates (uint32 views of int32) and a seed.

    Arithmetic wraps modulo 2**32 (scalar arguments included).
    """
    with np.errstate(over="ignore"):
        return _finalise(ix * _M_A + iy * _M_B + np.asarray(seed, np.uint32))


def unit(h: np.ndarray) -> np.ndarray:
    """A uint32 hash as float32 in [0, 1)."""
    return (h >> np.uint32(8)).astype(F32) * _TO_UNIT


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Smooth value noise in [0, 1) on the integer lattice (x, y float32 lattice coordinates)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = x - fx, y - fy
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    a0 = fx.astype(np.int32).view(np.uint32) * _M_A
    b0 = fy.astype(np.int32).view(np.uint32) * _M_B + np.asarray(seed, np.uint32)
    a1, b1 = a0 + _M_A, b0 + _M_B
    v00, v10 = unit(_finalise(a0 + b0)), unit(_finalise(a1 + b0))
    v01, v11 = unit(_finalise(a0 + b1)), unit(_finalise(a1 + b1))
    top = v00 + sx * (v10 - v00)
    bottom = v01 + sx * (v11 - v01)
    return top + sy * (bottom - top)


def aa_weight(period_m: np.ndarray | float, footprint_m: np.ndarray) -> np.ndarray:
    """1 where a detail of ``period_m`` spans >= 4 footprints, fading to 0 at 2 footprints."""
    return np.clip(period_m / footprint_m * F32(0.5) - F32(1.0), F32(0), F32(1))


def noise_footprint(fpu: np.ndarray, fpv: np.ndarray) -> np.ndarray:
    """The footprint (m) an isotropic noise octave is filtered with, given the two axes' ones.

    The geometric mean, but never under half the larger footprint: at grazing angles octaves
    fade once their lattice spacing is under two samples along the compressed axis, instead of
    blurring the other axis as the larger footprint alone would.
    """
    return np.maximum(np.sqrt(fpu * fpv), F32(0.5) * np.maximum(fpu, fpv))


def fbm(
    u: np.ndarray,
    v: np.ndarray,
    fp: np.ndarray,
    seed: np.ndarray | np.uint32,
    freq: float,
    octaves: int,
    gain: float = 0.5,
    lacunarity: float = 2.0,
) -> np.ndarray:
    """Zero-mean fractal value noise (about [-1, 1]) with footprint-based octave fading.

    Args:
        u, v: (N,) float32 surface coordinates, metres.
        fp: (N,) float32 footprint of the pixel on the surface, metres.
        seed: (N,) uint32 or scalar seed; each octave uses a derived seed.
        freq: lattice frequency of the first octave, cycles per metre.
    """
    total = np.zeros_like(u)
    amp, norm, f = 1.0, 0.0, float(freq)
    seed = np.asarray(seed, np.uint32)
    for o in range(octaves):
        w = aa_weight(F32(1.0 / f), fp)
        live = np.flatnonzero(w > 0)
        norm += amp
        if live.size == 0:
            break
        s = seed + np.uint32((o * 0x632BE5AB) & 0xFFFFFFFF)
        if live.size > 0.6 * u.size:
            n = value_noise(u * F32(f), v * F32(f), s)
            total += F32(2 * amp) * w * (n - F32(0.5))
        else:
            s_live = s[live] if s.ndim else s
            n = value_noise(u[live] * F32(f), v[live] * F32(f), s_live)
            total[live] += F32(2 * amp) * w[live] * (n - F32(0.5))
        amp *= gain
        f *= lacunarity
    return total / F32(norm)


def ramp(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The box-filtered unit step: 0 for ``x << 0``, 1 for ``x >> 0``, over a footprint ``w``."""
    return np.clip(x / w + F32(0.5), F32(0), F32(1))


def pulse(x: np.ndarray, a, b, w: np.ndarray) -> np.ndarray:
    """Coverage of ``[a, b]`` by a box filter of width ``w`` centred at ``x`` (exact)."""
    return ramp(x - a, w) - ramp(x - b, w)


def rect(u, v, u0, u1, v0, v1, fpu, fpv) -> np.ndarray:
    """Box-filtered indicator of the rectangle ``[u0, u1] x [v0, v1]``."""
    return pulse(u, u0, u1, fpu) * pulse(v, v0, v1, fpv)


def smoothstep(e0, e1, x) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), F32(0), F32(1))
    return t * t * (3 - 2 * t)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of colours ``a``, ``b`` (N, 3) or (3,) by ``t`` (N,)."""
    return a + (b - a) * t[:, None]


def glyphs(u, v, cell_w, cell_h, fpu, fpv, seed, density: float = 0.5) -> np.ndarray:
    """Blocky random "lettering": 3 x 5 bitmaps per cell; returns the ink coverage (N,).

    ``u, v`` are measured from the start of the text; each cell of ``cell_w x cell_h`` metres
    holds one glyph drawn in its inner 70 %, its bits taken from a hash of the cell and seed.
    """
    cx = np.floor(u / cell_w)
    cu = u / cell_w - cx
    cv = np.clip(v / cell_h, F32(0), F32(0.9999))
    gx = np.clip((cu - F32(0.15)) / F32(0.7), F32(0), F32(0.9999))
    bit = (np.floor(gx * 3) + 3 * np.floor(cv * 5)).astype(np.uint32)
    h = hash2(cx.astype(np.int32).view(np.uint32), np.zeros_like(bit), seed)
    on = ((h >> bit) & np.uint32(1)).astype(F32)
    # cells narrower than ~3 footprints fade to their mean ink
    inside = pulse(cu, F32(0.15), F32(0.85), fpu / cell_w)
    w = aa_weight(cell_w / F32(3), fpu) * aa_weight(cell_h / F32(5), fpv)
    return inside * (w * on + (1 - w) * F32(density))


# -- per-pixel geometry of a group of hits ------------------------------------------------------


@dataclass(frozen=True)
class Surface:
    """The hits of one kind: surface coordinates, footprints and the hit primitives.

    Attributes (N pixels): ``u, v`` face coordinates (m) from the box's minimum corner;
    ``fpu, fpv`` footprints (m); ``face`` face codes; ``street`` (N,) bool, True on the face
    looking at the street; ``z`` (N,) height above the road (m); ``prim`` (N,) rows of
    ``table``. The primitive data is gathered per pixel on first use: ``size`` (N, 3) box
    extent (m), ``colour`` (N, 3), ``seed`` (N,) uint32, ``params`` (N, N_PARAMS).
    """

    u: np.ndarray
    v: np.ndarray
    fpu: np.ndarray
    fpv: np.ndarray
    face: np.ndarray
    street: np.ndarray
    z: np.ndarray
    prim: np.ndarray
    table: st.Prims

    @cached_property
    def size(self) -> np.ndarray:
        return self.table.size_f32[self.prim]

    @cached_property
    def colour(self) -> np.ndarray:
        return self.table.colour[self.prim]

    @cached_property
    def seed(self) -> np.ndarray:
        return self.table.seed[self.prim]

    @cached_property
    def params(self) -> np.ndarray:
        return self.table.params[self.prim]


def _seeded(seed: np.ndarray, k: int) -> np.ndarray:
    return seed + np.uint32((k * 0x2545F491) & 0xFFFFFFFF)


# -- materials --------------------------------------------------------------------------------


def _wall(s: Surface) -> np.ndarray:
    """Plaster or brick over the whole face, with weathering spots; (N, 3) albedo."""
    fp = noise_footprint(s.fpu, s.fpv)
    n = fbm(s.u, s.v, fp, s.seed, 0.5, 6, gain=0.72)
    stain = fbm(s.u, s.v, fp, _seeded(s.seed, 1), 0.08, 1)
    spots = _spots(s.u, s.v, fp, _seeded(s.seed, 2), 3.0)
    specks = _spots(s.u, s.v, fp, _seeded(s.seed, 3), 10.0)
    flecks = _spots(s.u, s.v, fp, _seeded(s.seed, 4), 1.1)
    tone = (1 + F32(0.5) * n + F32(0.15) * stain) * (1 - F32(0.3) * spots)
    tone = tone * (1 - F32(0.3) * specks) * (1 + F32(0.25) * flecks)
    col = s.colour * tone[:, None]
    brick = (s.params[:, 8] % 2) >= 1
    if brick.any():
        b = np.flatnonzero(brick)
        u, v, fpu, fpv = s.u[b], s.v[b], s.fpu[b], s.fpv[b]
        bh, bw = F32(0.077), F32(0.24)
        row = np.floor(v / bh)
        uu = u / bw + F32(0.5) * (row % 2)
        col_i = np.floor(uu)
        jitter = unit(hash2(col_i.astype(np.int32).view(np.uint32), _lattice(row), s.seed[b]))
        bu, bv = (uu - col_i) * bw, v - row * bh
        solid = pulse(bu, F32(0.006), bw - F32(0.006), fpu) * pulse(bv, 0.006, bh - 0.006, fpv)
        w = aa_weight(bh, fpv)
        face = (F32(0.8) + F32(0.35) * jitter) * solid + F32(0.55) * (1 - solid)
        mean = F32(0.80 * 0.975 + 0.20 * 0.55)  # solid fraction about 0.8
        col[b] *= (w * face + (1 - w) * mean)[:, None]
    return col


def _spots(u, v, fp, seed, freq: float) -> np.ndarray:
    """Blotches (coverage in [0, 1]) where value noise of lattice frequency ``freq`` peaks."""
    live = aa_weight(F32(1.0 / freq), fp)
    return smoothstep(F32(0.68), F32(0.76), value_noise(u * F32(freq), v * F32(freq), seed)) * live


def _overlay(col: np.ndarray, cover: np.ndarray, paint) -> None:
    """Blend ``paint(idx)`` ((n, 3) or (3,)) over ``col`` (N, 3) where ``cover`` (N,) > 0."""
    idx = np.flatnonzero(cover > 0)
    if idx.size:
        c = col[idx]
        col[idx] = c + (paint(idx) - c) * cover[idx, None]


def _glass(u, v, fpu, fpv, seed, key, cv, height) -> np.ndarray:
    """Window glass (n, 3): per-window tone, reflections, curtains; ``key`` uint32 per window.

    ``u, v, fpu, fpv, seed`` as in :class:`Surface`; ``cv`` is the height above the window's
    lower edge and ``height`` the window's height (m).
    """
    h1, h2, h3 = unit(key), unit(_finalise(key + _M_A)), unit(_finalise(key + _M_B))
    refl = fbm(u, v, noise_footprint(fpu, fpv), _seeded(seed, 7), 1.3, 3)
    tone = F32(0.06) + F32(0.22) * h1 + F32(0.12) * refl + F32(0.08) * (cv / height)
    g = tone[:, None] * np.array([0.9, 0.97, 1.1], F32)
    curtain = (h2 > 0.55) * ramp(cv - height * (1 - F32(0.7) * h3), fpv)
    fold_w = aa_weight(F32(0.11), fpu)
    folds = F32(0.8) + F32(0.2) * value_noise(u * F32(9), v * F32(0.3), key)
    cloth = (fold_w * folds + (1 - fold_w) * F32(0.9)) * (F32(0.7) + F32(0.3) * h3)
    return _mix(g, cloth[:, None] * np.array([0.78, 0.72, 0.62], F32), curtain.astype(F32))


def _facade(s: Surface) -> np.ndarray:
    """The street face of a building: wall, windows with frames, shop floor, sign, door.

    Parameters (``s.params`` columns, see ``_street._building``): floor height, ground floor
    height, column spacing, window width and height, sill, first column offset, columns,
    bits (1 brick, 2 mullions), shop ground floor.
    """
    P = s.params
    floor_h, ground_h, col_w, win_w, win_h, sill, u0, n_cols = (P[:, i] for i in range(8))
    mullion, shop = P[:, 8] >= 2, P[:, 9] > 0.5
    height, width = s.size[:, 2], s.size[:, 0]
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    col = _wall(s)
    # the window grid: columns across the face, floors above the ground floor
    uu = u - u0
    ci = np.floor(uu / col_w)
    cu = uu - ci * col_w
    in_cols = (ci >= 0) & (ci < n_cols)
    vv = v - ground_h
    row = np.floor(vv / floor_h)
    cv = vv - row * floor_h
    ground_floor = v < ground_h
    n_rows = np.floor((height - ground_h - F32(0.3)) / floor_h)
    upper = (~ground_floor & (row < n_rows) & in_cols).astype(F32)
    wx0 = (col_w - win_w) / 2
    win = rect(cu, cv, wx0, wx0 + win_w, sill, sill + win_h, fpu, fpv) * upper
    frame = rect(cu, cv, wx0 - 0.09, wx0 + win_w + 0.09, sill - 0.14, sill + win_h + 0.08, fpu, fpv)
    frame = np.clip(frame * upper - win, F32(0), F32(1))
    # ground floor: shop windows or house windows, and a door
    gf = ground_floor & in_cols
    door_col = np.floor(unit(_finalise(s.seed)) * n_cols)
    door = rect(cu, v, col_w / 2 - 0.55, col_w / 2 + 0.55, 0.0, 2.25, fpu, fpv) * (
        gf & (ci == door_col)
    )
    shop_top = ground_h - F32(0.95)
    g_v0 = np.where(shop, F32(0.45), F32(1.0))
    g_v1 = np.where(shop, shop_top, np.minimum(F32(1.0) + win_h, ground_h - 0.5))
    g_u0 = np.where(shop, F32(0.25), wx0)
    g_u1 = np.where(shop, col_w - 0.25, wx0 + win_w)
    gwin = rect(cu, v, g_u0, g_u1, g_v0, g_v1, fpu, fpv) * gf * (1 - door)
    glass_cover = np.maximum(win, gwin)
    light_frame = unit(_finalise(s.seed + _M_B)) > 0.5

    def frame_paint(i: np.ndarray) -> np.ndarray:
        return np.where(
            light_frame[i, None], np.array([0.88, 0.87, 0.84], F32), s.colour[i] * F32(0.6)
        )

    def glass_paint(i: np.ndarray) -> np.ndarray:
        gi = ground_floor[i]
        row_key = np.where(gi, np.int32(-7), row[i].astype(np.int32)).view(np.uint32)
        key = hash2(ci[i].astype(np.int32).view(np.uint32), row_key, s.seed[i])
        cvi = np.where(gi, v[i] - g_v0[i], cv[i] - sill[i])
        hi = np.where(gi, g_v1[i] - g_v0[i], win_h[i])
        return _glass(u[i], v[i], fpu[i], fpv[i], s.seed[i], key, cvi, hi)

    def door_paint(i: np.ndarray) -> np.ndarray:
        tone = F32(0.7) + F32(0.6) * unit(_finalise(s.seed[i] + _M_C))
        c = col_w[i] / 2
        panel = F32(0.85) + F32(0.3) * rect(
            cu[i], v[i], c - 0.42, c + 0.42, 1.2, 2.1, fpu[i], fpv[i]
        )
        return (tone * panel)[:, None] * np.array([0.30, 0.20, 0.13], F32)

    _overlay(col, frame, frame_paint)
    _overlay(col, glass_cover, glass_paint)
    # mullions: a vertical and a horizontal bar across the upper windows
    mv = pulse(cu, col_w / 2 - 0.035, col_w / 2 + 0.035, fpu)
    bar_v = sill + win_h * F32(0.62)
    mh = pulse(cv, bar_v, bar_v + 0.06, fpv)
    _overlay(col, np.maximum(mv, mh) * win * mullion, frame_paint)
    _overlay(col, door, door_paint)
    # shop sign band with lettering
    band = pulse(v, shop_top + 0.2, ground_h - 0.2, fpv) * pulse(u, u0, width - u0, fpu) * shop

    def sign_paint(i: np.ndarray) -> np.ndarray:
        seed = s.seed[i]
        rgb = np.stack([unit(_finalise(seed + np.uint32(k))) for k in (11, 12, 13)], axis=1)
        top = shop_top[i]
        ink = glyphs(
            u[i] - u0[i] - 0.2, v[i] - top - 0.28, F32(0.3), F32(0.42), fpu[i], fpv[i], seed
        )
        ink = ink * pulse(v[i], top + 0.28, top + 0.7, fpv[i])
        ink_rgb = np.where(rgb.sum(1) > 1.5, F32(0.08), F32(0.95))
        return rgb * F32(0.9) + (ink_rgb[:, None] - rgb * F32(0.9)) * ink[:, None]

    _overlay(col, band, sign_paint)
    # cornices and grime near the pavement
    cornice = pulse(v, ground_h - 0.14, ground_h + 0.04, fpv) + pulse(v, height - 0.45, height, fpv)
    col *= ((F32(1.0) - F32(0.25) * cornice) * _grime(s.z))[:, None]
    return col


def _grime(z: np.ndarray) -> np.ndarray:
    """Darkening of walls close to the pavement (z: height, m)."""
    return F32(0.72) + F32(0.28) * smoothstep(F32(0.0), F32(1.4), z)


def _side_wall(s: Surface) -> np.ndarray:
    """The faces of a building that do not look at the street: plain wall."""
    return _wall(s) * _grime(s.z)[:, None]


def _wheel(u, v, cx, cy, fp) -> tuple[np.ndarray, np.ndarray]:
    r = np.sqrt((u - cx) ** 2 + (v - cy) ** 2)
    return ramp(F32(0.33) - r, fp), ramp(F32(0.19) - r, fp)


def _car_body(s: Surface) -> np.ndarray:
    u, v, fpu, fpv, f = s.u, s.v, s.fpu, s.fpv, s.face
    front_sign, length, width, h = (s.params[:, i] for i in range(4))
    fp = noise_footprint(fpu, fpv)
    dirt = _spots(u, v, fp, _seeded(s.seed, 1), 14.0)
    col = (
        s.colour * ((1 + F32(0.1) * fbm(u, v, fp, s.seed, 1.0, 4)) * (1 - F32(0.2) * dirt))[:, None]
    )
    side = (f == st.FACE_NEG_Y) | (f == st.FACE_POS_Y)
    end = (f == st.FACE_NEG_X) | (f == st.FACE_POS_X)
    # sides: wheels, sill, door seams, a trim line
    tyre1, rim1 = _wheel(u, v, F32(0.82), F32(0.33), fp)
    tyre2, rim2 = _wheel(u, v, length - F32(0.82), F32(0.33), fp)
    tyre, rim = np.maximum(tyre1, tyre2) * side, np.maximum(rim1, rim2) * side
    seams = (
        pulse(u, length * 0.42, length * 0.42 + 0.012, fpu)
        + pulse(u, length * 0.68, length * 0.68 + 0.012, fpu)
    ) * pulse(v, 0.3, h - 0.03, fpv)
    trim = pulse(v, h * 0.62, h * 0.62 + 0.03, fpv)
    handle = rect(u, v, length * 0.44, length * 0.44 + 0.14, h * 0.7, h * 0.7 + 0.035, fpu, fpv)
    col *= (1 - F32(0.6) * np.clip((seams + handle) * side, 0, 1))[:, None]
    col = _mix(col, np.array([0.85, 0.85, 0.86], F32), trim * side * F32(0.6))
    sill = pulse(v, -1.0, 0.26, fpv) * (end | side)
    col = _mix(col, np.array([0.07, 0.07, 0.08], F32), sill)
    col = _mix(col, np.array([0.04, 0.04, 0.04], F32), tyre)
    hub = F32(0.45) + F32(0.25) * value_noise(u * F32(25), v * F32(25), s.seed)
    col = _mix(col, np.stack([hub, hub, hub * 1.05], 1), rim)
    # ends: lights, grille, number plate
    is_front = ((f == st.FACE_POS_X) & (front_sign > 0)) | ((f == st.FACE_NEG_X) & (front_sign < 0))
    lamp = (
        rect(u, v, 0.1, 0.42, h - 0.34, h - 0.14, fpu, fpv)
        + rect(u, v, width - 0.42, width - 0.1, h - 0.34, h - 0.14, fpu, fpv)
    ) * end
    lamp_rgb = np.where(
        is_front[:, None], np.array([0.95, 0.93, 0.82], F32), np.array([0.75, 0.06, 0.05], F32)
    )
    col = _mix(col, lamp_rgb, lamp)
    grille = rect(u, v, 0.5, width - 0.5, h - 0.36, h - 0.16, fpu, fpv) * end * is_front
    col = _mix(col, np.array([0.08, 0.08, 0.09], F32), grille)
    plate = rect(u, v, width / 2 - 0.26, width / 2 + 0.26, 0.3, 0.42, fpu, fpv) * end
    if plate.any():
        ink = glyphs(u - width / 2 + 0.24, v - 0.315, F32(0.068), F32(0.09), fpu, fpv, s.seed)
        ink *= pulse(u, width / 2 - 0.24, width / 2 + 0.24, fpu)
        plate_rgb = _mix(np.array([0.92, 0.92, 0.90], F32)[None], np.zeros(3, F32)[None], ink)
        col = _mix(col, plate_rgb, plate)
    return col


def _car_cabin(s: Surface) -> np.ndarray:
    u, v, fpu, fpv, f = s.u, s.v, s.fpu, s.fpv, s.face
    _, length, width, h = (s.params[:, i] for i in range(4))
    side = (f == st.FACE_NEG_Y) | (f == st.FACE_POS_Y)
    end = (f == st.FACE_NEG_X) | (f == st.FACE_POS_X)
    fp = noise_footprint(fpu, fpv)
    col = s.colour * (1 + F32(0.05) * fbm(u, v, fp, s.seed, 1.0, 4))[:, None]
    span = np.where(side, length, width)
    glass = rect(u, v, 0.09, span - 0.09, 0.06, h - 0.07, fpu, fpv) * (side | end)
    pillar = pulse(u, length * 0.5 - 0.05, length * 0.5 + 0.05, fpu) * side
    glass = glass * (1 - pillar)
    tone = F32(0.07) + F32(0.08) * fbm(u, v, fp, _seeded(s.seed, 3), 1.6, 3) + F32(0.05) * v / h
    col = _mix(col, np.stack([tone, tone * 1.04, tone * 1.12], 1), glass)
    return col


def _pavement(s: Surface) -> np.ndarray:
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    fp = noise_footprint(fpu, fpv)
    top = s.face == st.FACE_POS_Z
    slab = F32(0.45) + F32(0.3) * unit(_finalise(s.seed))
    # kerb faces use blocks along the street instead of slabs
    su = np.where(top, slab, F32(1.0))
    sv = np.where(top, slab, F32(1.0))
    iu, iv = np.floor(u / su), np.floor(v / sv)
    jitter = unit(hash2(iu.astype(np.int32).view(np.uint32), _lattice(iv), s.seed))
    bu, bv = u - iu * su, v - iv * sv
    solid = pulse(bu, 0.006, su - 0.006, fpu) * np.where(top, pulse(bv, 0.006, sv - 0.006, fpv), 1)
    w = aa_weight(su, fp)
    tone = w * ((F32(0.85) + F32(0.3) * jitter) * solid + F32(0.55) * (1 - solid)) + (1 - w) * 0.98
    n = fbm(u, v, fp, s.seed, 0.5, 7, gain=0.72)
    specks = _spots(u, v, fp, _seeded(s.seed, 6), 9.0)
    stain = smoothstep(F32(0.15), F32(0.5), fbm(u, v, fp, _seeded(s.seed, 5), 0.15, 2))
    shade = tone * (1 + F32(0.35) * n) * (1 - F32(0.25) * stain) * (1 - F32(0.3) * specks)
    kerb = np.where(top, F32(1.0), F32(0.85))
    return s.colour * (shade * kerb)[:, None]


def _metal(s: Surface) -> np.ndarray:
    n = fbm(s.u * F32(4), s.v, np.maximum(s.fpu * 4, s.fpv), s.seed, 1.5, 4)
    return s.colour * (1 + F32(0.15) * n)[:, None]


def _trunk(s: Surface) -> np.ndarray:
    n = fbm(s.u * F32(5), s.v, np.maximum(s.fpu * 5, s.fpv), s.seed, 2.0, 5, gain=0.6)
    return s.colour * (1 + F32(0.35) * n)[:, None]


def _canopy(s: Surface) -> np.ndarray:
    fp = noise_footprint(s.fpu, s.fpv)
    n = fbm(s.u, s.v, fp, s.seed, 1.2, 7, gain=0.62)
    holes = smoothstep(F32(0.1), F32(0.45), fbm(s.u, s.v, fp, _seeded(s.seed, 9), 3.0, 4))
    hue = fbm(s.u, s.v, fp, _seeded(s.seed, 2), 0.3, 2)
    tone = (F32(0.9) + F32(0.75) * n) * (1 - F32(0.6) * holes)
    rgb = s.colour * tone[:, None]
    rgb[:, 0] *= 1 + F32(0.3) * hue
    return rgb


def _sign(s: Surface) -> np.ndarray:
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    size = s.size[:, 1]
    plate = s.colour
    border = 1 - rect(u, v, 0.06, size - 0.06, 0.06, size - 0.06, fpu, fpv)
    ink = glyphs(u - size * 0.3, v - size * 0.25, size * 0.4, size * 0.5, fpu, fpv, s.seed)
    ink *= pulse(u, size * 0.3, size * 0.7, fpu)
    white = np.array([0.93, 0.93, 0.92], F32)
    col = _mix(plate, white[None], np.clip(border + ink, 0, 1))
    grey = np.array([0.5, 0.5, 0.52], F32)
    return np.where(s.street[:, None], col, grey[None])


def ground(
    x: np.ndarray,
    y: np.ndarray,
    fpx: np.ndarray,
    fpy: np.ndarray,
    x_anchor_cells: int,
    params: np.ndarray,
    seed: np.uint32,
) -> np.ndarray:
    """Asphalt with lane markings, repair patches and manhole covers; (N, 3) albedo.

    ``x`` is measured from an anchor at ``x_anchor_cells * 64`` metres (keeps float32 precise
    far along the street); ``params`` holds the road half-width and the dash phase.
    """
    w_r, dash_phase = float(params[0]), float(params[1])
    fp = noise_footprint(fpx, fpy)
    x_anchor = x_anchor_cells * 64.0
    asphalt = _anchored_fbm(x, y, fp, seed, x_anchor_cells, 0.5, 7, 0.75)
    patches = _anchored_fbm(x, y, fp, seed + np.uint32(101), x_anchor_cells, 0.03, 2, 0.5)
    repair = smoothstep(F32(0.18), F32(0.24), patches)
    lines = _anchored_fbm(x, y, fp, seed + np.uint32(202), x_anchor_cells, 0.12, 2, 0.5)
    tar = pulse(lines, F32(-0.015), F32(0.015), F32(0.5) * fp + F32(0.004))
    spots = _spots(x, y, fp, seed + np.uint32(303), 4.0)
    specks = _spots(x, y, fp, seed + np.uint32(404), 12.0)
    tone = (
        F32(0.31)
        * (1 + F32(0.75) * asphalt)
        * (1 - F32(0.35) * specks)
        * (1 - F32(0.22) * repair)
        * (1 - F32(0.5) * tar)
    )
    tone = tone * (1 + F32(0.35) * spots)
    col = np.stack([tone, tone, tone * F32(1.04)], axis=1)
    road = np.abs(y) < w_r
    xm = np.mod(x + F32((x_anchor + dash_phase) % 9.0), F32(9.0))
    dash = pulse(y, -0.075, 0.075, fpy) * pulse(xm, 0.0, 3.0, fpx)
    dash_w = aa_weight(F32(9.0), fpx)
    dash = dash_w * dash + (1 - dash_w) * pulse(y, -0.075, 0.075, fpy) / 3
    edge = pulse(np.abs(y), w_r - 0.45, w_r - 0.3, fpy)
    wear = F32(0.55) + F32(0.45) * smoothstep(F32(-0.3), F32(0.2), asphalt)
    paint = np.clip(dash + edge, 0, 1) * wear * road
    col = _mix(col, np.array([0.86, 0.86, 0.82], F32), paint)
    # manhole covers: at most one per 16 m of street (the anchor is a multiple of 16 m)
    cell = np.floor(x / F32(16.0))
    ci = cell.astype(np.int32) + np.int32(x_anchor_cells * 4)
    h = hash2(ci.view(np.uint32), np.zeros(ci.shape, np.uint32), seed + np.uint32(55))
    cx = cell * F32(16.0) + F32(3.0) + F32(10.0) * unit(_finalise(h))
    cy = (unit(_finalise(h + _M_A)) - F32(0.5)) * F32(2 * (w_r - 1.5))
    r = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    present = unit(h) < 0.55
    disc = ramp(F32(0.32) - r, fp) * present
    grid = pulse(np.mod((x - cx) * F32(12.5), F32(1)), 0.0, 0.35, fpx * 12.5) * aa_weight(
        F32(0.08), fp
    )
    ring = pulse(r, 0.27, 0.32, fp)
    lid = F32(0.16) + F32(0.08) * grid + F32(0.1) * ring
    col = _mix(col, np.stack([lid, lid, lid], 1), disc)
    return col


def _anchored_fbm(x, y, fp, seed, anchor_cells: int, freq: float, octaves: int, gain=0.5):
    """:func:`fbm` of world coordinates ``x`` given relative to an anchor ``anchor_cells * 64`` m.

    The anchor's offset in lattice cells is split into a whole number (added to the integer
    lattice index) and a fraction (added to the float coordinate), so the texture is continuous
    across anchors and float32 stays precise far along the street.
    """
    total = np.zeros_like(x)
    amp, norm, f = 1.0, 0.0, float(freq)
    for o in range(octaves):
        w = aa_weight(F32(1.0 / f), fp)
        live = np.flatnonzero(w > 0)
        norm += amp
        if live.size == 0:
            break
        shift = anchor_cells * 64.0 * f
        whole = np.floor(shift)
        rest = F32(shift - whole)
        s = np.uint32((int(seed) + o * 0x632BE5AB) & 0xFFFFFFFF)
        xl = x[live] * F32(f) + rest
        ix = np.floor(xl)
        # value noise with the lattice index offset by the anchor's whole cells
        n = _value_noise_offset(xl - ix, ix, y[live] * F32(f), int(whole), s)
        total[live] += F32(2 * amp) * w[live] * (n - F32(0.5))
        amp *= gain
        f *= 2.0
    return total / F32(norm)


def _value_noise_offset(tx, ix, y, offset: int, seed: np.uint32) -> np.ndarray:
    fy = np.floor(y)
    ty = y - fy
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    off = np.uint32(offset & 0xFFFFFFFF)
    a0 = (ix.astype(np.int32).view(np.uint32) + off) * _M_A
    b0 = fy.astype(np.int32).view(np.uint32) * _M_B + seed
    a1, b1 = a0 + _M_A, b0 + _M_B
    v00, v10 = unit(_finalise(a0 + b0)), unit(_finalise(a1 + b0))
    v01, v11 = unit(_finalise(a0 + b1)), unit(_finalise(a1 + b1))
    top = v00 + sx * (v10 - v00)
    bottom = v01 + sx * (v11 - v01)
    return top + sy * (bottom - top)


def sky(d: np.ndarray, pixel_angle: np.ndarray, seed: np.uint32) -> np.ndarray:
    """Sky colour (N, 3) for world directions ``d`` (3, N): a gradient and soft clouds.

    Clouds live on a plane 1 km up and are seen at infinity (the same for both cameras).
    """
    up = np.maximum(d[2], F32(0))
    col = _mix(HAZE[None], ZENITH[None], smoothstep(F32(0.0), F32(0.55), up))
    hi = np.flatnonzero(up > 0.03)
    if hi.size:
        z = up[hi]
        cx, cy = d[0][hi] / z * F32(1000), d[1][hi] / z * F32(1000)
        fp = pixel_angle[hi] * F32(1000) / (z * z)
        n = fbm(cx, cy, fp, seed, 1 / 900.0, 5, gain=0.55)
        cover = smoothstep(F32(0.0), F32(0.45), n) * smoothstep(F32(0.03), F32(0.2), z)
        cloud = np.array([0.93, 0.94, 0.96], F32) * (F32(0.85) + F32(0.15) * n)[:, None]
        col[hi] = _mix(col[hi], cloud, cover)
    return col


FACADE = 100  # shading group of a building's street face (other faces: st.BUILDING)
MATERIALS = {
    st.PAVEMENT: _pavement,
    st.BUILDING: _side_wall,
    FACADE: _facade,
    st.CAR_BODY: _car_body,
    st.CAR_CABIN: _car_cabin,
    st.POLE: _metal,
    st.TRUNK: _trunk,
    st.CANOPY: _canopy,
    st.SIGN: _sign,
}


def face_light(sun_dir_w: tuple[float, float, float]) -> np.ndarray:
    """(6,) float32 brightness of the six face orientations under the sun (and sky light)."""
    normals = np.array(
        [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float64
    )
    lam = np.maximum(normals @ np.asarray(sun_dir_w), 0.0)
    sky_light = np.array([0.5, 0.5, 0.5, 0.5, 0.3, 0.62])
    return (sky_light + 0.55 * lam).astype(F32)


def fog(distance_m: np.ndarray, far_m: float) -> np.ndarray:
    """Haze fraction in [0, 1]: exponential, reaching 1 at ``far_m`` (beyond which nothing is)."""
    far = F32(far_m)
    return np.maximum(
        F32(1) - np.exp(-distance_m / F32(350.0)), smoothstep(far * F32(0.62), far, distance_m)
    )
