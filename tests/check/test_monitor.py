"""The running aggregation on live pairs: ``check --pairs`` stops at the first decision and
reports the frames used; ``monitor`` streams a folder or a ROS bag frame by frame, stops at the
decision (or goes on with --continuous), honours --max-frames and Ctrl-C; one-line errors.

The checkpoint is the tiny 1-epoch run of train_support with stored per-k sigmas that make
the decision fall at the third frame whatever the tiny network predicts: sigma 1000 for one
or two frames (uncertain against a tolerance of 100), 1e-6 from three frames on (valid)."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from test_cli_check import assert_one_line_error, run_cli
from train_support import pinhole_calibration, shifted_pair, trained_run

from calq_check.aggregate import Rule, StreamOptions
from calq_check.check import Predictor
from calq_check.monitor import StreamSource, check_pairs
from calq_common.errors import CheckpointError
from calq_common.images import read_image, write_image
from calq_train.checkpoint import update_checkpoint

N_PAIRS = 8
TOLERANCE = ["--max-wode", "100"]
DECIDES_AT_3 = {"wode": {1: 1000.0, 3: 1e-6}}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("monitor") / "best.pt"
    shutil.copy(trained_run(tmp_path_factory) / "best.pt", path)
    update_checkpoint(path, sigma_frames=DECIDES_AT_3)
    return path


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """``left/`` and ``right/`` of 8 raw 128x128 gray pairs (the trained rig's size)."""
    root = tmp_path_factory.mktemp("pairs")
    rng = np.random.default_rng(11)
    for i in range(N_PAIRS):
        left, right = shifted_pair(rng, (128, 128), 1, i % 3)
        for side, img in (("left", left), ("right", right)):
            (root / side).mkdir(exist_ok=True)
            write_image(root / side / f"f{i:02d}.png", img[:, :, 0])
    return root


def rule_tolerance(t: float) -> Rule:
    return Rule(tolerances={"wode": t})


def _frame_lines(out: str) -> list[str]:
    return [line for line in out.splitlines() if " | median of " in line]


def test_check_pairs_stops_at_the_decision_and_reports_the_frames_used(ckpt, pairs):
    result = check_pairs(ckpt, StreamSource(pairs), rule=rule_tolerance(100.0))
    assert [n for n, _ in result.frames] == ["f00", "f01", "f02"]
    assert result.verdict == "valid" and result.steps[-1].decided
    assert [s.estimate.verdict for s in result.steps] == ["uncertain", "uncertain", "valid"]
    (j,) = result.judgements
    assert j.sigma == 1e-6
    assert j.median == pytest.approx(np.median([v for _, (v,) in result.frames]))
    d = result.to_dict()
    assert d["frames_used"] == 3 and d["decided"] and "measured" in d["sigma_basis"]
    assert [r["n"] for r in d["running"]] == [1, 2, 3]

    rule = rule_tolerance(100.0)
    every = check_pairs(ckpt, StreamSource(pairs), rule=rule, options=StreamOptions(False))
    assert len(every.frames) == N_PAIRS and every.frames[:3] == result.frames
    two = check_pairs(ckpt, StreamSource(pairs), rule=rule, options=StreamOptions(max_frames=2))
    assert len(two.frames) == 2 and two.verdict == "uncertain"


def test_check_pairs_on_the_command_line(capsys, ckpt, pairs, tmp_path):
    rows = ["--max-misalignment-px", "0.5"]
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, *TOLERANCE, *rows
    )
    assert code == 0, err
    assert len(_frame_lines(out)) == 3 and _frame_lines(out)[0].startswith("f00  wode ")
    assert "median over 3 pairs (f00 .. f02), decided:" in out
    # the network decides valid at the third pair, but these right images are 0-2 px lower: the
    # geometric estimator beside it measures that (about 0.8 px over the three, above the 0.5
    # px asked for), and the verdict is not valid
    assert re.search(r"^WODE .*: valid$", out, re.MULTILINE), out
    assert "but the geometric estimator on the same frames measures vertical misalignment" in out
    assert out.strip().endswith("overall: uncertain (look at more frames)")
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--json", "--all", *TOLERANCE
    )
    assert code == 0 and json.loads(out)["frames_used"] == N_PAIRS
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--json", "--max-frames", "2"
    )
    assert code == 0 and len(json.loads(out)["frames"]) == 2
    bare = tmp_path / "bare.pt"  # no per-k sigmas: independence assumed, and said
    shutil.copy(ckpt, bare)
    update_checkpoint(bare, sigma_frames=None)
    code, out, _ = run_cli(capsys, "check", "--checkpoint", bare, "--pairs", pairs, "--all")
    assert code == 0 and "assumed 1.2533 sigma / sqrt(n) (independent frames" in out
    left, right = pairs / "left" / "f00.png", pairs / "right" / "f00.png"
    code, _, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--left", left, "--right", right, "--all"
    )
    assert_one_line_error(code, err, "--all needs --pairs")


