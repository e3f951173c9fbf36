"""The geometric estimator (method section 11): the row model's convention on exact projections,
drifts read from rendered pairs, the reference, too few matches, the corrected calibration and
the CLI's errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA

from calq_check.estimate import MIN_MATCHES, RECALIBRATE, UNCERTAIN, VALID, estimate
from calq_check.geometric import (
    PARAMETERS,
    RowData,
    RowField,
    RowRig,
    as_drift,
    drift_vector,
    fit_drift,
    fit_rows,
)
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


def _exact_pairs(d: np.ndarray, seed: int) -> tuple:
    calib = default_calibration()
    rect = stereo_rectify(calib, 0.0)
    rig = RowRig.of(calib, rect)
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(0, 1392, 2000), rng.uniform(0, 512, 2000)])
    Z = rig.f * rig.baseline_m / rng.uniform(5, 100, 2000)
    right = _project(RectifiedRig.of(rect, apply_disturbance(calib, d)), xy, Z)
    return RowData.of(RowMatches(xy, right), rig), rig


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, "all"])
def test_the_exact_fit_reads_each_drift_of_exact_projections(dof) -> None:
    d = np.zeros(6)
    if dof == "all":
        d[1:] = 1.5 * D_THR[1:] * np.array([1, -1, 1, -1, 1])
    else:
        d[dof] = 1.5 * D_THR[dof]
    data, rig = _exact_pairs(d, seed=7)
    est = as_drift(fit_drift(data, rig).coef)
    assert np.all(np.abs(est[1:] - d[1:]) < 1e-4 * D_THR[1:])


def test_the_first_order_model_has_the_conventions_of_section_3() -> None:
    """Each single drift read by the linear model of method section 11 (the start of the exact
    fit) to first order, with the signs of section 3; its one strong coupling is t_z into yaw."""
    for dof in range(1, 6):
        d = np.zeros(6)
        d[dof] = 1.5 * D_THR[dof]
        data, rig = _exact_pairs(d, seed=dof)
        est = drift_vector(fit_rows(data, rig).coef, rig)
        assert est[dof] == pytest.approx(d[dof], rel=0.02)
        others = est[1:] / D_THR[1:]
        others[dof - 1] = 0.0
        if dof == 2:  # second order: t_z / B times the disparity term's u v part
            assert 0.5 < abs(others[3]) < 1.2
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


# -- the reported sigmas, over many draws -------------------------------------------------------


_LEFT: dict[int, np.ndarray] = {}  # the street's left images by frame (the fixture is seed 0)


def _z_scores(street: tuple, drifts: list[np.ndarray], first_frame: int) -> np.ndarray:
    """|estimate - truth| / sigma of (alpha, beta, gamma, t_y, t_z), one row per drift."""
    calib, renderer, reader, field = street
    z = []
    for j, d in enumerate(drifts):
        i = first_frame + 2 * j
        if i not in _LEFT:
            _LEFT[i] = renderer.render(i)
        rows = reader.rows(_LEFT[i], renderer.drifted(d).render(i, "right"))
        e = estimate([rows], calib, reader.rig, reference=field)
        truth = d[[3, 4, 5, 1, 2]]
        z.append([abs(e.drift[k] - t) / e.sigma[k] for k, t in zip(PARAMETERS, truth, strict=True)])
    return np.array(z)


def test_the_sigmas_cover_the_error_of_rendered_drifts(street: tuple) -> None:
    """50 drifts of all five parameters at once, uniform within 1.5 d_thr (seed 11; the sigma
    scale was measured on the street of seed 1, this is seed 0), against the module's reference
    of 3 frames: within 2 sigma 0.98 / 1.0 / 1.0 / 1.0 / 1.0 of the draws for alpha, beta,
    gamma, t_y, t_z when written. Against a reference of 10 frames (a smaller reference
    uncertainty) the same draws gave 0.88 / 0.96 / 0.94 / 0.94 / 0.90 (BENCHMARKS 7)."""
    rng = np.random.default_rng(11)
    drifts = []
    for _ in range(50):
        d = rng.uniform(-1.5, 1.5, 6) * D_THR
        d[0] = 0.0
        drifts.append(d)
    z = _z_scores(street, drifts, first_frame=40)
    assert np.all(np.mean(z <= 2.0, axis=0) >= 0.9)


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5])
def test_the_sigmas_cover_the_error_of_each_single_drift(street: tuple, dof: int) -> None:
    """50 drifts of one degree of freedom (t_y, t_z, alpha, yaw, gamma), uniform within 1.5 d_thr
    on the frames of the test above (seed 20 + dof): every parameter, the drifted one and the
    four at zero, within its reported 2 sigma in at least 90 % of the draws."""
    rng = np.random.default_rng(20 + dof)
    drifts = []
    for _ in range(50):
        d = np.zeros(6)
        d[dof] = rng.uniform(-1.5, 1.5) * D_THR[dof]
        drifts.append(d)
    z = _z_scores(street, drifts, first_frame=40)
    assert np.all(np.mean(z <= 2.0, axis=0) >= 0.9), np.mean(z <= 2.0, axis=0)


def test_zero_drift_is_within_two_sigma_of_zero(street: tuple) -> None:
    z = _z_scores(street, [np.zeros(6)] * 10, first_frame=141)
    assert np.mean(z <= 2.0) >= 0.9


# -- a real rectified rig from an OpenCV FileStorage file ----------------------------------------

KITTI_ODOMETRY_1 = SHARED_DATA / "kitti_odometry" / "KITTI_sequence_1"


def _opencv_rig(path: Path) -> Path:
    """An OpenCV FileStorage stereo file of KITTI odometry sequence 1's rectified rig."""
    import cv2

    P = np.loadtxt(KITTI_ODOMETRY_1 / "calib.txt").reshape(2, 3, 4)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1226)
    fs.write("image_height", 370)
    for key, value in (
        ("M1", P[0][:, :3]),
        ("D1", np.zeros((1, 5))),
        ("M2", P[1][:, :3]),
        ("D2", np.zeros((1, 5))),
        ("R", np.eye(3)),
        ("T", np.array([[P[1][0, 3] / P[0][0, 0]], [0.0], [0.0]])),
    ):
        fs.write(key, value)
    fs.release()
    return path


