"""Section 5 (smaller figures the issues name): the crop search, synthetic rendering, and the
31-step sweep on a KITTI pair."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import KITTI_ROOT, best_of


def _crop_ms() -> float:
    """Milliseconds of one validity crop search at 1392x512 (both masks)."""
    from calq_datagen.geometry.crop import largest_common_rect
    from calq_datagen.geometry.disturbance import apply_disturbance
    from calq_datagen.geometry.maps import rectification_maps, validity_mask
    from calq_datagen.geometry.transforms import stereo_rectify
    from calq_datagen.synthetic import default_calibration

    calib = default_calibration()
    d = np.array([0.02, -0.03, 0.04, 0.05, -0.04, 0.03])
    dc = apply_disturbance(calib, d)
    rect = stereo_rectify(dc)
    (ml, mr) = rectification_maps(dc, rect)
    masks = (validity_mask(*ml, calib.image_size), validity_mask(*mr, calib.image_size))
    reps = 20

    def crop_once() -> float:
        t0 = time.perf_counter()
        for _ in range(reps):
            largest_common_rect(masks[0], masks[1], calib.image_size)
        return (time.perf_counter() - t0) / reps

    return best_of(crop_once) * 1e3


def _render_pair_s() -> float:
    """Seconds of rendering one synthetic 1392x512 pair, the scene and rays already built."""
    from calq_datagen.synthetic import StereoRenderer, default_calibration

    renderer = StereoRenderer(default_calibration(), seed=0)
    renderer.render_pair(0)  # rays and scene built once, as in a sequence render

    def render_once() -> float:
        t0 = time.perf_counter()
        renderer.render_pair(3)
        return time.perf_counter() - t0

    return best_of(render_once, 2)


def _sweep31_kitti() -> dict[str, float]:
    """Wall and CPU seconds of a 31-step sweep on KITTI 0048 frame 5, 2 workers."""
    from calq_common.images import read_image
    from calq_datagen.analysis.sweep import SweepSpec, sweep
    from calq_datagen.formats import load_calibration

    date = KITTI_ROOT / "2011_09_26"
    drive = date / "2011_09_26_drive_0048_extract"
    kc = load_calibration(date / "calib_cam_to_cam.txt")
    left = read_image(drive / "image_02" / "data" / "0000000005.png")
    right = read_image(drive / "image_03" / "data" / "0000000005.png")
    result = sweep(left, right, kc, 0.05, SweepSpec(steps=31, range_factor=1.5), workers=2)
    return {"sweep31_kitti_s": result.seconds, "sweep31_kitti_cpu_s": result.cpu_seconds}


def bench_misc(quick: bool, tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"crop_ms": _crop_ms(), "render_pair_s": _render_pair_s()}
    if KITTI_ROOT.is_dir() and not quick:
        out.update(_sweep31_kitti())
    print(f"  misc: {out}", file=sys.stderr)
    return out
