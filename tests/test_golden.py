"""Golden datasets: small generations whose shard and manifest sha256 are pinned, so that a
change anywhere on the data path (source, geometry, labels, shard writer, manifest) shows.

The synthetic case renders its own tiny sequence and so runs without ../shared/data. Both write
into ``tmp_path``, a folder other than the one they were recorded in: the manifest does not
depend on the output folder.

The file hashes were re-pinned for shard schema version 2 (new datasets R1..P2, new attributes,
the version in each shard's fingerprint). The content of version 1 is pinned apart from the
schema, by array: the hashes of the version 1 datasets (images and labels) of both cases were
recorded before the issue 13 redesign (the code in /work/wt-old) and must never change in paper
geometry.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import KITTI_ROOT, REPO_ROOT

from calq_datagen.cli import main

# `calq-datagen generate pipelines/kitti_0926.yaml --data-root ../shared/data/kitti` from the
# repository root (the manifest records the data root as given).
KITTI_0926 = {
    "manifest.json": "3dc6e9a51c2602bb8288576e57ec67e0952fe0fe70815392db960e5379cae5af",
    "seen/shard-00000.h5": "3e0423651d32bd2e9abc9333f1a76f0c29c668c1d04d117619b940f919c3f70d",
    "test/shard-00000.h5": "1928352984a31e2b3b87e62202b526e6be1030aa34031418505adbb35d255b10",
    "train/shard-00000.h5": "6f4474327bdcbfb4cbb9dbf6b3a186b8a9ebe96be1df882fe94818f1b8c543e5",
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
    "manifest.json": "d1660e8b6b69ee69ee9f6ae749b1c209d953cf2e3c92d9edf2c82edeebe27454",
    "seen/shard-00000.h5": "65a0504d4b6857e466fb8886ee2ed8beb157c01146adfe4673f4ad59b0af32f3",
    "test/shard-00000.h5": "dbbd5ba0c473ed919ca80bc7064a5787fc6f66efa3d2f1789822cbfe71f50bf5",
    "train/shard-00000.h5": "4fbd7ec8ae62ebe26df37748ca560b44de508abe393b59b0d30fadc21c9186de",
    "train/shard-00001.h5": "ed3ff912d4e0a07c4d2acc6735a87177c5a06978888d44309612e2b292e891ac",
    "train/shard-00002.h5": "0c2f3cad5344d41ba3d882db98cf8e9984899f5c176a4c2615d283ac7adccf1b",
}


# sha256 over the version 1 datasets of each shard (:func:`_v1_hashes`), pre-redesign values.
V1_DATASETS = (
    "left",
    "right",
    "wode",
    "delta",
    "disturbance",
    "weights",
    "crop",
    "frame",
    "sample_index",
)
KITTI_0926_V1 = {
    "seen/shard-00000.h5": "7918e808b1d301738ad79b7b1f743c846489fc92931949152b1ee068d18f0162",
    "test/shard-00000.h5": "740008a6152d1b23baf5f570aa0b506c21efcafe0f42904735fe45c22559627f",
    "train/shard-00000.h5": "f6973039ff28d60d8446fb6e11be25b6a6e874ef58acc47c8648fbdea58000fa",
}
TINY_SYNTHETIC_V1 = {
    "seen/shard-00000.h5": "6f77c589bd4dc50badd2cb30abe28d61aaa66d5750baa32922076c392442808b",
    "test/shard-00000.h5": "047b763587a220630566f831fdf66f52d9b03e911988c7a011fd6fb0fab9b500",
    "train/shard-00000.h5": "6ac6cb021fc79b269eeaa69c27de4cbd9478d6f09d41869f0ee3018034a34cb5",
    "train/shard-00001.h5": "7da2cf056c635fac86b1bb7e1fc18e75cdb7d51ae22997dd8ba0d5f5d6e31091",
    "train/shard-00002.h5": "13ed121f7299824c7713933c9bffecd0672a51e92d0d4d88e9571e6c0bdc2497",
}


def v1_hashes(out: Path) -> dict[str, str]:
    """Per shard, sha256 over each version 1 dataset's name, dtype, shape and values."""
    hashes = {}
    for path in sorted(out.rglob("*.h5")):
        h = hashlib.sha256()
        with h5py.File(path) as f:
            for key in V1_DATASETS:
                a = np.asarray(f[key].asstr()[()] if key == "frame" else f[key][()])
                h.update(f"{key}{a.dtype}{a.shape}".encode())
                data = "\n".join(a.tolist()).encode() if key == "frame" else a.tobytes()
                h.update(data)
        hashes[path.relative_to(out).as_posix()] = h.hexdigest()
    return hashes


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
    assert v1_hashes(out) == KITTI_0926_V1
    assert _hashes(out) == KITTI_0926


def test_tiny_synthetic_is_byte_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("tiny.yaml").write_text(TINY_SYNTHETIC_YAML)
    _generate(["tiny.yaml", "--out", "out"])
    assert v1_hashes(tmp_path / "out") == TINY_SYNTHETIC_V1
    assert _hashes(tmp_path / "out") == TINY_SYNTHETIC
