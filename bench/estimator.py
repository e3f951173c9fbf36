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

    python -m bench.estimator [--matcher lk|sift] [--data ../shared/data/kitti_odometry]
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


def run_sequence(root: Path, matcher: str, rng: np.random.Generator) -> dict:
    names = sorted(p.name for p in (root / "image_l").glob("*.png"))
    first = read_image(root / "image_l" / names[0])
    calib = kitti_odometry_calibration(root, (first.shape[1], first.shape[0]))
    reader = RowReader(calib, rectified=True, settings=MatchSettings(matcher=matcher))
    pairs = [(read_image(root / "image_l" / n), read_image(root / "image_r" / n)) for n in names]
    field = RowField.fit(RowData.concat([reader.rows(*pairs[i]) for i in range(10)]))
    K = calib.K_left
    w = calib.width
    tol = np.array([1.0 / K[0, 0], BETA_TOL, 2.0 / w])
    rows_of: dict[tuple[int, int], RowData] = {}
    drifts, seconds, matches = [], [], []
    for j in range(3):
        angles = rng.uniform(-1.5, 1.5, (len(pairs), 3)) * tol
        drifts.append(angles)
        for i in range(10, len(pairs)):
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
            for start in range(10, len(pairs) - k + 1, k):
                # one drift per window: that of its first frame, re-applied to the others
                angles = drifts[j][start]
                if k > 1:
                    H = K @ rotation_xyz(*angles) @ np.linalg.inv(K)
                    data = []
                    for i in range(start, start + k):
                        left, right = pairs[i]
                        warped = cv2.warpPerspective(right, H, (w, calib.height))
                        data.append(reader.rows(left, warped))
                else:
                    data = [rows_of[(j, start)]]
                t0 = time.perf_counter()
                est = estimate(data, calib, reader.rig, reference=field)
                fit_ms.append(1000 * (time.perf_counter() - t0))
                got = np.array([est.drift[n] or np.nan for n in ("alpha", "beta", "gamma")])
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--matcher", default="lk", choices=["lk", "sift"])
    ap.add_argument("--data", type=Path, default=Path("../shared/data/kitti_odometry"))
    ap.add_argument("--out", type=Path, default=Path("bench/estimator_results.json"))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    results = {}
    for seq in ("KITTI_sequence_1", "KITTI_sequence_2"):
        results[seq] = run_sequence(args.data / seq, args.matcher, np.random.default_rng(0))
        print(seq, json.dumps(results[seq], indent=1))
    args.out.write_text(json.dumps({"matcher": args.matcher, **results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
