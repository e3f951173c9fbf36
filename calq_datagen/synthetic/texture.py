"""Noise and anti-aliased pattern primitives of the synthetic textures (pure numpy, float32).

Detail comes from hash-based value noise at several octaves (integer hashing of the lattice,
deterministic per seed) and from box-filtered patterns (pulses, rectangles, glyphs).

Anti-aliasing is analytic: each pixel carries its footprint on the surface along ``u`` and ``v``
(metres); a noise octave fades out as its lattice spacing drops from 4 to 2 footprints, and every
edge of a pattern is box-filtered over the footprint (:func:`pulse`), so distant detail averages
instead of aliasing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

F32 = np.float32
M_A = np.uint32(0x9E3779B1)
M_B = np.uint32(0x85EBCA77)
M_C = np.uint32(0x7FEB352D)
_M_D = np.uint32(0x846CA68B)
_TO_UNIT = F32(1.0 / 2**24)


def finalise(h: np.ndarray) -> np.ndarray:
    """The avalanche step of the hash: a well-mixed uint32 from a uint32 (same shape)."""
    h = h ^ (h >> np.uint32(16))
    h = h * M_C
    h = h ^ (h >> np.uint32(15))
    h = h * _M_D
    return h ^ (h >> np.uint32(16))


def lattice(x: np.ndarray) -> np.ndarray:
    """The integer lattice cell of float coordinates, as a uint32 view of int32."""
    return np.floor(x).astype(np.int32).view(np.uint32)


def hash2(
    ix: np.ndarray | np.uint32, iy: np.ndarray | np.uint32, seed: np.ndarray | np.uint32
) -> np.ndarray:
    """uint32 hash of integer lattice coordinates (uint32 views of int32) and a seed.

    Arithmetic wraps modulo 2**32 (scalar arguments included).
    """
    with np.errstate(over="ignore"):
        return finalise(ix * M_A + iy * M_B + np.asarray(seed, np.uint32))


def unit(h: np.ndarray) -> np.ndarray:
    """A uint32 hash as float32 in [0, 1)."""
    return (h >> np.uint32(8)).astype(F32) * _TO_UNIT


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Smooth value noise in [0, 1) on the integer lattice (x, y float32 lattice coordinates)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = x - fx, y - fy
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    a0 = fx.astype(np.int32).view(np.uint32) * M_A
    b0 = fy.astype(np.int32).view(np.uint32) * M_B + np.asarray(seed, np.uint32)
    a1, b1 = a0 + M_A, b0 + M_B
    v00, v10 = unit(finalise(a0 + b0)), unit(finalise(a1 + b0))
    v01, v11 = unit(finalise(a0 + b1)), unit(finalise(a1 + b1))
    top = v00 + sx * (v10 - v00)
    bottom = v01 + sx * (v11 - v01)
    return top + sy * (bottom - top)


def aa_weight(period_m: np.ndarray | np.floating | float, footprint_m: np.ndarray) -> np.ndarray:
    """1 where a detail of ``period_m`` spans >= 4 footprints, fading to 0 at 2 footprints."""
    return np.clip(period_m / footprint_m * F32(0.5) - F32(1.0), F32(0), F32(1))


def noise_footprint(fpu: np.ndarray, fpv: np.ndarray) -> np.ndarray:
    """The footprint (m) an isotropic noise octave is filtered with, given the two axes' ones.

    The geometric mean, but never under half the larger footprint: at grazing angles octaves
    fade once their lattice spacing is under two samples along the compressed axis, instead of
    blurring the other axis as the larger footprint alone would.
    """
    return np.maximum(np.sqrt(fpu * fpv), F32(0.5) * np.maximum(fpu, fpv))


@dataclass(frozen=True)
class Fractal:
    """The spectrum of a fractal noise: the first octave's lattice frequency (cycles per metre),
    the number of octaves, the amplitude ratio and the frequency ratio between octaves."""

    freq: float
    octaves: int
    gain: float = 0.5
    lacunarity: float = 2.0


def fbm(
    u: np.ndarray,
    v: np.ndarray,
    fp: np.ndarray,
    seed: np.ndarray | np.uint32,
    spectrum: Fractal,
) -> np.ndarray:
    """Zero-mean fractal value noise (about [-1, 1]) with footprint-based octave fading.

    Args:
        u, v: (N,) float32 surface coordinates, metres.
        fp: (N,) float32 footprint of the pixel on the surface, metres.
        seed: (N,) uint32 or scalar seed; each octave uses a derived seed.
        spectrum: the octaves (first lattice frequency in cycles per metre, count, ratios).
    """
    total = np.zeros_like(u)
    amp, norm, f = 1.0, 0.0, float(spectrum.freq)
    seed = np.asarray(seed, np.uint32)
    for o in range(spectrum.octaves):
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
        amp *= spectrum.gain
        f *= spectrum.lacunarity
    return total / F32(norm)


def anchored_fbm(
    x: np.ndarray,
    y: np.ndarray,
    fp: np.ndarray,
    seed: np.uint32,
    anchor_cells: int,
    spectrum: Fractal,
) -> np.ndarray:
    """:func:`fbm` of world coordinates ``x`` given relative to an anchor ``anchor_cells * 64`` m.

    The anchor's offset in lattice cells is split into a whole number (added to the integer
    lattice index) and a fraction (added to the float coordinate), so the texture is continuous
    across anchors and float32 stays precise far along the street. ``x, y, fp`` (N,) float32 m.
    """
    total = np.zeros_like(x)
    amp, norm, f = 1.0, 0.0, float(spectrum.freq)
    for o in range(spectrum.octaves):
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
        amp *= spectrum.gain
        f *= spectrum.lacunarity
    return total / F32(norm)


def _value_noise_offset(tx, ix, y, offset: int, seed: np.uint32) -> np.ndarray:
    fy = np.floor(y)
    ty = y - fy
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    off = np.uint32(offset & 0xFFFFFFFF)
    a0 = (ix.astype(np.int32).view(np.uint32) + off) * M_A
    b0 = fy.astype(np.int32).view(np.uint32) * M_B + seed
    a1, b1 = a0 + M_A, b0 + M_B
    v00, v10 = unit(finalise(a0 + b0)), unit(finalise(a1 + b0))
    v01, v11 = unit(finalise(a0 + b1)), unit(finalise(a1 + b1))
    top = v00 + sx * (v10 - v00)
    bottom = v01 + sx * (v11 - v01)
    return top + sy * (bottom - top)


def blotches(u, v, fp, seed, freq: float) -> np.ndarray:
    """Blotches (coverage in [0, 1]) where value noise of lattice frequency ``freq`` peaks."""
    live = aa_weight(F32(1.0 / freq), fp)
    return smoothstep(F32(0.68), F32(0.76), value_noise(u * F32(freq), v * F32(freq), seed)) * live


# -- box-filtered patterns ----------------------------------------------------------------------


@dataclass(frozen=True)
class TexCoords:
    """Texture coordinates with the pixel footprints along them: ``u, v`` (N,) float32 metres
    on the surface, ``fpu, fpv`` (N,) float32 the pixel's footprint along ``u`` and ``v`` (m)."""

    u: np.ndarray
    v: np.ndarray
    fpu: np.ndarray
    fpv: np.ndarray

    def take(self, idx: np.ndarray) -> TexCoords:
        """The coordinates of the pixels ``idx`` (n,) only."""
        return TexCoords(self.u[idx], self.v[idx], self.fpu[idx], self.fpv[idx])


