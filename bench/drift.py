"""Section 5b (issues 14 and 15): the drift geometry against the direct render of the drifted
rig (the oracle), and the per-sample cost of drift and paper samples and of the harm labels.

The oracle: synthetic frames at the default raw size (1392x512) cut to the synthetic default's
output size (696x256); for each drift, the warped drift sample's right image against the stored
rectification of the right image the renderer draws through the truly drifted rig, with the
exact (rendered) and the SGBM-estimated depth. Mean absolute difference (grey levels) and the
share of pixels within 2 grey levels.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

DRIFTS = {
    "pure alpha 0.05": [0.0, 0.0, 0.0, 0.05, 0.0, 0.0],
    "mixed (0.06, -0.05, 0.04, 0.03, -0.06, 0.05)": [0.06, -0.05, 0.04, 0.03, -0.06, 0.05],
    "translation 0.075 in x, y, z": [0.075, 0.075, 0.075, 0.0, 0.0, 0.0],
}
FRAMES = (10, 40)
OUTPUT = (696, 256)


def _oracle() -> list[dict[str, Any]]:
    from calq_datagen.geometry.depth import estimate_inverse_depth
    from calq_datagen.geometry.drift_sample import make_drift_sample, plan_drift
    from calq_datagen.geometry.rectify import RectificationSpec
    from calq_datagen.run.drift import stored_depth_model
    from calq_datagen.synthetic import StereoRenderer, default_calibration
    from calq_datagen.synthetic.depthmap import quantize_inverse_depth

    calib = default_calibration()
    renderer = StereoRenderer(calib, 0)
    dplan = plan_drift(calib, RectificationSpec(OUTPUT), 0.05, 1.5)
    frames = []
    for i in FRAMES:
        left, right = renderer.render_pair(i)
        exact = quantize_inverse_depth(renderer.inverse_depth(i, "right"))
        sgbm = estimate_inverse_depth(left, right, stored_depth_model(calib))
        frames.append((i, left, right, {"exact": exact, "sgbm": sgbm}))
    rows = []
    for name, d in DRIFTS.items():
        dv = np.asarray(d)
        for depth in ("exact", "sgbm"):
            diffs = []
            for i, left, right, inv in frames:
                truth = dplan.plan.apply(left, renderer.drifted(dv).render(i, "right")).right
                warped = make_drift_sample(dplan, left, right, dv, inv[depth]).right
                diffs.append(np.abs(warped.astype(float) - truth).ravel())
            diff = np.concatenate(diffs)
            rows.append(
                {
                    "drift": name,
                    "depth": depth,
                    "mad": float(diff.mean()),
                    "within2": float((diff <= 2).mean()),
                }
            )
    return rows


def _cost_ms() -> dict[str, float]:
    """CPU milliseconds per sample (best of three rounds of 40): paper, drift, harm labels."""
    from calq_datagen.geometry.disturbance import sample_disturbance
    from calq_datagen.geometry.drift_sample import drift_rig, make_drift_sample, plan_drift
    from calq_datagen.geometry.harm import harm_labels
    from calq_datagen.geometry.rectify import RectificationSpec
    from calq_datagen.geometry.sample import FrameContext, make_sample
    from calq_datagen.synthetic import StereoRenderer, default_calibration

    calib = default_calibration()
    spec = RectificationSpec(OUTPUT)
    renderer = StereoRenderer(calib, 0)
    left, right = renderer.render_pair(10)
    inv = renderer.inverse_depth(10, "right")
    dplan = plan_drift(calib, spec, 0.05, 1.5)
    rng = np.random.default_rng(0)
    ds = [sample_disturbance(rng, 0.05) for _ in range(40)]
    rig = drift_rig(calib, dplan.rectification, ds[0])

    def per_sample(make: Any) -> float:
        best = np.inf
        for _ in range(3):
            cache: dict = {}
            t0 = time.process_time()
            for d in ds:
                make(d, cache)
            best = min(best, (time.process_time() - t0) / len(ds))
        return best * 1e3

    return {
        "paper_ms": per_sample(
            lambda d, c: make_sample(left, right, calib, d, 0.05, spec, FrameContext(c))
        ),
        "drift_ms": per_sample(lambda d, c: make_drift_sample(dplan, left, right, d, inv, c)),
        "harm_ms": per_sample(lambda d, c: harm_labels(rig, dplan.crop)),
    }


def bench_drift(quick: bool, tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"cost": _cost_ms()}
    if not quick:
        out["oracle"] = _oracle()
    print(f"  drift: {out}", file=sys.stderr)
    return out
