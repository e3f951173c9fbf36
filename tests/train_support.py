"""Helpers for the calq_train tests: tiny shard folders written through ShardWriter.

The images are smooth random textures; the right image is the left one shifted down by
``s`` pixels and the label is ``wode = s / 2``, a learnable function of the pair (a vertical
misalignment, like a drifted rig's). With ``harm_labels`` the shards also hold
``misalignment_px = s`` and ``depth_error = 0.01 s^2`` and their ``label_thresholds``
(:data:`THRESHOLDS`). With ``sequence_frames`` the ``sequence`` split comes in groups of that
many consecutive samples sharing one shift, with the per-sample ``sequence_id`` and
``sequence_pos`` of issue 16's contract, added with h5py after the writer (which does not take
them yet); everything else is written by :mod:`calq_datagen.shards`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import h5py
import numpy as np

from calq_datagen import shards
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.shards import (
    SampleRecord,
    ShardLayout,
    ShardWriter,
    sha256_file,
    shard_name,
    write_manifest,
)

MAX_SHIFT = 4
THRESHOLDS = {"wode": 1.0, "misalignment_px": 2.0, "depth_error": 0.04}


def harm_values(shift: int) -> dict[str, float]:
    """The synthetic harm labels of a pair shifted by ``shift`` px."""
    return {"misalignment_px": float(shift), "depth_error": 0.01 * shift**2}


def pinhole_calibration(size: tuple[int, int]) -> StereoCalibration:
    """A distortion-free rig with raw images of ``size`` (w, h) and a 0.5 m baseline."""
    w, h = size
    K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=K,
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([-0.5, 0.0, 0.0]),
        image_size=(w, h),
        source="test pinhole rig",
    )


def shifted_pair(
    rng: np.random.Generator, size: tuple[int, int], channels: int, shift: int
) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) uint8 (h, w, C): a smooth texture and the same texture ``shift`` px lower."""
    w, h = size
    noise = rng.normal(0, 1, (h + MAX_SHIFT, w, channels)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 2.0).reshape(h + MAX_SHIFT, w, channels)
    tex = (tex - tex.min()) / max(float(np.ptp(tex)), 1e-6) * 255.0
    img = tex.astype(np.uint8)
    return img[MAX_SHIFT : MAX_SHIFT + h], img[MAX_SHIFT - shift : MAX_SHIFT - shift + h]


