"""The geometric estimator on the real KITTI odometry excerpts (issue [2/7]'s table).

Decided before it was run (the issue's protocol): for each excerpt (``KITTI_sequence_1``,
``_2``), a reference from frames 0-9, then on every later frame 3 rotation-only drifts applied
to the right image as the exact homography ``K dR K^-1`` about the right camera's centre, each
angle uniform within 1.5 times its tolerance (``alpha``: 1 px of rows, ``1 / f``; ``gamma``:
1 px at the image edge, ``2 / W``; ``beta``: 2 % depth, 0.00037 rad), seed 0. Reported: the error
of alpha, beta and gamma (median and p90, degrees) from 1 frame and from windows of 3
consecutive frames with the same drift, the misalignment label's error (p90, px), the verdict's
accuracy at 1 px over windows whose true misalignment is more than 0.1 px from the tolerance,
the match count and the time per frame (matching and fit, this process). Targets (issue):
from 3 frames yaw p90 <= 0.02 deg, alpha and gamma p90 <= 0.01 deg, misalignment p90 <= 0.05 px,
verdict >= 99 %, <= 150 ms per 1241x376 frame on one core.

Added after the first run (so not pre-registered, reported beside it): ``--reference spread``,
a reference from 10 frames spread over the sequence (0, 5, ..., 45) instead of the first 10,
evaluated on the other 41 frames; the first run showed that frames 0-9 of sequence 2 do not
cover the scenes of its later frames.

    python -m bench.estimator [--matcher lk|sift] [--reference first|spread]
        [--data ../shared/data/kitti_odometry]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from calq_check.estimate import estimate
from calq_check.geometric import RowData, RowField
from calq_check.matching import MatchSettings
from calq_check.reference import RowReader
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance, rotation_xyz
from calq_datagen.geometry.harm import RectifiedRig, harm_labels

BETA_TOL = 0.00037
WINDOW = 3
ANGLES = ("alpha", "beta", "gamma")


def kitti_odometry_calibration(root: Path, size: tuple[int, int]) -> StereoCalibration:
    P = np.loadtxt(root / "calib.txt").reshape(2, 3, 4)
    K = P[0][:, :3]
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=P[1][:, :3],
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([P[1][0, 3] / K[0, 0], 0.0, 0.0]),
        image_size=size,
        distortion_model="radtan",
        source=str(root / "calib.txt"),
    )


def _true_misalignment(calib: StereoCalibration, reader: RowReader, d: np.ndarray) -> float:
    w, h = calib.image_size
    rig = RectifiedRig.of(reader.rig.rect, apply_disturbance(calib, d))
    return harm_labels(rig, Crop(0, 0, w, h)).misalignment_px


def _drift(angles: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """The drift of a rotation about the right camera's centre: ``t = -(I - dR) T``."""
    dR = rotation_xyz(*angles)
    t = -(np.eye(3) - dR) @ np.asarray(calib.T_right_left)
    return np.array([*t, *angles])


REFERENCES = {"first": list(range(10)), "spread": list(range(0, 50, 5))}


