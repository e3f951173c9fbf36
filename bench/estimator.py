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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calq_check.estimate import estimate
from calq_check.geometric import PARAMETERS, RowData, RowField, reference_field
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


@dataclass
class _Sequence:
    """One excerpt read for the run: its rig, pairs, reference and evaluated frames."""

    calib: StereoCalibration
    reader: RowReader
    pairs: list[tuple[np.ndarray, np.ndarray]]
    field: RowField
    evaluated: list[int]

    @classmethod
    def load(cls, root: Path, matcher: str, reference: str) -> _Sequence:
        names = sorted(p.name for p in (root / "image_l").glob("*.png"))
        pairs = [
            (read_image(root / "image_l" / n), read_image(root / "image_r" / n)) for n in names
        ]
        calib = kitti_odometry_calibration(root, (pairs[0][0].shape[1], pairs[0][0].shape[0]))
        reader = RowReader(calib, rectified=True, settings=MatchSettings(matcher=matcher))
        ref = REFERENCES[reference]
        field = reference_field([reader.rows(*pairs[i]) for i in ref], reader.rig)
        evaluated = [i for i in range(len(pairs)) if i not in ref]
        return cls(calib, reader, pairs, field, evaluated)

    def drifted_rows(self, i: int, angles: np.ndarray) -> RowData:
        """Frame ``i``'s rows with the right image rotated by ``angles`` (exact homography)."""
        K = self.calib.K_left
        H = K @ rotation_xyz(*angles) @ np.linalg.inv(K)
        left, right = self.pairs[i]
        size = (self.calib.width, self.calib.height)
        return self.reader.rows(left, cv2.warpPerspective(right, H, size, flags=cv2.INTER_LINEAR))


def _undrifted(seq: _Sequence) -> dict:
    """The evaluated frames as they are: the rig's own misalignment without a reference, and
    with it the share of frames whose every angle lies within 2 sigma of zero."""
    own, within = [], []
    for i in seq.evaluated:
        rows = seq.reader.rows(*seq.pairs[i])
        plain = estimate([rows], seq.calib, seq.reader.rig)
        if plain.labels["misalignment_px"] is not None:
            own.append(plain.labels["misalignment_px"].value)
        e = estimate([rows], seq.calib, seq.reader.rig, reference=seq.field)
        within.append([abs(e.drift[n] or 0.0) <= 2 * (e.sigma[n] or 0.0) for n in ANGLES])
    w = np.array(within)
    return {
        "own_misalignment_px_median": float(np.median(own)),
        "within_2_sigma_of_zero": dict(zip(ANGLES, w.mean(axis=0).tolist(), strict=True)),
        "all_angles_within_2_sigma": float(np.mean(w.all(axis=1))),
    }


def _window_stats(seq: _Sequence, drifts: list[np.ndarray], k: int) -> dict:
    """Errors over windows of ``k`` evaluated frames, one drift each (its first frame's)."""
    errs, mis_err, right, fit_ms, z = [], [], [], [], []
    for angles_of in drifts:
        for c in range(0, len(seq.evaluated) - k + 1, k):
            window = seq.evaluated[c : c + k]
            angles = angles_of[window[0]]
            data = [seq.drifted_rows(i, angles) for i in window]
            t0 = time.perf_counter()
            est = estimate(data, seq.calib, seq.reader.rig, reference=seq.field)
            fit_ms.append(1000 * (time.perf_counter() - t0))
            got = np.array([np.nan if est.drift[n] is None else est.drift[n] for n in ANGLES])
            errs.append(np.degrees(np.abs(got - angles)))
            z.append(np.abs(got - angles) / np.array([est.sigma[n] or np.nan for n in ANGLES]))
            true_mis = _true_misalignment(seq.calib, seq.reader, _drift(angles, seq.calib))
            label = est.labels["misalignment_px"]
            mis_err.append(abs(label.value - true_mis) if label else np.nan)
            if abs(true_mis - 1.0) > 0.1:
                right.append((label is not None and label.value > 1.0) == (true_mis > 1.0))
    e = np.array(errs)
    return {
        "windows": len(e),
        **{
            f"{n}_deg_{q}": float(np.nanpercentile(e[:, c], p))
            for c, n in enumerate(ANGLES)
            for q, p in (("median", 50), ("p90", 90))
        },
        "misalignment_err_p90_px": float(np.nanpercentile(mis_err, 90)),
        "misalignment_err_median_px": float(np.nanmedian(mis_err)),
        "within_2_sigma": dict(
            zip(ANGLES, np.mean(np.array(z) <= 2.0, axis=0).tolist(), strict=True)
        ),
        "verdict_accuracy": float(np.mean(right)),
        "verdict_windows": len(right),
        "ms_fit_and_labels": float(np.median(fit_ms)),
    }