@pytest.mark.usefixtures("shared_data")
def test_an_opencv_rectified_rig_is_read_judged_corrected_and_plotted(tmp_path: Path, capsys):
    calib = _opencv_rig(tmp_path / "stereo.yml")
    pair = [
        "--left",
        str(KITTI_ODOMETRY_1 / "image_l/000020.png"),
        "--right",
        str(KITTI_ODOMETRY_1 / "image_r/000020.png"),
    ]
    code, out, err = _run(
        capsys,
        "estimate",
        "--calib",
        str(calib),
        "--rectified",
        *pair,
        "--json",
        "--out-calib",
        str(tmp_path / "fixed.json"),
        "--plot",
        str(tmp_path / "rows.png"),
    )
    assert code == 0, err
    doc = json.loads(out)
    # KITTI's own rectification leaves about half a pixel of rows (method section 11)
    assert 0.3 < doc["misalignment_px"]["value"] < 0.8
    assert doc["drift"]["beta"] is None and "reference" in doc["drift"]["beta_reason"]
    assert doc["verdict"] == VALID
    assert [Path(p).name for p in doc["out_calib"]] == ["fixed.json", "fixed.yml"]
    from calq_datagen.formats import load_calibration

    fixed = load_calibration(tmp_path / "fixed.yml")
    assert fixed.image_size == (1226, 370) and (tmp_path / "rows.png").stat().st_size > 10_000
    code, _, err = _run(
        capsys,
        "estimate",
        "--calib",
        str(calib),
        "--rectified",
        *pair,
        "--out-calib",
        str(tmp_path / "no" / "such" / "fixed.json"),
    )
    assert code == 2 and "fixed.json: cannot write" in err and len(err.strip().splitlines()) == 1