def test_monitor_a_folder_stops_at_the_decision(capsys, ckpt, pairs):
    code, out, err = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, *TOLERANCE)
    assert code == 0, err
    lines = _frame_lines(out)
    assert [line.split()[0] for line in lines] == ["f00", "f01", "f02"]
    assert lines[0].endswith(": uncertain") and lines[2].endswith(": valid")
    assert "median of 3: wode " in lines[2]
    assert "summary: 3 frames read" in out
    assert "decided valid after 3 frames (0 .. 2: f00 .. f02)" in out
    assert out.strip().endswith("overall: valid")


def test_monitor_max_frames_and_continuous(capsys, ckpt, pairs):
    code, out, _ = run_cli(
        capsys, "monitor", pairs, "--checkpoint", ckpt, "--max-frames", "2", *TOLERANCE
    )
    assert code == 0 and len(_frame_lines(out)) == 2
    assert "not decided: uncertain over 2 frames (0 .. 1: f00 .. f01)" in out
    code, out, _ = run_cli(
        capsys, "monitor", pairs, "--checkpoint", ckpt, "--continuous", "--max-frames", "7",
        *TOLERANCE,
    )  # fmt: skip
    assert code == 0 and len(_frame_lines(out)) == 7
    assert out.count("decided valid after 3 frames (0 .. 2: f00 .. f02)") == 2  # line + summary
    assert out.count("decided valid after 3 frames (3 .. 5: f03 .. f05)") == 2
    assert "not decided: uncertain over 1 frame (6 .. 6: f06 .. f06)" in out


def test_monitor_ctrl_c_gives_the_summary_so_far(capsys, ckpt, pairs, monkeypatch):
    calls = []
    predict = Predictor.predict_labels

    def interrupted(self, lefts, rights):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return predict(self, lefts, rights)

    monkeypatch.setattr(Predictor, "predict_labels", interrupted)
    code, out, err = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, *TOLERANCE)
    assert code == 130, err  # Ctrl-C: the summary so far, then exit 130
    assert len(_frame_lines(out)) == 1 and "summary: 1 frame read (interrupted)" in out


def test_monitor_a_ros_bag(capsys, ckpt, pairs, tmp_path):
    pytest.importorskip("rosbags")
    from bag_support import BagWriter

    from calq_common.images import read_image
    from calq_datagen.formats import write_json

    bag = tmp_path / "rig.bag"
    w = BagWriter(bag)
    for i in range(N_PAIRS):
        stamp = 10**9 + i * 10**8
        for side, topic in (("left", "/cam0/image_raw"), ("right", "/cam1/image_raw")):
            w.image(topic, stamp, read_image(pairs / side / f"f{i:02d}.png"))
    w.close()
    calib = write_json(tmp_path / "rig.json", Predictor.load(ckpt).calibration)
    for kind in ([], ["--kind", "rosbag"]):
        code, out, err = run_cli(
            capsys, "monitor", bag, "--checkpoint", ckpt, "--calib", calib, *kind, *TOLERANCE
        )
        assert code == 0, err
        names = [line.split()[0] for line in _frame_lines(out)]
        assert names == [f"rig/{10**9 + i * 10**8}" for i in range(3)]
        assert "decided valid after 3 frames" in out
    folder = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, *TOLERANCE)[1]
    # the same pixels give the same predictions, frame by frame
    assert [line.split()[2] for line in _frame_lines(folder)] == [
        line.split()[2] for line in _frame_lines(out)
    ]


