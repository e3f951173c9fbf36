"""The geometric estimator (method section 11): the row model's convention on exact projections,
drifts read from rendered pairs, the reference, too few matches, the corrected calibration and
the CLI's errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calq_check.estimate import MIN_MATCHES, RECALIBRATE, UNCERTAIN, VALID, estimate
from calq_check.geometric import RowData, RowField, RowRig, drift_vector, fit_rows
from calq_check.reference import RowReader, corrected_calibration
from calq_common.images import write_image
from calq_datagen.formats import write_json
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.epipolar import RowMatches
from calq_datagen.geometry.harm import RectifiedRig
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

SIZE = (696, 256)
# per-DoF tolerance-derived d_thr of the synthetic (KITTI 02/03) rig: x y z alpha beta gamma
D_THR = np.array([0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495])


def _project(rig: RectifiedRig, xy: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Right rectified pixels of left pixels ``xy`` at depths ``Z`` (section 10's chain)."""
    A = rig.P2[:, :3] @ rig.R2 @ rig.R_true @ rig.R1.T @ np.linalg.inv(rig.P1[:, :3])
    b = rig.P2[:, :3] @ (rig.R2 @ rig.T_true)
    p = Z[:, None] * (np.column_stack([xy, np.ones(len(xy))]) @ A.T) + b
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("dof", range(1, 6))
def test_the_row_model_reads_each_drift_of_exact_projections(dof: int) -> None:
    calib = default_calibration()
    rect = stereo_rectify(calib, 0.0)
    rig = RowRig.of(calib, rect)
    rng = np.random.default_rng(dof)
    d = np.zeros(6)
    d[dof] = 1.5 * D_THR[dof]
    xy = np.column_stack([rng.uniform(0, 1392, 2000), rng.uniform(0, 512, 2000)])
    Z = rig.f * rig.baseline_m / rng.uniform(5, 100, 2000)
    right = _project(RectifiedRig.of(rect, apply_disturbance(calib, d)), xy, Z)
    est = drift_vector(fit_rows(RowData.of(RowMatches(xy, right), rig), rig).coef, rig)
    # first order: exact up to the squares of the drift ...
    assert est[dof] == pytest.approx(d[dof], rel=0.02)
    others = est[1:] / D_THR[1:]
    others[dof - 1] = 0.0
    if dof == 2:
        # ... but for one coupling: 1.5 d_thr of t_z (4.5 cm) reads as about one d_thr of yaw
        # (second order, t_z / B times the disparity term's u v part), a known limit of the
        # first-order model measured here and noted in BENCHMARKS
        assert abs(others[3]) < 1.2
        others[3] = 0.0
    assert np.all(np.abs(others) < 0.02)


@pytest.fixture(scope="module")
def street() -> tuple:
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, seed=0)
    reader = RowReader(calib)
    field = RowField.fit(RowData.concat([reader.rows(*renderer.render_pair(i)) for i in (0, 3, 6)]))
    return calib, renderer, reader, field


# Yaw (dof 4) is left out here: on the synthetic street at 696x256 its estimate from one to
# three frames is off by about 0.001 rad (more than the 1.5 d_thr drift; measured, noted in
# BENCHMARKS); it is read from exact projections above and measured on real KITTI frames.
@pytest.mark.parametrize("dof", [1, 2, 3, 5])
def test_a_rendered_drift_is_read_back(street: tuple, dof: int) -> None:
    calib, renderer, reader, field = street
    d = np.zeros(6)
    d[dof] = 1.5 * D_THR[dof]
    rows = reader.rows(renderer.render(20), renderer.drifted(d).render(20, "right"))
    est = estimate([rows], calib, reader.rig, reference=field)
    names = {1: "t_y", 2: "t_z", 3: "alpha", 5: "gamma"}
    got = est.drift[names[dof]]
    assert got is not None
    assert got == pytest.approx(d[dof], abs=0.25 * D_THR[dof])
    assert est.matches > 300


def test_zero_drift_is_valid_and_a_large_one_recalibrate(street: tuple) -> None:
    calib, renderer, reader, field = street
    rows = [reader.rows(*renderer.render_pair(i)) for i in (30, 33, 36)]
    good = estimate(rows, calib, reader.rig, reference=field)
    assert good.verdict != RECALIBRATE and good.reasons[0].endswith(f": {VALID}")
    d = np.array([0, 0, 0, 3 * D_THR[3], 0, 0])  # 3 px of rows
    bad = reader.rows(renderer.render(30), renderer.drifted(d).render(30, "right"))
    assert estimate([bad], calib, reader.rig, reference=field).verdict == RECALIBRATE