def test_the_labels_of_many_drifts_at_once_are_section_10s() -> None:
    from calq_check.estimate import _drift_labels
    from calq_datagen.geometry.crop import Crop
    from calq_datagen.geometry.harm import DEFAULT_DISPARITIES_PX, harm_labels

    calib = default_calibration()
    rect = stereo_rectify(calib, 0.0)
    ds = np.random.default_rng(0).uniform(-0.003, 0.003, (5, 6))
    mis, dep = _drift_labels(ds, RowRig.of(calib, rect), DEFAULT_DISPARITIES_PX)
    for k, d in enumerate(ds):
        one = harm_labels(RectifiedRig.of(rect, apply_disturbance(calib, d)), Crop(0, 0, 1392, 512))
        assert mis[k] == pytest.approx(one.misalignment_px, rel=1e-9)
        assert dep[k] == pytest.approx(one.depth_error, rel=1e-9, abs=1e-15)


def test_a_reference_measures_its_rigs_sigma_scale(street: tuple) -> None:
    from calq_check.geometric import reference_field

    _, renderer, reader, _ = street
    frames = [reader.rows(*renderer.render_pair(i)) for i in (0, 3, 6, 9, 12)]
    field = reference_field(frames, reader.rig)
    assert field.sigma_scale is not None and 1.0 <= field.sigma_scale < 5.0
    assert RowField.from_dict(field.to_dict()).sigma_scale == field.sigma_scale
    assert reference_field(frames[:3], reader.rig).sigma_scale is None  # too few to measure


@pytest.mark.parametrize("verb", ["estimate", "reference"])
def test_ctrl_c_in_estimate_and_reference_is_exit_130_and_writes_nothing(
    verb: str, tmp_path: Path, capsys, monkeypatch, street: tuple
) -> None:
    import calq_check.reference as ref_mod

    calib, renderer, _, _ = street
    write_json(tmp_path / "calib.json", calib)
    left, right = renderer.render_pair(0)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ref_mod, "match_rows_widening", interrupted)
    out = ["--out", str(tmp_path / "ref.json")] if verb == "reference" else []
    args = ["--calib", str(tmp_path / "calib.json"), "--left", str(tmp_path / "l.png")]
    code, _, err = _run(capsys, verb, *args, "--right", str(tmp_path / "r.png"), *out)
    assert code == 130 and err.strip() == "calq-check: interrupted"
    assert not (tmp_path / "ref.json").exists()


def test_a_darker_right_camera_keeps_its_matches_and_its_drift(street, monkeypatch) -> None:
    """The right camera exposed darker (gain 0.7, offset -30 grey levels, as two cameras that
    expose on their own): matched after :func:`exposure_matched`, it keeps nearly all of the
    equally exposed pair's matches and reads the same drift; without it, LK loses many."""
    from calq_check import matching

    calib, renderer, reader, field = street
    d = np.zeros(6)
    d[3] = 1.5 * D_THR[3]
    left, right = renderer.render(60), renderer.drifted(d).render(60, "right")
    dark = np.clip(right.astype(np.float64) * 0.7 - 30, 0, 255).astype(np.uint8)
    same, darker = reader.rows(left, right), reader.rows(left, dark)
    assert len(darker) >= 0.9 * len(same)
    a, b = (estimate([r], calib, reader.rig, reference=field) for r in (same, darker))
    assert abs(a.drift["alpha"] - b.drift["alpha"]) < a.sigma["alpha"]
    monkeypatch.setattr(matching, "exposure_matched", lambda gr, gl: gr)
    assert len(reader.rows(left, dark)) < 0.9 * len(darker)


def test_exposure_matching_maps_the_right_image_to_the_left_s_mean_and_spread() -> None:
    from calq_check.matching import exposure_matched

    rng = np.random.default_rng(0)
    gl = rng.integers(40, 220, (64, 96)).astype(np.uint8)
    gr = (gl * 0.6 + 10).astype(np.uint8)
    out = exposure_matched(gr, gl)
    assert abs(out.mean() - gl.mean()) < 0.5 and abs(out.std() - gl.std()) < 0.5
    flat = np.full((8, 8), 7, np.uint8)
    assert exposure_matched(flat, gl) is flat