def write_shards(
    root: Path,
    counts: dict[str, int],
    *,
    size: tuple[int, int] = (128, 128),
    channels: int = 1,
    per_shard: int = 8,
    seed: int = 0,
    calibration: StereoCalibration | None = None,
    compression: str | None = None,
    pipeline: dict | None = None,
    harm_labels: bool = False,
    sequence_frames: int = 0,
) -> Path:
    """A dataset folder with ``counts[split]`` samples per split and its manifest; with
    ``sequence_frames`` K, the ``sequence`` split's samples form groups of K consecutive ones
    (the last may be shorter) sharing one shift, with ``sequence_id`` and ``sequence_pos``."""
    root = Path(root)
    calib = calibration or pinhole_calibration(size)
    config = {"name": "test", "output_size": list(size), "alpha": 0.0, "method": "fast"}
    config.update(pipeline or {})
    attrs = {
        "calibration": calib.to_json(),
        "d_thr": [0.05] * 6,
        "delta_thr": 1.0,
        "range_factor": 1.5,
        "seed": seed,
        "output_size": list(size),
        "pipeline": config,
    }
    extra: tuple[str, ...] = ()
    if harm_labels:
        attrs["label_thresholds"] = THRESHOLDS
        extra = ("misalignment_px", "depth_error")
    rng = np.random.default_rng(seed)
    entries, start = [], 0
    w, h = size
    for split, n in counts.items():
        grouped = split == "sequence" and sequence_frames > 0
        group_shifts = rng.integers(0, MAX_SHIFT + 1, size=n) if grouped else None
        for k, s0 in enumerate(range(0, n, per_shard)):
            m = min(per_shard, n - s0)
            path = root / split / shard_name(k)
            with ShardWriter(
                path,
                ShardLayout((h, w, channels), compression, extra),
                capacity=m,
                attrs={**attrs, "split": split},
            ) as writer:
                for i in range(m):
                    shift = int(rng.integers(0, MAX_SHIFT + 1))
                    if group_shifts is not None:
                        shift = int(group_shifts[(s0 + i) // sequence_frames])
                    left, right = shifted_pair(rng, size, channels, shift)
                    writer.append(
                        SampleRecord(
                            left=left,
                            right=right,
                            wode=shift / 2.0,
                            delta=shift / 2.0,
                            disturbance=np.zeros(6),
                            weights=np.zeros(6),
                            crop=(0, 0, w, h),
                            frame=f"{split}/{s0 + i:04d}",
                            sample_index=start + i,
                            extra=harm_values(shift) if harm_labels else {},
                        )
                    )
            digest = writer.sha256
            if grouped:
                digest = _add_sequence_columns(path, np.arange(s0, s0 + m), sequence_frames)
            entries.append(
                {
                    "path": f"{split}/{shard_name(k)}",
                    "split": split,
                    "count": m,
                    "start": start,
                    "stop": start + m,
                    "sha256": digest,
                }
            )
            start += m
    config_json = json.dumps(config, sort_keys=True)
    write_manifest(
        root,
        {
            "schema_version": shards.SCHEMA_VERSION,  # looked up now: tests patch it
            "calq_version": "test",
            "config": config,
            "config_hash": hashlib.sha256(config_json.encode()).hexdigest(),
            "shards": entries,
            "totals": {**{s: int(n) for s, n in counts.items()}, "all": int(sum(counts.values()))},
        },
    )
    return root


def _add_sequence_columns(path: Path, positions: np.ndarray, frames: int) -> str:
    """Add ``sequence_id`` (position // frames) and ``sequence_pos`` (position % frames), int32,
    to a finished shard; its new sha256."""
    with h5py.File(path, "a") as f:
        f.create_dataset("sequence_id", data=(positions // frames).astype(np.int32))
        f.create_dataset("sequence_pos", data=(positions % frames).astype(np.int32))
    return sha256_file(path)


_RUNS: dict[str, Path] = {}


def trained_run(tmp_path_factory) -> Path:
    """A run folder (best.pt, last.pt, metrics.csv) of 1 epoch on a tiny set with a seen
    split, trained once per test session; ``run.parent / "shards"`` holds its data."""
    if "tiny" not in _RUNS:
        from calq_train.config import load_config
        from calq_train.fit import fit

        base = tmp_path_factory.mktemp("trained")
        root = write_shards(base / "shards", {"train": 8, "test": 6, "seen": 4}, seed=7)
        config = load_config(None, {"epochs": 1, "batch_size": 4, "workers": 0})
        fit(root, base / "run", config, log=lambda s: None)
        _RUNS["tiny"] = base / "run"
    return _RUNS["tiny"]


def kitti_run(tmp_path_factory) -> Path:
    """Shards made by the generator from the real KITTI drive 0048 raw frames (5 frames,
    quarter size 348x128), and a 1-epoch run on them, once per session. Returns the run
    folder; ``run.parent / "shards"`` holds the data."""
    if "kitti" not in _RUNS:
        from conftest import KITTI_ROOT

        from calq_datagen.run.config import from_dict
        from calq_datagen.run.generate import generate
        from calq_train.config import load_config
        from calq_train.fit import fit

        base = tmp_path_factory.mktemp("kitti")
        pipeline = from_dict(
            {
                "name": "kitti_test",
                "source": {"kind": "kitti", "root": str(KITTI_ROOT), "prefer": "extract"},
                "d_thr": 0.05,
                "samples_per_frame": 2,
                "seen_samples_per_frame": 1,
                "output_size": [348, 128],
                "samples_per_shard": 4,
            },
            where="test pipeline",
        )
        generate(pipeline, base / "shards")
        config = load_config(None, {"epochs": 1, "batch_size": 4, "workers": 0})
        fit(base / "shards", base / "run", config, log=lambda s: None)
        _RUNS["kitti"] = base / "run"
    return _RUNS["kitti"]