def test_monitor_bad_source_is_one_line(capsys, ckpt, pairs, tmp_path):
    code, _, err = run_cli(capsys, "monitor", tmp_path / "nope", "--checkpoint", ckpt)
    assert_one_line_error(code, err, "nope: no such folder or ROS bag")
    (tmp_path / "half" / "left").mkdir(parents=True)
    code, _, err = run_cli(capsys, "monitor", tmp_path / "half", "--checkpoint", ckpt)
    assert_one_line_error(code, err, "expected folders left/ and right/")
    code, _, err = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, "--kind", "kitti")
    assert_one_line_error(code, err)
    code, _, err = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, "--max-frames", 0)
    assert_one_line_error(code, err, "--max-frames")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag")
    code, _, err = run_cli(capsys, "monitor", junk, "--checkpoint", ckpt)
    assert_one_line_error(code, err, "junk.bag")


def test_a_long_continuous_summary_lists_the_last_decisions_and_counts_all():
    from calq_check.aggregate import FrameSigmas, RunningVerdict, run_stream
    from calq_check.text import KEPT_DECISIONS, StreamLog, summary_lines

    running = RunningVerdict(["wode"], FrameSigmas({"wode": 0.1}), {"wode": 1.0}, Rule())
    items = ((f"f{i}", np.array([0.1 if i % 2 else 3.0])) for i in range(25))
    log = StreamLog()
    for step in run_stream(items, running, StreamOptions(continuous=True)):
        log.add(step)
    lines = summary_lines(log, "basis")
    assert log.frames == 25 and sum(log.counts.values()) == 25
    assert f"  25 decisions (recalibrate 13, valid 12); the last {KEPT_DECISIONS}:" in lines
    assert lines[-3:] == [
        "  WODE 3.000 +- 0.100 (1 sigma), tolerance 1.000: recalibrate",
        "  (basis)",
        "  overall: recalibrate",
    ]
    assert sum("decided " in line for line in lines) == KEPT_DECISIONS


def test_monitor_reads_a_rendered_synthetic_sequence_as_it_is(capsys, ckpt, tmp_path, monkeypatch):
    """A rendered sequence of another length than the synthetic kind's default (100 frames) is
    read as it is: nothing is rendered again (that rewrote the user's data folder)."""
    from calq_datagen.synthetic import sequence

    sequence.render_sequence(tmp_path / "syn", frames=3, seed=0, image_size=(128, 128))

    def no_render(*args, **kwargs):
        raise AssertionError("the rendered sequence was rendered again")

    monkeypatch.setattr(sequence, "render_sequence", no_render)
    code, out, err = run_cli(
        capsys,
        "monitor",
        tmp_path / "syn",
        "--kind",
        "synthetic",
        "--checkpoint",
        ckpt,
        *TOLERANCE,
        "--max-frames",
        "3",
    )
    assert code == 0, err
    assert len(_frame_lines(out)) == 3


def test_a_folder_of_pairs_is_rectified_with_its_calibration_json(ckpt, pairs, tmp_path):
    """Without --calib, a folder's own calibration.json is its rig's stored calibration (it was
    ignored for the trained rig's, and a folder of another camera failed on its image size)."""
    import dataclasses

    from calq_datagen.formats import write_json

    live = tmp_path / "live"
    shutil.copytree(pairs, live)
    trained = Predictor.load(ckpt).calibration
    moved = dataclasses.replace(trained, T_right_left=np.array([-0.4, 0.0, 0.0]), source="x")
    write_json(live / "calibration.json", moved)
    result = check_pairs(ckpt, StreamSource(live), rule=rule_tolerance(100.0))
    assert result.calibration.startswith(str(live / "calibration.json"))
    assert any("trained on another calibration" in w for w in result.warnings)
    other = tmp_path / "other_rig"  # another camera: 96x64 images and their calibration
    rng = np.random.default_rng(3)
    for i in range(2):
        left, right = shifted_pair(rng, (96, 64), 1, 1)
        for side, img in (("left", left), ("right", right)):
            (other / side).mkdir(parents=True, exist_ok=True)
            write_image(other / side / f"f{i}.png", img[:, :, 0])
    write_json(other / "calibration.json", pinhole_calibration((96, 64)))
    with pytest.raises(CheckpointError, match=r"trained for a rig with 128x128 images, .*96x64"):
        check_pairs(ckpt, StreamSource(other))