def _timing(seq: _Sequence, frames: int = 20) -> dict:
    """Median wall time of one whole estimate of one frame (matching, fit and labels) in this
    process, with OpenCV on one thread."""
    ms = []
    for i in seq.evaluated[:frames]:
        t0 = time.perf_counter()
        estimate([seq.reader.rows(*seq.pairs[i])], seq.calib, seq.reader.rig, reference=seq.field)
        ms.append(1000 * (time.perf_counter() - t0))
    return {"ms_per_frame_total": float(np.median(ms))}


def run_sequence(root: Path, matcher: str, reference: str, rng: np.random.Generator) -> dict:
    seq = _Sequence.load(root, matcher, reference)
    tol = np.array([1.0 / seq.calib.K_left[0, 0], BETA_TOL, 2.0 / seq.calib.width])
    drifts = [rng.uniform(-1.5, 1.5, (len(seq.pairs), 3)) * tol for _ in range(3)]
    out: dict = {"frames": len(seq.pairs), "reference_frames": REFERENCES[reference]}
    out.update(_timing(seq))
    out["matches_median"] = float(
        np.median([len(seq.reader.rows(*seq.pairs[i])) for i in seq.evaluated])
    )
    out["undrifted"] = _undrifted(seq)
    for k in (1, WINDOW):
        out[f"from_{k}"] = _window_stats(seq, drifts, k)
    return out


def synthetic_drifts(seed: int, draws: int = 50) -> dict:
    """All five parameters drifted at once on the synthetic street of ``seed`` (uniform within
    1.5 tolerance-derived ``d_thr``, a reference of 10 of its frames, 696x256, exact depth):
    per parameter the error (median, p90; radians and metres), the share within 2 sigma and
    the median ``|error| / sigma``; the misalignment label's error (p90, px)."""
    from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

    calib = scale_calibration(default_calibration(), (696, 256))
    renderer = StereoRenderer(calib, seed=seed)
    reader = RowReader(calib)
    field = RowField.fit(
        RowData.concat([reader.rows(*renderer.render_pair(i)) for i in range(0, 30, 3)])
    )
    thr = np.array([0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495])
    rng = np.random.default_rng(seed)
    err, z, mis = [], [], []
    w, h = calib.image_size
    for j in range(draws):
        d = rng.uniform(-1.5, 1.5, 6) * thr
        d[0] = 0.0
        i = 40 + 2 * j
        rows = reader.rows(renderer.render(i), renderer.drifted(d).render(i, "right"))
        e = estimate([rows], calib, reader.rig, reference=field)
        truth = d[[3, 4, 5, 1, 2]]
        got = np.array([e.drift[k] or 0.0 for k in PARAMETERS])
        err.append(np.abs(got - truth))
        z.append(np.abs(got - truth) / np.array([e.sigma[k] or np.nan for k in PARAMETERS]))
        true = RectifiedRig.of(reader.rig.rect, apply_disturbance(calib, d))
        label = e.labels["misalignment_px"]
        if label is not None:
            mis.append(abs(label.value - harm_labels(true, Crop(0, 0, w, h)).misalignment_px))
    e_, z_ = np.array(err), np.array(z)
    return {
        "seed": seed,
        "draws": draws,
        "error_median": dict(zip(PARAMETERS, np.median(e_, axis=0).tolist(), strict=True)),
        "error_p90": dict(zip(PARAMETERS, np.percentile(e_, 90, axis=0).tolist(), strict=True)),
        "within_2_sigma": dict(zip(PARAMETERS, np.mean(z_ <= 2, axis=0).tolist(), strict=True)),
        "median_abs_z": dict(zip(PARAMETERS, np.median(z_, axis=0).tolist(), strict=True)),
        "misalignment_err_p90_px": float(np.percentile(mis, 90)),
    }


def sigma_scale(seed: int = 1, draws: int = 50) -> dict:
    """The median ``|error| / sigma`` over the five parameters on the synthetic street of
    ``seed`` (:func:`synthetic_drifts`), divided by 0.6745 (a normal's median ``|z|``): the
    factor that makes the sigmas honest on that calibration set. Run with ``SIGMA_SCALE = 1``."""
    from calq_check import estimate as est_mod

    assert est_mod.SIGMA_SCALE == 1.0, "measure with SIGMA_SCALE = 1"
    res = synthetic_drifts(seed, draws)
    med = np.median(list(res["median_abs_z"].values()))
    return {"median_abs_z": res["median_abs_z"], "sigma_scale": float(med / 0.6745)}


DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_odometry"
SEQUENCES = ("KITTI_sequence_1", "KITTI_sequence_2")
# (matcher, reference, sequences) of the ``make bench`` section; --quick runs the first row on
# sequence 1 only
RUNS = (("lk", "first", SEQUENCES), ("lk", "spread", SEQUENCES), ("sift", "first", SEQUENCES[:1]))


def bench_estimator(quick: bool, tmp: Path) -> dict:
    """The ``make bench`` section: :data:`RUNS` on the shared excerpts (none when absent)."""
    if not DATA.is_dir():
        return {"skipped": f"no KITTI odometry excerpts at {DATA}"}
    from bench.run import machine

    cv2.setNumThreads(1)
    runs = RUNS[:1] if quick else RUNS
    out: dict = {"machine": machine(), "runs": []}
    for matcher, reference, sequences in runs:
        for name in sequences[:1] if quick else sequences:
            res = run_sequence(DATA / name, matcher, reference, np.random.default_rng(0))
            out["runs"].append(
                {"matcher": matcher, "reference": reference, "sequence": name, **res}
            )
    out["synthetic"] = synthetic_drifts(seed=0, draws=10 if quick else 50)
    return out


def markdown(res: dict | None) -> list[str]:
    """BENCHMARKS section 7 from :func:`bench_estimator`'s result."""
    head = "## 7. The geometric estimator on real KITTI odometry frames (issue [2/7])"
    if not res or "runs" not in res:
        return [head, "", (res or {}).get("skipped", "not run"), ""]
    m = res["machine"]
    lines = [
        head,
        "",
        (__doc__ or "").split("\n\n")[1].replace("\n", " "),
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores. Angles in degrees (p90 of the absolute "
        "error), `mis`: the misalignment label's error (p90, px), `2 sigma`: the share of "
        "windows whose alpha / beta / gamma error lies within 2 sigma, `verdict`: right at "
        "1 px (windows more than 0.1 px from it). `own`: the rig's own misalignment without "
        "a reference (median over the undrifted frames, px); `zero`: undrifted frames with "
        "all three angles within 2 sigma of zero.",
        "",
        "| matcher | reference | seq | frames | alpha | yaw | gamma | mis | 2 sigma | verdict "
        "| own | zero | ms/frame |",
        "|---|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in res["runs"]:
        for k in (1, WINDOW):
            w = r[f"from_{k}"]
            cover = " / ".join(f"{w['within_2_sigma'][n]:.2f}" for n in ANGLES)
            lines.append(
                f"| {r['matcher']} | {r['reference']} | {r['sequence'][-1]} | {k} | "
                f"{w['alpha_deg_p90']:.4f} | {w['beta_deg_p90']:.4f} | {w['gamma_deg_p90']:.4f} | "
                f"{w['misalignment_err_p90_px']:.3f} | {cover} | "
                f"{100 * w['verdict_accuracy']:.1f} % | "
                f"{r['undrifted']['own_misalignment_px_median']:.3f} | "
                f"{r['undrifted']['all_angles_within_2_sigma']:.2f} | "
                f"{r['ms_per_frame_total']:.0f} |"
            )
    syn = res.get("synthetic")
    if syn:
        lines += [
            "",
            f"The synthetic street (seed {syn['seed']}, {syn['draws']} drifts of all five "
            "parameters at once within 1.5 tolerance-derived d_thr, one frame each, 696x256, "
            "reference of 10 frames; the sigma scale was measured on seed 1): error median / "
            "p90 (mrad; mm for t_y, t_z), share within 2 sigma.",
            "",
            "| | alpha | beta | gamma | t_y | t_z |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for key, scale in (("error_median", 1000), ("error_p90", 1000), ("within_2_sigma", 1)):
            cells = " | ".join(f"{syn[key][n] * scale:.3g}" for n in PARAMETERS)
            lines.append(f"| {key.replace('_', ' ')} | {cells} |")
        lines += ["", f"Misalignment label error p90: {syn['misalignment_err_p90_px']:.3f} px."]
    return [*lines, "", "Command: `make bench` (or `python -m bench.run --only estimator`).", ""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--matcher", default="lk", choices=["lk", "sift"])
    ap.add_argument("--reference", default="first", choices=sorted(REFERENCES))
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("bench/estimator_results.json"))
    ap.add_argument("--sigma-scale", action="store_true", help="Measure SIGMA_SCALE and stop.")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.sigma_scale:
        print(json.dumps(sigma_scale()))
        return
    results = {}
    for seq in SEQUENCES:
        results[seq] = run_sequence(
            args.data / seq, args.matcher, args.reference, np.random.default_rng(0)
        )
        print(seq, json.dumps(results[seq], indent=1))
    doc = {"matcher": args.matcher, "reference": args.reference, **results}
    args.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