def ramp(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The box-filtered unit step: 0 for ``x << 0``, 1 for ``x >> 0``, over a footprint ``w``."""
    return np.clip(x / w + F32(0.5), F32(0), F32(1))


def pulse(x: np.ndarray, a, b, w: np.ndarray) -> np.ndarray:
    """Coverage of ``[a, b]`` by a box filter of width ``w`` centred at ``x`` (exact)."""
    return ramp(x - a, w) - ramp(x - b, w)


def rect(t: TexCoords, u0, u1, v0, v1) -> np.ndarray:
    """Box-filtered indicator (N,) of the rectangle ``[u0, u1] x [v0, v1]`` (m) at ``t``."""
    return pulse(t.u, u0, u1, t.fpu) * pulse(t.v, v0, v1, t.fpv)


def smoothstep(e0, e1, x) -> np.ndarray:
    """The cubic Hermite step from 0 at ``e0`` to 1 at ``e1``."""
    t = np.clip((x - e0) / (e1 - e0), F32(0), F32(1))
    return t * t * (3 - 2 * t)


def mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of colours ``a``, ``b`` (N, 3) or (3,) by ``t`` (N,)."""
    return a + (b - a) * t[:, None]


def overlay(col: np.ndarray, cover: np.ndarray, paint: Callable[[np.ndarray], np.ndarray]) -> None:
    """Blend ``paint(idx)`` ((n, 3) or (3,)) over ``col`` (N, 3) where ``cover`` (N,) > 0."""
    idx = np.flatnonzero(cover > 0)
    if idx.size:
        c = col[idx]
        col[idx] = c + (paint(idx) - c) * cover[idx, None]


def glyphs(t: TexCoords, cell_w, cell_h, seed, density: float = 0.5) -> np.ndarray:
    """Blocky random "lettering": 3 x 5 bitmaps per cell; returns the ink coverage (N,).

    ``t.u, t.v`` are measured from the start of the text; each cell of ``cell_w x cell_h``
    metres holds one glyph drawn in its inner 70 %, its bits taken from a hash of the cell and
    seed.
    """
    u, v, fpu, fpv = t.u, t.v, t.fpu, t.fpv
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