def test_the_reference_cancels_a_static_row_field(street: tuple) -> None:
    calib, renderer, reader, _ = street
    f, cx, cy = reader.rig.f, reader.rig.cx, reader.rig.cy

    def pattern(rows: RowData) -> RowData:  # a tangential-distortion difference: 2 dp2 u v
        return RowData(rows.u, rows.v, rows.delta, rows.r + 2 * 0.01 * rows.u * rows.v, rows.cell)

    ref = RowField.fit(
        RowData.concat([pattern(reader.rows(*renderer.render_pair(i))) for i in (0, 3, 6)])
    )
    rows = pattern(reader.rows(*renderer.render_pair(40)))
    without = estimate([rows], calib, reader.rig)
    with_ref = estimate([rows], calib, reader.rig, reference=ref)
    assert with_ref.drift["beta"] is not None and without.drift["beta"] is None
    # read as yaw without the reference, the pattern is about 0.02 rad; the reference removes
    # at least 80 % of it (the rest is this one frame's own yaw noise on the synthetic street)
    plain = drift_vector(fit_rows(rows, reader.rig).coef, reader.rig)[4]
    assert abs(plain) > 0.01
    assert abs(with_ref.drift["beta"]) < 0.2 * abs(plain)
    assert (f, cx, cy) == (reader.rig.f, reader.rig.cx, reader.rig.cy)


def test_a_blank_pair_is_uncertain_with_the_match_count(street: tuple) -> None:
    calib, _, reader, field = street
    blank = np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)
    est = estimate([reader.rows(blank, blank)], calib, reader.rig, reference=field)
    assert est.verdict == UNCERTAIN and est.matches < MIN_MATCHES
    assert "matches" in est.reasons[0]
    assert est.to_dict()["misalignment_px"] is None


def test_the_corrected_calibration_brings_the_drift_back_to_zero(street: tuple) -> None:
    calib, renderer, reader, field = street
    d = np.array([0, 0, 0, 1.5 * D_THR[3], 0, 1.5 * D_THR[5]])
    drifted = renderer.drifted(d)
    frames = [(renderer.render(i), drifted.render(i, "right")) for i in (50, 53)]
    first = estimate([reader.rows(*p) for p in frames], calib, reader.rig, reference=field)
    fixed = corrected_calibration(calib, first)
    again = RowReader(fixed)
    second = estimate([again.rows(*p) for p in frames], fixed, again.rig)
    for name in ("alpha", "gamma"):
        assert abs(first.drift[name]) > 5 * first.sigma[name]
        assert abs(second.drift[name]) < 3 * second.sigma[name]
    assert "corrected by calq-check estimate" in fixed.source


# -- the CLI ------------------------------------------------------------------------------------


def _run(capsys, *args: str) -> tuple[int, str, str]:
    from calq_check.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def test_estimate_and_reference_from_the_cli(tmp_path: Path, capsys, street: tuple) -> None:
    calib, renderer, _, _ = street
    write_json(tmp_path / "calib.json", calib)
    for i in (0, 3, 6, 40):
        left, right = renderer.render_pair(i)
        for side, img in (("left", left), ("right", right)):
            (tmp_path / "pairs" / side).mkdir(parents=True, exist_ok=True)
            write_image(tmp_path / "pairs" / side / f"{i:03d}.png", img)
    cal = ["--calib", str(tmp_path / "calib.json")]
    code, out, err = _run(
        capsys,
        "reference",
        *cal,
        "--pairs",
        str(tmp_path / "pairs"),
        "--out",
        str(tmp_path / "ref.json"),
    )
    assert code == 0 and "4 frames" in out, err
    pair = [
        "--left",
        str(tmp_path / "pairs/left/040.png"),
        "--right",
        str(tmp_path / "pairs/right/040.png"),
    ]
    code, out, err = _run(
        capsys,
        "estimate",
        *cal,
        *pair,
        "--reference",
        str(tmp_path / "ref.json"),
        "--json",
        "--out-calib",
        str(tmp_path / "fixed.json"),
    )
    doc = json.loads(out)
    assert code == 0 and doc["reference"] is True and doc["verdict"] in (VALID, UNCERTAIN)
    assert set(doc["drift"]) >= {"alpha", "beta", "gamma", "t_y", "t_z", "alpha_sigma"}
    assert set(doc["misalignment_px"]) == {"value", "low", "high"}
    assert (tmp_path / "fixed.json").is_file()


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda p: p / "missing.json", "missing.json"),
        (lambda p: (p / "bad.json").write_text("{ not json") and p / "bad.json", "bad.json"),
    ],
)
def test_an_unreadable_calibration_is_one_line_exit_2(tmp_path: Path, capsys, make, expected):
    path = make(tmp_path)
    code, _, err = _run(
        capsys, "estimate", "--calib", str(path), "--left", "a.png", "--right", "b.png"
    )
    assert code == 2 and expected in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_an_unreadable_image_or_reference_is_one_line_exit_2(tmp_path: Path, capsys, street):
    calib = street[0]
    write_json(tmp_path / "calib.json", calib)
    (tmp_path / "broken.png").write_bytes(b"not a png")
    args = [
        "estimate",
        "--calib",
        str(tmp_path / "calib.json"),
        "--left",
        str(tmp_path / "broken.png"),
        "--right",
        str(tmp_path / "broken.png"),
    ]
    code, _, err = _run(capsys, *args)
    assert code == 2 and "broken.png" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "ref.json").write_text('{"kind": "something else"}')
    code, _, err = _run(capsys, *args, "--reference", str(tmp_path / "ref.json"))
    assert code == 2 and "ref.json" in err and len(err.strip().splitlines()) == 1