def run_sequence(root: Path, matcher: str, reference: str, rng: np.random.Generator) -> dict:
    names = sorted(p.name for p in (root / "image_l").glob("*.png"))
    first = read_image(root / "image_l" / names[0])
    calib = kitti_odometry_calibration(root, (first.shape[1], first.shape[0]))
    reader = RowReader(calib, rectified=True, settings=MatchSettings(matcher=matcher))
    pairs = [(read_image(root / "image_l" / n), read_image(root / "image_r" / n)) for n in names]
    ref = REFERENCES[reference]
    field = RowField.fit(RowData.concat([reader.rows(*pairs[i]) for i in ref]))
    evaluated = [i for i in range(len(pairs)) if i not in ref]
    K = calib.K_left
    w = calib.width
    tol = np.array([1.0 / K[0, 0], BETA_TOL, 2.0 / w])
    rows_of: dict[tuple[int, int], RowData] = {}
    drifts, seconds, matches = [], [], []
    for j in range(3):
        angles = rng.uniform(-1.5, 1.5, (len(pairs), 3)) * tol
        drifts.append(angles)
        for i in evaluated:
            H = K @ rotation_xyz(*angles[i]) @ np.linalg.inv(K)
            left, right = pairs[i]
            warped = cv2.warpPerspective(right, H, (w, calib.height), flags=cv2.INTER_LINEAR)
            t0 = time.perf_counter()
            rows_of[(j, i)] = reader.rows(left, warped)
            seconds.append(time.perf_counter() - t0)
            matches.append(len(rows_of[(j, i)]))
    out: dict = {
        "frames": len(pairs),
        "matches_median": float(np.median(matches)),
        "ms_per_frame_matching": 1000 * float(np.median(seconds)),
    }
    for k in (1, WINDOW):
        errs, mis_err, right_verdicts, fit_ms = [], [], [], []
        for j in range(3):
            for c in range(0, len(evaluated) - k + 1, k):
                window = evaluated[c : c + k]
                start = window[0]
                # one drift per window: that of its first frame, re-applied to the others
                angles = drifts[j][start]
                if k > 1:
                    H = K @ rotation_xyz(*angles) @ np.linalg.inv(K)
                    data = []
                    for i in window:
                        left, right = pairs[i]
                        warped = cv2.warpPerspective(right, H, (w, calib.height))
                        data.append(reader.rows(left, warped))
                else:
                    data = [rows_of[(j, start)]]
                t0 = time.perf_counter()
                est = estimate(data, calib, reader.rig, reference=field)
                fit_ms.append(1000 * (time.perf_counter() - t0))
                got = np.array([np.nan if est.drift[n] is None else est.drift[n] for n in ANGLES])
                errs.append(np.degrees(np.abs(got - angles)))
                true_mis = _true_misalignment(calib, reader, _drift(angles, calib))
                label = est.labels["misalignment_px"]
                mis_err.append(abs(label.value - true_mis) if label else np.nan)
                if abs(true_mis - 1.0) > 0.1:
                    said = label is not None and label.value > 1.0
                    right_verdicts.append(said == (true_mis > 1.0))
        e = np.array(errs)
        out[f"from_{k}"] = {
            "windows": len(e),
            **{
                f"{n}_deg_{q}": float(np.nanpercentile(e[:, c], p))
                for c, n in enumerate(("alpha", "beta", "gamma"))
                for q, p in (("median", 50), ("p90", 90))
            },
            "misalignment_err_p90_px": float(np.nanpercentile(mis_err, 90)),
            "misalignment_err_median_px": float(np.nanmedian(mis_err)),
            "verdict_accuracy": float(np.mean(right_verdicts)),
            "verdict_windows": len(right_verdicts),
            "ms_fit_and_labels": float(np.median(fit_ms)),
        }
    return out


def sigma_scale(seed: int = 1, draws: int = 50) -> dict:
    """The median ``|error| / sigma`` over the five parameters on the synthetic street of
    ``seed`` (drifts uniform within 1.5 tolerance-derived ``d_thr``, a reference of 10 frames,
    696x256), divided by 0.6745 (a normal's median ``|z|``): the factor that makes the sigmas
    honest on that calibration set. Run with ``SIGMA_SCALE = 1``."""
    from calq_check import estimate as est_mod
    from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

    assert est_mod.SIGMA_SCALE == 1.0, "measure with SIGMA_SCALE = 1"
    calib = scale_calibration(default_calibration(), (696, 256))
    renderer = StereoRenderer(calib, seed=seed)
    reader = RowReader(calib)
    field = RowField.fit(
        RowData.concat([reader.rows(*renderer.render_pair(i)) for i in range(0, 30, 3)])
    )
    thr = np.array([0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495])
    rng = np.random.default_rng(seed)
    z = []
    for j in range(draws):
        d = rng.uniform(-1.5, 1.5, 6) * thr
        d[0] = 0.0
        i = 40 + 2 * j
        rows = reader.rows(renderer.render(i), renderer.drifted(d).render(i, "right"))
        e = estimate([rows], calib, reader.rig, reference=field)
        truth = dict(zip(("alpha", "beta", "gamma", "t_y", "t_z"), d[[3, 4, 5, 1, 2]], strict=True))
        z.append([abs((e.drift[k] or 0.0) - t) / (e.sigma[k] or 1.0) for k, t in truth.items()])
    med = np.median(np.array(z), axis=0)
    return {"median_abs_z": med.tolist(), "sigma_scale": float(np.median(med) / 0.6745)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--matcher", default="lk", choices=["lk", "sift"])
    ap.add_argument("--reference", default="first", choices=sorted(REFERENCES))
    ap.add_argument("--data", type=Path, default=Path("../shared/data/kitti_odometry"))
    ap.add_argument("--out", type=Path, default=Path("bench/estimator_results.json"))
    ap.add_argument("--sigma-scale", action="store_true", help="Measure SIGMA_SCALE and stop.")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.sigma_scale:
        print(json.dumps(sigma_scale()))
        return
    results = {}
    for seq in ("KITTI_sequence_1", "KITTI_sequence_2"):
        results[seq] = run_sequence(
            args.data / seq, args.matcher, args.reference, np.random.default_rng(0)
        )
        print(seq, json.dumps(results[seq], indent=1))
    doc = {"matcher": args.matcher, "reference": args.reference, **results}
    args.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
