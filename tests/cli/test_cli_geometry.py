"""``calq-datagen wode``, ``rectify`` and ``threshold``: outputs and one-line errors (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT

import calq_datagen.cli.geometry  # noqa: F401  (registers the verbs on cli)
from calq_common.cli import run_cli
from calq_common.images import read_image
from calq_datagen.cli import cli
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair
from calq_datagen.geometry.tolerance import Tolerance, labels_for, tolerance_thresholds
from calq_datagen.geometry.wode import wode_label

pytestmark = pytest.mark.usefixtures("shared_data")

LEFT = KITTI_EXTRACT / "image_02" / "data" / "0000000006.png"
RIGHT = KITTI_EXTRACT / "image_03" / "data" / "0000000006.png"
D = "0.01,-0.02,0.03,-0.01,0.02,-0.03"


def _json_value(v: float) -> float | None:
    """How the verbs write a label in JSON: null where it is infinite."""
    return v if np.isfinite(v) else None


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        run_cli(cli, args)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def _assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "error:" in lines[0] and "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, err)


# -- wode -------------------------------------------------------------------------------------


def test_wode_json_threshold_only(capsys):
    code, out, err = _run(
        ["wode", "--calib", str(KITTI_CALIB), "--d-thr", "0.05", "--json"], capsys
    )
    assert code == 0 and err == ""
    obj = json.loads(out)
    assert set(obj) == {"delta_thr", "weights_thr"}
    label = wode_label(load_calibration(KITTI_CALIB), np.zeros(6), 0.05)
    assert obj["delta_thr"] == label.delta_thr
    assert obj["weights_thr"] == label.weights_thr.tolist()
    assert obj["delta_thr"] == pytest.approx(0.026480370873567118, rel=1e-9)


def test_wode_json_with_a_disturbance(capsys):
    args = ["wode", "--calib", str(KITTI_CALIB), "--d-thr", "0.05", "--disturbance", D, "--json"]
    code, out, _ = _run(args, capsys)
    assert code == 0
    obj = json.loads(out)
    harm_keys = {"misalignment_px", "depth_error", "geometry"}
    assert set(obj) == {"delta_thr", "weights_thr", "delta", "wode", "weights", *harm_keys}
    d = np.array([float(v) for v in D.split(",")])
    calib = load_calibration(KITTI_CALIB)
    label = wode_label(calib, d, 0.05)
    assert obj["wode"] == label.wode and obj["delta"] == label.delta
    assert obj["weights"] == label.weights.tolist()
    assert obj["wode"] == pytest.approx(0.23788535668280303, rel=1e-9)
    harm = labels_for(calib, d, "drift")  # the default: what a deployed rig would see
    assert obj["geometry"] == "drift"
    assert obj["misalignment_px"] == harm.misalignment_px
    assert obj["depth_error"] == _json_value(harm.depth_error)
    code, out, _ = _run([*args, "--geometry", "paper", "--disparities", "8,32"], capsys)
    obj = json.loads(out)
    paper = labels_for(calib, d, "paper", disparities_px=(8.0, 32.0))
    assert obj["geometry"] == "paper" and obj["misalignment_px"] == paper.misalignment_px
    assert obj["depth_error"] == _json_value(paper.depth_error)


def test_wode_prints_the_harm_labels_with_units(capsys):
    args = ["wode", "--calib", str(KITTI_CALIB), "--d-thr", "0.05"]
    code, out, _ = _run([*args, "--disturbance", "0,0,0,0.001,0,0"], capsys)
    assert code == 0
    harm = labels_for(load_calibration(KITTI_CALIB), np.array([0, 0, 0, 0.001, 0, 0]))
    lines = out.splitlines()
    assert lines[-2] == f"vertical misalignment: {harm.misalignment_px:.3g} px (drift geometry)"
    assert lines[-1] == f"depth error: {100 * harm.depth_error:.3g} % (drift geometry)"
    assert harm.misalignment_px == pytest.approx(0.96, abs=0.05)  # about f alpha = 0.96 px
    code, out, _ = _run([*args, "--geometry", "paper"], capsys)  # no disturbance: no harm
    assert code == 0 and "misalignment" not in out


def test_wode_text_and_format_options(capsys):
    args = ["wode", "--calib", str(EUROC_V101), "--format", "euroc", "--d-thr", "0.025"]
    code, out, _ = _run([*args, "--disturbance", "0,0,0,0.025,0,0"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert lines[0].startswith("delta_thr: ")
    assert lines[1].startswith("weights_thr: x=") and lines[1].endswith(" rad")
    assert [ln.split(":")[0] for ln in lines] == [
        "delta_thr",
        "weights_thr",
        "delta",
        "wode",
        "weights",
        "vertical misalignment",
        "depth error",
    ]
    code, out, _ = _run(
        [
            "wode",
            "--calib",
            str(KITTI_CALIB),
            "--rectified-calib",
            "--cameras",
            "02,03",
            "--d-thr",
            "0.05",
        ],
        capsys,
    )
    assert code == 0 and out.startswith("delta_thr: ")


@pytest.mark.parametrize("bad", ["0", "-0.05", "abc"])
def test_wode_rejects_non_positive_d_thr(bad, capsys):
    code, _, err = _run(["wode", "--calib", str(KITTI_CALIB), "--d-thr", bad], capsys)
    _assert_one_line_error(code, err, "--d-thr")


@pytest.mark.parametrize("bad", ["1,2,3", "a,b,c,d,e,f", "1,2,3,4,5,6,7", "0,0,0,0,0,nan"])
def test_wode_rejects_bad_disturbance_text(bad, capsys):
    args = ["wode", "--calib", str(KITTI_CALIB), "--d-thr", "0.05", "--disturbance", bad]
    code, _, err = _run(args, capsys)
    _assert_one_line_error(code, err, "--disturbance", "6 comma-separated numbers")


def test_wode_missing_calibration(tmp_path, capsys):
    code, _, err = _run(["wode", "--calib", str(tmp_path / "nope.txt"), "--d-thr", "0.05"], capsys)
    _assert_one_line_error(code, err, "nope.txt")


# -- rectify ----------------------------------------------------------------------------------


def _rectify_args(out: Path, *extra: str) -> list[str]:
    return [
        "rectify",
        "--calib",
        str(KITTI_CALIB),
        "--left",
        str(LEFT),
        "--right",
        str(RIGHT),
        "--out",
        str(out),
        *extra,
    ]


def test_rectify_writes_the_sample_pair_and_record(tmp_path, capsys):
    out = tmp_path / "r"
    args = _rectify_args(out, "--disturbance", D, "--d-thr", "0.05", "--output-size", "348x128")
    code, stdout, err = _run([*args, "--json"], capsys)
    assert code == 0 and err == ""
    assert sorted(p.name for p in out.iterdir()) == ["left.png", "rectify.json", "right.png"]
    record = json.loads((out / "rectify.json").read_text())
    assert json.loads(stdout) == record
    d = np.array([float(v) for v in D.split(",")])
    calib = load_calibration(KITTI_CALIB)
    pair = rectify_pair(
        read_image(LEFT),
        read_image(RIGHT),
        apply_disturbance(calib, d),
        RectificationSpec((348, 128)),
    )
    label = wode_label(calib, d, 0.05)
    assert record["crop"] == list(pair.crop)
    assert record["disturbance"] == d.tolist()
    assert record["delta"] == label.delta and record["wode"] == label.wode
    assert record["output_size"] == [348, 128]
    harm = labels_for(calib, d, "drift")
    assert record["geometry"] == "drift"
    assert record["misalignment_px"] == harm.misalignment_px
    assert record["depth_error"] == _json_value(harm.depth_error)
    assert record["depth_error"] is None  # D is large: most points have no positive disparity
    np.testing.assert_array_equal(read_image(out / "left.png"), pair.left)
    np.testing.assert_array_equal(read_image(out / "right.png"), pair.right)


def test_rectify_defaults_no_disturbance_no_label(tmp_path, capsys):
    out = tmp_path / "plain"
    code, stdout, _ = _run(_rectify_args(out, "--remap", "reference"), capsys)
    assert code == 0 and "crop:" in stdout
    record = json.loads((out / "rectify.json").read_text())
    assert record["disturbance"] == [0.0] * 6 and record["delta"] == 0.0
    assert "wode" not in record
    assert record["misalignment_px"] == pytest.approx(0.0, abs=1e-9)
    assert record["depth_error"] == pytest.approx(0.0, abs=1e-12)
    assert "vertical misalignment: " in stdout and "px (drift geometry)" in stdout
    assert read_image(out / "left.png").shape == (512, 1392, 3)


def test_rectify_wrong_size_image(tmp_path, capsys):
    small = tmp_path / "small.png"
    from calq_common.images import write_image

    write_image(small, read_image(LEFT)[:, :1000])
    args = _rectify_args(tmp_path / "o")
    args[args.index("--left") + 1] = str(small)
    code, _, err = _run(args, capsys)
    _assert_one_line_error(code, err, "small.png", "1392x512", "1000x512")
    assert not (tmp_path / "o" / "left.png").exists()


def test_rectify_unreadable_image(tmp_path, capsys):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    args = _rectify_args(tmp_path / "o")
    args[args.index("--right") + 1] = str(junk)
    code, _, err = _run(args, capsys)
    _assert_one_line_error(code, err, "junk.png")
    args[args.index("--right") + 1] = str(tmp_path / "missing.png")
    code, _, err = _run(args, capsys)
    _assert_one_line_error(code, err, "missing.png")


def test_rectify_bad_disturbance_and_d_thr(tmp_path, capsys):
    code, _, err = _run(_rectify_args(tmp_path / "o", "--disturbance", "1,2"), capsys)
    _assert_one_line_error(code, err, "--disturbance")
    code, _, err = _run(_rectify_args(tmp_path / "o", "--d-thr", "0"), capsys)
    _assert_one_line_error(code, err, "--d-thr")
    code, _, err = _run(_rectify_args(tmp_path / "o", "--output-size", "10"), capsys)
    _assert_one_line_error(code, err, "--output-size")
    code, _, err = _run(_rectify_args(tmp_path / "o", "--geometry", "both"), capsys)
    _assert_one_line_error(code, err, "--geometry")
    assert not (tmp_path / "o").exists()


# -- threshold --------------------------------------------------------------------------------

THRESHOLD = ["threshold", "--calib", str(KITTI_CALIB)]
TOLERANCE = ["--max-misalignment-px", "1.0", "--max-depth-error", "0.02"]


def test_threshold_json_is_the_library_result(capsys):
    code, out, err = _run([*THRESHOLD, *TOLERANCE, "--json"], capsys)
    assert code == 0 and err == ""
    obj = json.loads(out)
    calib = load_calibration(KITTI_CALIB)
    t = tolerance_thresholds(calib, Tolerance(1.0, 0.02), "drift")
    assert obj["geometry"] == "drift" and obj["crop"] == list(t.crop)
    assert obj["max_misalignment_px"] == 1.0 and obj["max_depth_error"] == 0.02
    assert obj["d_thr"] == t.d_thr.tolist()
    assert list(obj["dofs"]) == ["x", "y", "z", "alpha", "beta", "gamma"]
    binds = {k: v["binds"] for k, v in obj["dofs"].items()}
    assert binds["alpha"] == binds["y"] == "misalignment_px"
    assert binds["beta"] == binds["x"] == "depth_error"
    # a pure alpha moves rows by about f alpha: 1 px at about 1 / f
    assert obj["dofs"]["alpha"]["bound"] == pytest.approx(1.0 / calib.K_left[1, 1], rel=0.05)
    assert obj["yaml"].startswith("d_thr: [") and obj["yaml"].endswith("]")


def test_threshold_text_names_the_binding_label_and_the_pipeline_line(capsys):
    code, out, _ = _run([*THRESHOLD, *TOLERANCE, "--geometry", "paper"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert lines[0].startswith("tolerance: vertical misalignment 1 px, depth error 2 % (paper")
    dof_lines = lines[2:8]
    assert [ln.split()[0] for ln in dof_lines] == ["x", "y", "z", "alpha", "beta", "gamma"]
    assert "vertical misalignment 1 px, binds" in dof_lines[3] and " rad " in dof_lines[3]
    assert "depth error 2 %, binds" in dof_lines[4]
    assert lines[-1].startswith("d_thr: [") and len(lines[-1].split(",")) == 6


def test_threshold_one_tolerance_and_other_calibration_options(capsys):
    args = ["threshold", "--calib", str(EUROC_V101), "--format", "euroc"]
    code, out, _ = _run([*args, "--max-misalignment-px", "1e6", "--json"], capsys)
    assert code == 0
    obj = json.loads(out)
    assert obj["max_depth_error"] is None
    assert all(v["bound"] is None and v["binds"] is None for v in obj["dofs"].values())
    assert obj["d_thr"] == [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]
    code, out, _ = _run([*args, "--max-misalignment-px", "1e6"], capsys)
    assert "not reached within 0.5 rad" in out and "not reached" in out.splitlines()[-1]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--max-misalignment-px", "0"], "--max-misalignment-px"),
        (["--max-depth-error", "-0.02"], "--max-depth-error"),
        (["--max-depth-error", "nan"], "--max-depth-error"),
        (["--max-depth-error", "two"], "--max-depth-error"),
        ([], "--max-misalignment-px or --max-depth-error"),
        (["--max-depth-error", "0.02", "--geometry", "both"], "--geometry"),
        (["--max-depth-error", "0.02", "--disparities", "8,0"], "--disparities"),
    ],
)
def test_threshold_bad_values_are_one_line(extra, needle, capsys):
    code, _, err = _run([*THRESHOLD, *extra], capsys)
    _assert_one_line_error(code, err, needle)


def test_threshold_missing_calibration(tmp_path, capsys):
    code, _, err = _run(["threshold", "--calib", str(tmp_path / "nope.txt"), *TOLERANCE], capsys)
    _assert_one_line_error(code, err, "nope.txt")
