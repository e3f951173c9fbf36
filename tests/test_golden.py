"""Golden datasets: small generations whose content is pinned, so that a change anywhere on the
data path (source, geometry, labels, shard writer, manifest) shows.

They are compared by content with stated tolerances (:mod:`golden_support`), not by file hash:
the float64 geometry runs through OpenBLAS, whose kernel differs per CPU and rounds the last bits
differently. Measured: the SkylakeX kernel (the Intel Xeon of BENCHMARKS) reproduces the old file
hashes byte for byte, and the Haswell kernel (this AMD EPYC's) moves labels and matrices by up to
3e-9 relatively; the references in ``tests/golden/`` were recorded with the Haswell kernel, and
``OPENBLAS_CORETYPE=SkylakeX pytest tests/test_golden.py`` passes too (both CPUs' values). Byte
identity stays the promise on one machine: any worker count, either backend, resume
(``tests/run``).

The synthetic case renders its own tiny sequence and so runs without ../shared/data. Both write
into ``tmp_path``, a folder other than the one they were recorded in: the manifest does not
depend on the output folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI_ROOT, KITTI_VIEW, REPO_ROOT
from golden_support import PIXEL_TOL, RTOL, compare, load, snapshot

from calq_datagen.cli import main

# `calq-datagen generate pipelines/kitti_0926.yaml --data-root data/test-views/kitti` from the
# repository root (the manifest records the data root as given; conftest makes that folder: the
# excerpt's drive 0048 alone).
GOLDEN = Path(__file__).parent / "golden"
KITTI_0926 = GOLDEN / "kitti_0926.npz"

# The synthetic source rendered at 232x86 (5 frames), 19 samples of 116x43 in 5 shards.
TINY_SYNTHETIC_YAML = """\
name: synthetic_tiny
source:
  kind: synthetic
  root: frames
  frames: 5
  seed: 0
  image_size: [232, 86]
d_thr: 0.05
range_factor: 1.5
samples_per_frame: 3
seen_samples_per_frame: 1
output_size: [116, 43]
alpha: 0.0
split: {ratio: 0.6, seed: 0}
samples_per_shard: 4
compression: none
seed: 0
labels: [wode]
method: fast
"""
TINY_SYNTHETIC = GOLDEN / "tiny_synthetic.npz"


def _generate(args: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["generate", *args, "--no-progress"])
    assert exc.value.code in (0, None)


def test_kitti_0926_matches_golden(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if not KITTI_ROOT.is_dir():
        pytest.skip(f"KITTI excerpt not found at {KITTI_ROOT}")
    monkeypatch.chdir(REPO_ROOT)
    out = tmp_path / "kitti"
    _generate(["pipelines/kitti_0926.yaml", "--data-root", KITTI_VIEW, "--out", str(out)])
    assert compare(snapshot(out), load(KITTI_0926)) == []


def test_tiny_synthetic_matches_golden(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("tiny.yaml").write_text(TINY_SYNTHETIC_YAML)
    _generate(["tiny.yaml", "--out", "out"])
    assert compare(snapshot(tmp_path / "out"), load(TINY_SYNTHETIC)) == []


# -- the comparison itself fails on a real change -------------------------------------------------


def _changed(ref: dict[str, np.ndarray], key: str, index: int, delta: float) -> dict:
    got = {k: v.copy() for k, v in ref.items()}
    flat = got[key].reshape(-1)
    flat[index] = flat[index] + (delta if got[key].dtype.kind == "f" else np.uint8(delta))
    return got


@pytest.mark.parametrize(
    ("golden", "key"),
    [
        (TINY_SYNTHETIC, "train/shard-00001.h5/left"),
        (KITTI_0926, "test/shard-00000.h5/right#probe"),
    ],
)
def test_one_pixel_beyond_the_tolerance_fails(golden: Path, key: str) -> None:
    ref = load(golden)
    i = int(np.argmax(ref[key].reshape(-1) < 250))
    assert compare(_changed(ref, key, i, PIXEL_TOL), ref) == []
    problems = compare(_changed(ref, key, i, PIXEL_TOL + 1), ref)
    assert len(problems) == 1 and problems[0].startswith(key)


@pytest.mark.parametrize("golden", [TINY_SYNTHETIC, KITTI_0926])
def test_one_label_beyond_the_tolerance_fails(golden: Path) -> None:
    ref = load(golden)
    key = "test/shard-00000.h5/delta"  # float64: a relative 1e-9 of its largest value
    scale = float(np.max(np.abs(ref[key])))
    assert compare(_changed(ref, key, 0, 0.5 * RTOL * scale), ref) == []
    problems = compare(_changed(ref, key, 0, 2 * RTOL * scale), ref)
    assert len(problems) == 1 and problems[0].startswith(key)
    key = "test/shard-00000.h5/wode"  # float32: one unit in the last place
    ulp = float(np.spacing(ref[key][0]))
    assert compare(_changed(ref, key, 0, ulp), ref) == []
    problems = compare(_changed(ref, key, 0, 2 * ulp), ref)
    assert len(problems) == 1 and problems[0].startswith(key)


def test_a_changed_frame_or_index_fails() -> None:
    ref = load(TINY_SYNTHETIC)
    key = "test/shard-00000.h5/sample_index"
    assert compare(dict(ref, **{key: ref[key] + 1}), ref)[0].startswith(key)
    key = "test/shard-00000.h5/frame"
    frames = ref[key].astype(object)
    frames[0] = frames[0] + "x"
    assert compare(dict(ref, **{key: frames.astype(str)}), ref)[0].startswith(key)