def test_the_kinds_a_source_root_looks_like(shared_data, tmp_path):
    from conftest import EUROC_ROOT, EUROC_V101, KITTI_DATE, KITTI_EXTRACT, KITTI_ROOT

    from calq_check.frames import source_kinds
    from calq_datagen.synthetic import sequence

    for root in (KITTI_ROOT, KITTI_DATE, KITTI_EXTRACT):
        assert source_kinds(root) == ("kitti",), root
    for root in (EUROC_ROOT, EUROC_V101, shared_data / "euroc_stream"):
        assert source_kinds(root) == ("euroc",), root
    sequence.render_sequence(tmp_path / "syn", frames=2, seed=0, image_size=(128, 128))
    assert source_kinds(tmp_path / "syn") == ("synthetic", "kitti")
    (tmp_path / "pairs" / "left").mkdir(parents=True)
    (tmp_path / "pairs" / "right").mkdir()
    assert source_kinds(tmp_path / "pairs") == ("folder",)
    (tmp_path / "bags").mkdir()
    (tmp_path / "bags" / "a.bag").write_bytes(b"")
    assert source_kinds(tmp_path / "bags") == ("rosbag",)
    assert source_kinds(tmp_path / "bags" / "a.bag") == ("rosbag",)
    assert source_kinds(tmp_path / "pairs" / "left") == ()


def test_a_source_root_without_its_kind_gets_the_kinds_that_fit(
    capsys, ckpt, shared_data, tmp_path
):
    from conftest import KITTI_ROOT

    from calq_datagen.synthetic import sequence

    code, _, err = run_cli(capsys, "monitor", KITTI_ROOT, "--checkpoint", ckpt)
    assert_one_line_error(
        code, err, "left/ missing", "looks like a kitti source: give --kind kitti"
    )
    sequence.render_sequence(tmp_path / "syn", frames=2, seed=0, image_size=(128, 128))
    code, _, err = run_cli(capsys, "check", "--checkpoint", ckpt, "--pairs", tmp_path / "syn")
    assert_one_line_error(
        code, err, "looks like a synthetic or kitti source: give --kind synthetic (or kitti)"
    )
    code, _, err = run_cli(
        capsys, "monitor", tmp_path / "syn", "--checkpoint", ckpt, "--kind", "euroc"
    )
    assert_one_line_error(code, err, "looks like a synthetic or kitti source")


def test_tolerances_the_model_does_not_use_are_said_to_be_ignored(capsys, ckpt, pairs):
    code, _, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--max-depth-error", "0.01",
        "--max-misalignment-px", "0.5", *TOLERANCE,
    )  # fmt: skip
    assert code == 0, err
    assert (
        "warning: --max-depth-error ignored: this model predicts wode only, the geometric "
        "estimator judges misalignment_px only (depth_error with --reference)"
    ) in err.splitlines()
    code, _, err = run_cli(
        capsys, "monitor", pairs, "--checkpoint", ckpt, "--max-depth-error", "0.01",
        "--max-misalignment-px", "0.5", "--max-frames", "1", *TOLERANCE,
    )  # fmt: skip
    assert code == 0, err
    assert (
        "warning: --max-depth-error, --max-misalignment-px ignored: this model predicts wode only"
        in err.splitlines()
    )
    code, _, err = run_cli(
        capsys, "monitor", pairs, "--checkpoint", ckpt, "--rule", "paper", "--max-wode", "0.5",
        "--max-frames", "1",
    )  # fmt: skip
    assert code == 0, err
    assert "warning: --max-wode ignored: the paper's rule judges wode against 2 sigma of 0" in err
    left, right = pairs / "left" / "f00.png", pairs / "right" / "f00.png"
    code, _, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--left", left, "--right", right,
        "--max-depth-error", "0.01",
    )  # fmt: skip
    assert code == 0 and "--max-depth-error ignored" in err
    code, _, err = run_cli(capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, *TOLERANCE)
    assert "ignored" not in err


def test_every_plus_minus_is_one_sigma_and_says_so(capsys, ckpt, pairs):
    """The frame lines printed 2 sigma after +-, the judgement lines 1 sigma."""
    code, out, err = run_cli(capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, *TOLERANCE)
    assert code == 0, err
    sigma = 1e-6  # DECIDES_AT_3: the sigma of the median of 3 frames
    last = _frame_lines(out)[-1]
    assert last.endswith(f"+- {sigma:.3f} (1 sigma): valid"), last
    judged = next(line for line in out.splitlines() if line.startswith("WODE "))
    assert f"+- {sigma:.3f} (1 sigma), tolerance 100.000: valid" in judged, judged
    code, out, _ = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, "--rule", "paper")
    one = Predictor.load(ckpt).sigma  # the paper's rule: the sigma of one frame, every frame
    first = _frame_lines(out)[0]
    assert f"+- {one:.3f} (1 sigma)" in first, first
    assert f"+- {one:.3f} (1 sigma; paper's rule): " in out


