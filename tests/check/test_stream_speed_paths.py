"""The estimator's fast paths give what the plain ones give (issue 27 section 3): a stream that
reads and matches the next frame in a worker thread yields the same steps as the sequential one
(estimates, skips, repeats, decisions), the LK track back run only for the forward tracks that
survive gives the same matches, :func:`calq_check.frames.prefetched` keeps order and raises each
item's error in its turn, ``calq-check`` limits numpy's BLAS threads unless told otherwise, and
``monitor --kind kitti_odometry`` reads the shared KITTI odometry excerpt (skipped without it).
No timings here: ``python -m bench.estimator_speed`` measures them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_cli_check import run_cli

from calq_check import matching
from calq_check.aggregate import StreamOptions
from calq_check.frames import StreamSource, prefetched
from calq_check.matching import MatchSettings, match_rows
from calq_check.rowstream import RowMethod, RowSettings, RowStep, RowStream
from calq_common.images import write_image
from calq_datagen.formats import write_json
from calq_datagen.geometry.epipolar import RowMatches
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

SIZE = (464, 172)
EXCERPT = Path(__file__).resolve().parents[2].parent / "shared/data/kitti_odometry"


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> Path:
    """A folder of 7 raw pairs: new views, a repeat of the one before (f02), an unreadable
    left image (f04) and a blank pair (f05), with its calibration.json."""
    root = tmp_path_factory.mktemp("speed")
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, seed=0)
    views = [0, 4, 4, 8, 12, 16, 20]
    for i, t in enumerate(views):
        for side in ("left", "right"):
            (root / side).mkdir(parents=True, exist_ok=True)
            write_image(root / side / f"f{i:02d}.png", renderer.render(t, side))
    (root / "left" / "f04.png").write_bytes(b"not a png")
    for side in ("left", "right"):
        write_image(root / side / "f05.png", np.full((SIZE[1], SIZE[0]), 90, np.uint8))
    write_json(root / "calibration.json", calib)
    return root


def _steps(root: Path, ahead: int, options: StreamOptions, **tolerances: float) -> list[RowStep]:
    method = RowMethod(RowSettings(tolerances=tolerances))
    return list(RowStream(method, StreamSource(root), None, options, ahead=ahead))


def _same(a: list[RowStep], b: list[RowStep]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.index, x.name, x.window_start, x.decided, x.added, x.skipped) == (
            y.index,
            y.name,
            y.window_start,
            y.decided,
            y.added,
            y.skipped,
        )
        assert (x.frames, x.repeats, x.skips) == (y.frames, y.repeats, y.skips)
        if x.estimate is None or y.estimate is None:
            assert x.estimate is y.estimate is None
            continue
        assert x.estimate.to_dict() == y.estimate.to_dict()  # drift, sigma, labels, verdict


@pytest.mark.parametrize(
    "options",
    [
        StreamOptions(stop_at_decision=False),
        StreamOptions(continuous=True),
        StreamOptions(stop_at_decision=False, max_frames=3),
    ],
    ids=["all", "continuous", "max-frames"],
)
def test_the_threaded_stream_gives_the_sequential_steps(live, options):
    sequential = _steps(live, 0, options, misalignment_px=0.05)
    for ahead in (1, 2):
        _same(sequential, _steps(live, ahead, options, misalignment_px=0.05))
    if options.max_frames is None:
        assert sequential[2].added is not None and not sequential[2].added.new_view  # a repeat
        assert "not a readable image" in sequential[4].skipped
        assert "blank or textureless" in sequential[5].skipped


def test_the_threaded_stream_stops_at_the_same_decision(live):
    sequential = _steps(live, 0, StreamOptions())
    threaded = _steps(live, 1, StreamOptions())
    _same(sequential, threaded)
    assert threaded[-1].decided


def _refined_both_ways(gl, gr, left, s: MatchSettings) -> RowMatches:
    """The matches of tracking every point back (the code before the survivors-only track)."""
    gr = matching.exposure_matched(gr, gl)
    fwd, ok_f = matching._track(gl, gr, left, left.copy(), s)
    back, ok_b = matching._track(gr, gl, fwd, left, s)
    fb = np.hypot(*(back - left).T)
    dy, disp = fwd[:, 1] - left[:, 1], left[:, 0] - fwd[:, 0]
    h, w = gr.shape
    inside = (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
    keep = ok_f & ok_b & (fb < s.fb_px) & (np.abs(dy) <= s.band_px) & (disp >= 0) & inside
    return RowMatches(left[keep].astype(np.float64), fwd[keep].astype(np.float64))


@pytest.mark.parametrize("band", [8.0, 2.0])
def test_the_track_back_of_the_survivors_alone_gives_the_same_matches(band):
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, seed=0)
    drifted = renderer.drifted(np.array([0.0, 0.0, 0.0, 0.004, 0.0, 0.0]))  # some leave the band
    s = MatchSettings(band_px=band)
    left, right = renderer.render(0), drifted.render(0, "right")
    gl, gr = matching._gray("left", left), matching._gray("right", right)
    pts = matching._corners(gl, s)
    want = _refined_both_ways(gl, gr, pts, s)
    got = match_rows(left, right, s)
    assert len(got) > 50 and len(got) < len(pts)
    np.testing.assert_array_equal(got.left, want.left)
    np.testing.assert_array_equal(got.right, want.right)


def test_prefetched_keeps_order_raises_in_turn_and_reads_at_most_ahead():
    seen: list[int] = []

    def work(i: int) -> int:
        seen.append(i)
        if i == 2:
            raise ValueError("two")
        return 10 * i

    for ahead in (0, 1, 3):
        seen.clear()
        out = []
        for item, fut in prefetched(range(6), work, ahead):
            try:
                out.append((item, fut.result()))
            except ValueError as exc:
                out.append((item, str(exc)))
        assert out == [(0, 0), (1, 10), (2, "two"), (3, 30), (4, 40), (5, 50)]
        assert sorted(seen) == list(range(6))
    seen.clear()
    stream = prefetched(range(100), work, 1)
    item, fut = next(stream)
    assert (item, fut.result()) == (0, 0)
    stream.close()
    assert max(seen) <= 2  # the one asked for and at most `ahead` (+ one being submitted)


def _blas_env(extra: dict[str, str]) -> str:
    code = (
        "import os, calq_check.cli as c; c.limit_blas_threads(); "
        "print(os.environ.get('OPENBLAS_NUM_THREADS'))"
    )
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"} | extra
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return done.stdout.strip()


def test_calq_check_limits_blas_threads_unless_told():
    assert _blas_env({}) == "1"
    assert _blas_env({"OPENBLAS_NUM_THREADS": "2"}) == "2"


@pytest.mark.skipif(not (EXCERPT / "KITTI_sequence_2").is_dir(), reason="no KITTI excerpt")
def test_monitor_reads_the_kitti_odometry_excerpt_by_its_kind(capsys, tmp_path):
    seq = shutil.copytree(
        EXCERPT / "KITTI_sequence_2",
        tmp_path / "KITTI_sequence_2",
        ignore=lambda d, names: [n for n in names if n.endswith(".png") and n > "000002.png"],
    )
    code, out, err = run_cli(
        capsys, "monitor", seq, "--kind", "kitti_odometry", "--rectified", "--continuous"
    )
    assert code == 0, err
    assert "summary: 3 frames read" in out and "overall: valid" in out
