"""Golden datasets: small generations whose shard and manifest sha256 are pinned, so that a
change anywhere on the data path (source, geometry, labels, shard writer, manifest) shows.

The KITTI case was recorded before the issue 13 redesign; the synthetic case renders its own
tiny sequence and so runs without ../shared/data. Both write into ``tmp_path``, a folder other
than the one they were recorded in: the manifest does not depend on the output folder.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from conftest import KITTI_ROOT, REPO_ROOT

from calq_datagen.cli import main

# `calq-datagen generate pipelines/kitti_0926.yaml --data-root ../shared/data/kitti` from the
# repository root (the manifest records the data root as given).
KITTI_0926 = {
    "manifest.json": "ec5f4c838f0eae218ed3c03d3b524f6a91fea7516172446d846144a38220bf42",
    "seen/shard-00000.h5": "a597db84943d511064e55cd92a2180410dd8d8a61fdb68d1bd8c76e88c2d4450",
    "test/shard-00000.h5": "bb2254179be5f63945c029e584684e46a862297a91dfa592f457f64ac1ff519d",
    "train/shard-00000.h5": "894e9ef2750084335a5403d81e03f494f6f55535f6aa475f9aa35b0ba78b4912",
}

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
TINY_SYNTHETIC = {
    "manifest.json": "c0fb23942745f7d74b85774c4dec285f528f556f43f5d4e8fc65e1b44c313d73",
    "seen/shard-00000.h5": "ca37409eb9f46233af50074b32c0af11047d44e67e90f8f31dd4d3ac1ff292b2",
    "test/shard-00000.h5": "6b3ca54553527667fc77bbc59512e50ae578b7344d3f0dcebb06dc646f307b0b",
    "train/shard-00000.h5": "27b944ba960f78699df9cd460aa17b2cc1df3576b90aaf6918eb07feffca3d12",
    "train/shard-00001.h5": "2f0525e54a63b0b9f97fcfdb62728cb5f3a968b6f310c08554dd79f2905463e2",
    "train/shard-00002.h5": "db30aca75a5a26b7143082d6082e41610ce55b99f5e7a1791e531627dd82f884",
}


def _generate(args: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["generate", *args, "--no-progress"])
    assert exc.value.code in (0, None)


def _hashes(out: Path) -> dict[str, str]:
    """sha256 of manifest.json and every shard under ``out``, by path relative to ``out``."""
    files = [out / "manifest.json", *sorted(out.rglob("*.h5"))]
    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in files
    }


def test_kitti_0926_is_byte_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if not KITTI_ROOT.is_dir():
        pytest.skip(f"KITTI excerpt not found at {KITTI_ROOT}")
    monkeypatch.chdir(REPO_ROOT)
    out = tmp_path / "kitti"
    _generate(
        ["pipelines/kitti_0926.yaml", "--data-root", "../shared/data/kitti", "--out", str(out)]
    )
    assert _hashes(out) == KITTI_0926


def test_tiny_synthetic_is_byte_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("tiny.yaml").write_text(TINY_SYNTHETIC_YAML)
    _generate(["tiny.yaml", "--out", "out"])
    assert _hashes(tmp_path / "out") == TINY_SYNTHETIC