def test_the_text_names_the_method_the_calibration_and_what_would_decide(
    capsys, ckpt, pairs, tmp_path
):
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--max-frames", "2", *TOLERANCE
    )
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == f"method: CalQNet {ckpt} (arch calqnet)"
    assert lines[1] == "calibration (the trained rig's, stored in the checkpoint): test pinhole rig"
    decide = next(line for line in lines if line.startswith("to decide WODE: "))
    # sigma 1000 at 1 or 2 frames: nothing is valid at this sigma; 3 frames have sigma 1e-6
    assert "valid needs a median below -1900.000: none at this sigma" in decide, decide
    assert "3 independent frames in all would decide at this median" in decide, decide
    assert out.strip().endswith("overall: uncertain (look at more frames)")
    code, out, _ = run_cli(capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, *TOLERANCE)
    assert "to decide" not in out  # decided
    doc = json.loads(
        run_cli(
            capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--json", "--max-frames", "2"
        )[1]
    )
    assert doc["method"] == f"CalQNet {ckpt} (arch calqnet)"
    assert doc["calibration_from"] == "the trained rig's, stored in the checkpoint"
    assert doc["to_decide"]["wode"]["independent_frames"] == 3
    wide = tmp_path / "wide.pt"  # one pair, sigma 100 at a tolerance of 100: never valid
    shutil.copy(ckpt, wide)
    update_checkpoint(wide, sigma={"wode": 100.0}, sigma_frames=None)
    left, right = pairs / "left" / "f00.png", pairs / "right" / "f00.png"
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", wide, "--left", left, "--right", right, *TOLERANCE
    )
    assert code == 0, err
    decide = next(line for line in out.splitlines() if line.startswith("to decide WODE: "))
    assert "2 sigma = 200.000 is above the tolerance" in decide, decide
    assert re.search(r"about \d+ independent frames in all would decide", decide), decide
    code, out, _ = run_cli(
        capsys, "monitor", pairs, "--checkpoint", ckpt, "--max-frames", 2, *TOLERANCE
    )
    assert out.splitlines()[:2] == lines[:2]
    assert "  to decide WODE: " in out


def test_check_with_a_checkpoint_runs_the_estimator_on_the_same_frames(capsys, ckpt, pairs):
    """These pairs' right images are 0, 1, 2 px lower: the network (forced to decide valid at
    the third pair) is overruled to uncertain by the rows the estimator measures (about 0.8 px
    over the three, above the 0.5 px asked for)."""
    rows = ["--max-misalignment-px", "0.5"]
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--json", *TOLERANCE, *rows
    )
    assert code == 0, err
    doc = json.loads(out)
    assert doc["network_verdict"] == "valid" and doc["verdict"] == "uncertain"
    assert doc["estimator"]["frames"] == doc["frames_used"] == 3
    assert doc["estimator"]["verdict"] == "recalibrate"
    assert doc["estimator_method"].startswith("geometric estimator (lk row matches")
    assert any(n.startswith("uncertain: the network says valid (WODE ") for n in doc["notes"])
    left, right = pairs / "left" / "f00.png", pairs / "right" / "f00.png"  # not shifted
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", ckpt, "--left", left, "--right", right, *TOLERANCE
    )
    assert code == 0, err
    assert "geometric estimator on the same frames: vertical misalignment " in out
    assert out.strip().endswith("overall: valid")
    code, _, err = run_cli(capsys, "check", "--checkpoint", ckpt, "--pairs", pairs, "--rectified")
    assert_one_line_error(code, err, "--rectified is the estimator's alone")


def test_monitor_network_plot(capsys, ckpt, pairs, tmp_path):
    from calq_check.plot import network_series

    plot = tmp_path / "net.png"
    code, out, err = run_cli(capsys, "monitor", pairs, "--checkpoint", ckpt, "--plot", plot,
                             *TOLERANCE)  # fmt: skip
    assert code == 0, err
    assert out.strip().endswith(f"plot: {plot}") and read_image(plot).ndim == 3
    result = check_pairs(ckpt, StreamSource(pairs), rule=rule_tolerance(100.0))
    (series,) = network_series(result.steps)
    assert series.label == "wode" and series.tolerance == 100.0 and series.decided == (2,)
    assert series.high[0] == pytest.approx(series.value[0] + 2 * 1000.0)
