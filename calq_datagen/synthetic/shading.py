"""The materials of the synthetic street: albedo per surface kind, ground, sky, light and fog.

Every texture is a function of surface coordinates: ``(u, v)`` metres on a box face (measured
from the box's minimum corner) or world ``(x, y)`` on the ground, never of the pixel, so both
cameras of the rig and all frames see the same surfaces. The noise and the anti-aliased pattern
primitives they are built from live in :mod:`.texture`; structured patterns (windows, bricks,
slabs, lane markings, glyphs) are drawn here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np

import calq_datagen.synthetic.street as st
from calq_datagen.synthetic.texture import (
    F32,
    M_A,
    M_B,
    M_C,
    Fractal,
    TexCoords,
    aa_weight,
    blotches,
    fbm,
    finalise,
    glyphs,
    hash2,
    lattice,
    mix,
    noise_footprint,
    overlay,
    pulse,
    ramp,
    rect,
    smoothstep,
    unit,
    value_noise,
)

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
    def tex(self) -> TexCoords:
        """The face coordinates with their footprints."""
        return TexCoords(self.u, self.v, self.fpu, self.fpv)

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
    n = fbm(s.u, s.v, fp, s.seed, Fractal(0.5, 6, 0.72))
    stain = fbm(s.u, s.v, fp, _seeded(s.seed, 1), Fractal(0.08, 1))
    spots = blotches(s.u, s.v, fp, _seeded(s.seed, 2), 3.0)
    specks = blotches(s.u, s.v, fp, _seeded(s.seed, 3), 10.0)
    flecks = blotches(s.u, s.v, fp, _seeded(s.seed, 4), 1.1)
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
        jitter = unit(hash2(col_i.astype(np.int32).view(np.uint32), lattice(row), s.seed[b]))
        bu, bv = (uu - col_i) * bw, v - row * bh
        solid = pulse(bu, F32(0.006), bw - F32(0.006), fpu) * pulse(bv, 0.006, bh - 0.006, fpv)
        w = aa_weight(bh, fpv)
        face = (F32(0.8) + F32(0.35) * jitter) * solid + F32(0.55) * (1 - solid)
        mean = F32(0.80 * 0.975 + 0.20 * 0.55)  # solid fraction about 0.8
        col[b] *= (w * face + (1 - w) * mean)[:, None]
    return col


def _glass(t: TexCoords, seed, key, cv, height) -> np.ndarray:
    """Window glass (n, 3): per-window tone, reflections, curtains; ``key`` uint32 per window.

    ``t, seed`` as in :class:`Surface`; ``cv`` is the height above the window's lower edge and
    ``height`` the window's height (m).
    """
    u, v, fpu, fpv = t.u, t.v, t.fpu, t.fpv
    h1, h2, h3 = unit(key), unit(finalise(key + M_A)), unit(finalise(key + M_B))
    refl = fbm(u, v, noise_footprint(fpu, fpv), _seeded(seed, 7), Fractal(1.3, 3))
    tone = F32(0.06) + F32(0.22) * h1 + F32(0.12) * refl + F32(0.08) * (cv / height)
    g = tone[:, None] * np.array([0.9, 0.97, 1.1], F32)
    curtain = (h2 > 0.55) * ramp(cv - height * (1 - F32(0.7) * h3), fpv)
    fold_w = aa_weight(F32(0.11), fpu)
    folds = F32(0.8) + F32(0.2) * value_noise(u * F32(9), v * F32(0.3), key)
    cloth = (fold_w * folds + (1 - fold_w) * F32(0.9)) * (F32(0.7) + F32(0.3) * h3)
    return mix(g, cloth[:, None] * np.array([0.78, 0.72, 0.62], F32), curtain.astype(F32))


@dataclass(frozen=True)
class _Layout:
    """Where the pixels (N,) of a street face fall in its window grid.

    ``ci`` the window column (float index), ``cu`` u within the column (m); ``row`` the floor
    above the ground floor (float index), ``cv`` v within that floor (m); ``ground_floor``
    bool; ``upper`` 1.0 on window cells of the upper floors; ``gf`` bool, ground-floor cells
    inside the columns; ``g_v0, g_v1`` bottom and top of the ground-floor glazing (m);
    ``shop_top`` the top of the shop windows (m).
    """

    ci: np.ndarray
    cu: np.ndarray
    row: np.ndarray
    cv: np.ndarray
    ground_floor: np.ndarray
    upper: np.ndarray
    gf: np.ndarray
    g_v0: np.ndarray
    g_v1: np.ndarray
    shop_top: np.ndarray


def _layout(s: Surface) -> _Layout:
    """The window grid of a street face: columns across it, floors above the ground floor."""
    P = s.params
    floor_h, ground_h, col_w, win_h, u0, n_cols = (
        P[:, 0],
        P[:, 1],
        P[:, 2],
        P[:, 4],
        P[:, 6],
        P[:, 7],
    )
    shop = P[:, 9] > 0.5
    height = s.size[:, 2]
    u, v = s.u, s.v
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
    shop_top = ground_h - F32(0.95)
    g_v0 = np.where(shop, F32(0.45), F32(1.0))
    g_v1 = np.where(shop, shop_top, np.minimum(F32(1.0) + win_h, ground_h - 0.5))
    gf = ground_floor & in_cols
    return _Layout(ci, cu, row, cv, ground_floor, upper, gf, g_v0, g_v1, shop_top)


def _facade(s: Surface) -> np.ndarray:
    """The street face of a building: wall, windows with frames, shop floor, sign, door.

    Parameters (``s.params`` columns, see ``_street._building``): floor height, ground floor
    height, column spacing, window width and height, sill, first column offset, columns,
    bits (1 brick, 2 mullions), shop ground floor.
    """
    P = s.params
    _, ground_h, col_w, win_w, win_h, sill, u0, n_cols = (P[:, i] for i in range(8))
    mullion, shop = P[:, 8] >= 2, P[:, 9] > 0.5
    height, width = s.size[:, 2], s.size[:, 0]
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    col = _wall(s)
    lay = _layout(s)
    ci, cu, cv = lay.ci, lay.cu, lay.cv
    in_floor = TexCoords(cu, cv, fpu, fpv)
    on_column = TexCoords(cu, v, fpu, fpv)
    wx0 = (col_w - win_w) / 2
    win = rect(in_floor, wx0, wx0 + win_w, sill, sill + win_h) * lay.upper
    frame = rect(in_floor, wx0 - 0.09, wx0 + win_w + 0.09, sill - 0.14, sill + win_h + 0.08)
    frame = np.clip(frame * lay.upper - win, F32(0), F32(1))
    # ground floor: shop windows or house windows, and a door
    door_col = np.floor(unit(finalise(s.seed)) * n_cols)
    door = rect(on_column, col_w / 2 - 0.55, col_w / 2 + 0.55, 0.0, 2.25) * (
        lay.gf & (ci == door_col)
    )
    g_u0 = np.where(shop, F32(0.25), wx0)
    g_u1 = np.where(shop, col_w - 0.25, wx0 + win_w)
    gwin = rect(on_column, g_u0, g_u1, lay.g_v0, lay.g_v1) * lay.gf * (1 - door)
    glass_cover = np.maximum(win, gwin)
    light_frame = unit(finalise(s.seed + M_B)) > 0.5
    frame_paint = partial(_frame_paint, s, light_frame)
    overlay(col, frame, frame_paint)
    overlay(col, glass_cover, partial(_glass_paint, s, lay))
    # mullions: a vertical and a horizontal bar across the upper windows
    mv = pulse(cu, col_w / 2 - 0.035, col_w / 2 + 0.035, fpu)
    bar_v = sill + win_h * F32(0.62)
    mh = pulse(cv, bar_v, bar_v + 0.06, fpv)
    overlay(col, np.maximum(mv, mh) * win * mullion, frame_paint)
    overlay(col, door, partial(_door_paint, s, cu))
    # shop sign band with lettering
    band = pulse(v, lay.shop_top + 0.2, ground_h - 0.2, fpv) * pulse(u, u0, width - u0, fpu) * shop
    overlay(col, band, partial(_sign_paint, s, lay.shop_top))
    # cornices and grime near the pavement
    cornice = pulse(v, ground_h - 0.14, ground_h + 0.04, fpv) + pulse(v, height - 0.45, height, fpv)
    col *= ((F32(1.0) - F32(0.25) * cornice) * _grime(s.z))[:, None]
    return col


def _frame_paint(s: Surface, light_frame: np.ndarray, i: np.ndarray) -> np.ndarray:
    """Window frames and mullions of the facade pixels ``i``: light paint or a darker wall."""
    return np.where(light_frame[i, None], np.array([0.88, 0.87, 0.84], F32), s.colour[i] * F32(0.6))


def _glass_paint(s: Surface, lay: _Layout, i: np.ndarray) -> np.ndarray:
    """The glass of the facade pixels ``i``, keyed per window (ground-floor ones by column)."""
    sill, win_h = s.params[:, 5], s.params[:, 4]
    gi = lay.ground_floor[i]
    row_key = np.where(gi, np.int32(-7), lay.row[i].astype(np.int32)).view(np.uint32)
    key = hash2(lay.ci[i].astype(np.int32).view(np.uint32), row_key, s.seed[i])
    cvi = np.where(gi, s.v[i] - lay.g_v0[i], lay.cv[i] - sill[i])
    hi = np.where(gi, lay.g_v1[i] - lay.g_v0[i], win_h[i])
    return _glass(s.tex.take(i), s.seed[i], key, cvi, hi)


def _door_paint(s: Surface, cu: np.ndarray, i: np.ndarray) -> np.ndarray:
    """The door of the facade pixels ``i``: a tinted wood with a raised panel."""
    col_w = s.params[:, 2]
    tone = F32(0.7) + F32(0.6) * unit(finalise(s.seed[i] + M_C))
    c = col_w[i] / 2
    panel = F32(0.85) + F32(0.3) * rect(
        TexCoords(cu[i], s.v[i], s.fpu[i], s.fpv[i]), c - 0.42, c + 0.42, 1.2, 2.1
    )
    return (tone * panel)[:, None] * np.array([0.30, 0.20, 0.13], F32)


def _sign_paint(s: Surface, shop_top: np.ndarray, i: np.ndarray) -> np.ndarray:
    """The shop sign of the facade pixels ``i``: a coloured band with lettering."""
    u0 = s.params[:, 6]
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    seed = s.seed[i]
    rgb = np.stack([unit(finalise(seed + np.uint32(k))) for k in (11, 12, 13)], axis=1)
    top = shop_top[i]
    text = TexCoords(u[i] - u0[i] - 0.2, v[i] - top - 0.28, fpu[i], fpv[i])
    ink = glyphs(text, F32(0.3), F32(0.42), seed)
    ink = ink * pulse(v[i], top + 0.28, top + 0.7, fpv[i])
    ink_rgb = np.where(rgb.sum(1) > 1.5, F32(0.08), F32(0.95))
    return rgb * F32(0.9) + (ink_rgb[:, None] - rgb * F32(0.9)) * ink[:, None]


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
    dirt = blotches(u, v, fp, _seeded(s.seed, 1), 14.0)
    col = (
        s.colour
        * ((1 + F32(0.1) * fbm(u, v, fp, s.seed, Fractal(1.0, 4))) * (1 - F32(0.2) * dirt))[:, None]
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
    handle = rect(s.tex, length * 0.44, length * 0.44 + 0.14, h * 0.7, h * 0.7 + 0.035)
    col *= (1 - F32(0.6) * np.clip((seams + handle) * side, 0, 1))[:, None]
    col = mix(col, np.array([0.85, 0.85, 0.86], F32), trim * side * F32(0.6))
    sill = pulse(v, -1.0, 0.26, fpv) * (end | side)
    col = mix(col, np.array([0.07, 0.07, 0.08], F32), sill)
    col = mix(col, np.array([0.04, 0.04, 0.04], F32), tyre)
    hub = F32(0.45) + F32(0.25) * value_noise(u * F32(25), v * F32(25), s.seed)
    col = mix(col, np.stack([hub, hub, hub * 1.05], 1), rim)
    # ends: lights, grille, number plate
    is_front = ((f == st.FACE_POS_X) & (front_sign > 0)) | ((f == st.FACE_NEG_X) & (front_sign < 0))
    lamp = (
        rect(s.tex, 0.1, 0.42, h - 0.34, h - 0.14)
        + rect(s.tex, width - 0.42, width - 0.1, h - 0.34, h - 0.14)
    ) * end
    lamp_rgb = np.where(
        is_front[:, None], np.array([0.95, 0.93, 0.82], F32), np.array([0.75, 0.06, 0.05], F32)
    )
    col = mix(col, lamp_rgb, lamp)
    grille = rect(s.tex, 0.5, width - 0.5, h - 0.36, h - 0.16) * end * is_front
    col = mix(col, np.array([0.08, 0.08, 0.09], F32), grille)
    plate = rect(s.tex, width / 2 - 0.26, width / 2 + 0.26, 0.3, 0.42) * end
    if plate.any():
        text = TexCoords(u - width / 2 + 0.24, v - 0.315, fpu, fpv)
        ink = glyphs(text, F32(0.068), F32(0.09), s.seed)
        ink *= pulse(u, width / 2 - 0.24, width / 2 + 0.24, fpu)
        plate_rgb = mix(np.array([0.92, 0.92, 0.90], F32)[None], np.zeros(3, F32)[None], ink)
        col = mix(col, plate_rgb, plate)
    return col


def _car_cabin(s: Surface) -> np.ndarray:
    u, v, fpu, fpv, f = s.u, s.v, s.fpu, s.fpv, s.face
    _, length, width, h = (s.params[:, i] for i in range(4))
    side = (f == st.FACE_NEG_Y) | (f == st.FACE_POS_Y)
    end = (f == st.FACE_NEG_X) | (f == st.FACE_POS_X)
    fp = noise_footprint(fpu, fpv)
    col = s.colour * (1 + F32(0.05) * fbm(u, v, fp, s.seed, Fractal(1.0, 4)))[:, None]
    span = np.where(side, length, width)
    glass = rect(s.tex, 0.09, span - 0.09, 0.06, h - 0.07) * (side | end)
    pillar = pulse(u, length * 0.5 - 0.05, length * 0.5 + 0.05, fpu) * side
    glass = glass * (1 - pillar)
    tone = (
        F32(0.07)
        + F32(0.08) * fbm(u, v, fp, _seeded(s.seed, 3), Fractal(1.6, 3))
        + F32(0.05) * v / h
    )
    col = mix(col, np.stack([tone, tone * 1.04, tone * 1.12], 1), glass)
    return col


def _pavement(s: Surface) -> np.ndarray:
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    fp = noise_footprint(fpu, fpv)
    top = s.face == st.FACE_POS_Z
    slab = F32(0.45) + F32(0.3) * unit(finalise(s.seed))
    # kerb faces use blocks along the street instead of slabs
    su = np.where(top, slab, F32(1.0))
    sv = np.where(top, slab, F32(1.0))
    iu, iv = np.floor(u / su), np.floor(v / sv)
    jitter = unit(hash2(iu.astype(np.int32).view(np.uint32), lattice(iv), s.seed))
    bu, bv = u - iu * su, v - iv * sv
    solid = pulse(bu, 0.006, su - 0.006, fpu) * np.where(top, pulse(bv, 0.006, sv - 0.006, fpv), 1)
    w = aa_weight(su, fp)
    tone = w * ((F32(0.85) + F32(0.3) * jitter) * solid + F32(0.55) * (1 - solid)) + (1 - w) * 0.98
    n = fbm(u, v, fp, s.seed, Fractal(0.5, 7, 0.72))
    specks = blotches(u, v, fp, _seeded(s.seed, 6), 9.0)
    stain = smoothstep(F32(0.15), F32(0.5), fbm(u, v, fp, _seeded(s.seed, 5), Fractal(0.15, 2)))
    shade = tone * (1 + F32(0.35) * n) * (1 - F32(0.25) * stain) * (1 - F32(0.3) * specks)
    kerb = np.where(top, F32(1.0), F32(0.85))
    return s.colour * (shade * kerb)[:, None]


def _metal(s: Surface) -> np.ndarray:
    n = fbm(s.u * F32(4), s.v, np.maximum(s.fpu * 4, s.fpv), s.seed, Fractal(1.5, 4))
    return s.colour * (1 + F32(0.15) * n)[:, None]


def _trunk(s: Surface) -> np.ndarray:
    n = fbm(s.u * F32(5), s.v, np.maximum(s.fpu * 5, s.fpv), s.seed, Fractal(2.0, 5, 0.6))
    return s.colour * (1 + F32(0.35) * n)[:, None]


def _canopy(s: Surface) -> np.ndarray:
    fp = noise_footprint(s.fpu, s.fpv)
    n = fbm(s.u, s.v, fp, s.seed, Fractal(1.2, 7, 0.62))
    holes = smoothstep(F32(0.1), F32(0.45), fbm(s.u, s.v, fp, _seeded(s.seed, 9), Fractal(3.0, 4)))
    hue = fbm(s.u, s.v, fp, _seeded(s.seed, 2), Fractal(0.3, 2))
    tone = (F32(0.9) + F32(0.75) * n) * (1 - F32(0.6) * holes)
    rgb = s.colour * tone[:, None]
    rgb[:, 0] *= 1 + F32(0.3) * hue
    return rgb


def _sign(s: Surface) -> np.ndarray:
    u, v, fpu, fpv = s.u, s.v, s.fpu, s.fpv
    size = s.size[:, 1]
    plate = s.colour
    border = 1 - rect(s.tex, 0.06, size - 0.06, 0.06, size - 0.06)
    text = TexCoords(u - size * 0.3, v - size * 0.25, fpu, fpv)
    ink = glyphs(text, size * 0.4, size * 0.5, s.seed)
    ink *= pulse(u, size * 0.3, size * 0.7, fpu)
    white = np.array([0.93, 0.93, 0.92], F32)
    col = mix(plate, white[None], np.clip(border + ink, 0, 1))
    grey = np.array([0.5, 0.5, 0.52], F32)
    return np.where(s.street[:, None], col, grey[None])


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
