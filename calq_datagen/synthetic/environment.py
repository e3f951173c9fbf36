"""The world-space surroundings of the synthetic street: ground, sky, sun light and haze.

The ground is textured in world ``(x, y)`` (m), the sky by the viewing direction; both are pure
functions of the world, so both cameras of the rig and all frames see the same scene.
"""

from __future__ import annotations

import numpy as np

from calq_datagen.synthetic.texture import (
    F32,
    M_A,
    Fractal,
    aa_weight,
    anchored_fbm,
    blotches,
    fbm,
    finalise,
    hash2,
    mix,
    noise_footprint,
    pulse,
    ramp,
    smoothstep,
    unit,
)

HAZE = np.array([0.78, 0.81, 0.86], F32)
ZENITH = np.array([0.33, 0.52, 0.82], F32)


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
    asphalt = anchored_fbm(x, y, fp, seed, x_anchor_cells, Fractal(0.5, 7, 0.75))
    patches = anchored_fbm(x, y, fp, seed + np.uint32(101), x_anchor_cells, Fractal(0.03, 2, 0.5))
    repair = smoothstep(F32(0.18), F32(0.24), patches)
    lines = anchored_fbm(x, y, fp, seed + np.uint32(202), x_anchor_cells, Fractal(0.12, 2, 0.5))
    tar = pulse(lines, F32(-0.015), F32(0.015), F32(0.5) * fp + F32(0.004))
    spots = blotches(x, y, fp, seed + np.uint32(303), 4.0)
    specks = blotches(x, y, fp, seed + np.uint32(404), 12.0)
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
    col = mix(col, np.array([0.86, 0.86, 0.82], F32), paint)
    # manhole covers: at most one per 16 m of street (the anchor is a multiple of 16 m)
    cell = np.floor(x / F32(16.0))
    ci = cell.astype(np.int32) + np.int32(x_anchor_cells * 4)
    h = hash2(ci.view(np.uint32), np.zeros(ci.shape, np.uint32), seed + np.uint32(55))
    cx = cell * F32(16.0) + F32(3.0) + F32(10.0) * unit(finalise(h))
    cy = (unit(finalise(h + M_A)) - F32(0.5)) * F32(2 * (w_r - 1.5))
    r = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    present = unit(h) < 0.55
    disc = ramp(F32(0.32) - r, fp) * present
    grid = pulse(np.mod((x - cx) * F32(12.5), F32(1)), 0.0, 0.35, fpx * 12.5) * aa_weight(
        F32(0.08), fp
    )
    ring = pulse(r, 0.27, 0.32, fp)
    lid = F32(0.16) + F32(0.08) * grid + F32(0.1) * ring
    col = mix(col, np.stack([lid, lid, lid], 1), disc)
    return col


def sky(d: np.ndarray, pixel_angle: np.ndarray, seed: np.uint32) -> np.ndarray:
    """Sky colour (N, 3) for world directions ``d`` (3, N): a gradient and soft clouds.

    Clouds live on a plane 1 km up and are seen at infinity (the same for both cameras).
    """
    up = np.maximum(d[2], F32(0))
    col = mix(HAZE[None], ZENITH[None], smoothstep(F32(0.0), F32(0.55), up))
    hi = np.flatnonzero(up > 0.03)
    if hi.size:
        z = up[hi]
        cx, cy = d[0][hi] / z * F32(1000), d[1][hi] / z * F32(1000)
        fp = pixel_angle[hi] * F32(1000) / (z * z)
        n = fbm(cx, cy, fp, seed, Fractal(1 / 900.0, 5, 0.55))
        cover = smoothstep(F32(0.0), F32(0.45), n) * smoothstep(F32(0.03), F32(0.2), z)
        cloud = np.array([0.93, 0.94, 0.96], F32) * (F32(0.85) + F32(0.15) * n)[:, None]
        col[hi] = mix(col[hi], cloud, cover)
    return col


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
