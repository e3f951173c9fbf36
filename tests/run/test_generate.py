"""The generator on real KITTI drive 0048 frames: plan, seeding, labels, determinism, resume.

Small on purpose: 5 raw frames, tiny output sizes (64x24, 128x48), a handful of samples.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI_ROOT

from calq_common.errors import ConfigError
from calq_datagen.geometry.disturbance import sample_disturbance
from calq_datagen.geometry.wode import wode_label
from calq_datagen.run.config import load_config
from calq_datagen.run.generate import RunOptions, generate, prepare_run, run_prepared
from calq_datagen.run.output import PARTIAL_DIR
from calq_datagen.run.plan import disturbance_for, plan_jobs
from calq_datagen.shards import ShardReader, read_manifest, shard_paths
from calq_datagen.shards.verify import verify_dataset

pytestmark = pytest.mark.usefixtures("shared_data")


def kitti_config(**overrides):
    base = {
        "output_size": [64, 24],
        "samples_per_frame": 2,
        "seen_samples_per_frame": 1,
        "samples_per_shard": 3,
    }
    return load_config("kitti_0926", data_root=KITTI_ROOT, overrides={**base, **overrides})


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file of a dataset folder (relative path -> content)."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "stats.png"
    }


@dataclass(frozen=True)
class _FakeFrame:
    frame_id: str
    left_path: str = "l"
    right_path: str = "r"


def test_plan_groups_by_frame_and_numbers_globally():
    frames = {
        "train": [_FakeFrame(f"a{i}") for i in range(3)],
        "test": [_FakeFrame("b0")],
        "seen": [_FakeFrame(f"a{i}") for i in range(3)],
    }
    plan = plan_jobs(frames, {"train": 3, "test": 3, "seen": 1}, 4, "hash")
    assert plan.totals == {"train": 9, "test": 3, "seen": 3, "all": 15}
    assert [j.path for j in plan.jobs] == [
        "train/shard-00000.h5",
        "train/shard-00001.h5",
        "train/shard-00002.h5",
        "test/shard-00000.h5",
        "seen/shard-00000.h5",
    ]
    assert [(j.start, j.stop) for j in plan.jobs] == [(0, 4), (4, 8), (8, 9), (9, 12), (12, 15)]
    first = plan.jobs[0].groups
    assert [(g.frame.frame_id, g.sample_indices) for g in first] == [
        ("a0", (0, 1, 2)),
        ("a1", (3,)),
    ]
    assert [g.sample_indices for g in plan.jobs[-1].groups] == [(12,), (13,), (14,)]
    indices = [k for j in plan.jobs for g in j.groups for k in g.sample_indices]
    assert indices == list(range(15))
    again = plan_jobs(frames, {"train": 3, "test": 3, "seen": 1}, 4, "hash")
    assert [j.fingerprint for j in again.jobs] == [j.fingerprint for j in plan.jobs]
    other = plan_jobs(frames, {"train": 3, "test": 3, "seen": 1}, 4, "other")
    assert other.jobs[0].fingerprint != plan.jobs[0].fingerprint


def test_disturbance_depends_on_seed_and_index_only():
    d_thr = np.full(6, 0.05)
    d = disturbance_for(3, 17, d_thr, 1.5)
    np.testing.assert_array_equal(d, sample_disturbance(np.random.default_rng([3, 17]), d_thr))
    assert not np.array_equal(d, disturbance_for(3, 18, d_thr, 1.5))
    assert not np.array_equal(d, disturbance_for(4, 17, d_thr, 1.5))
    many = np.array([disturbance_for(0, k, d_thr, 1.5) for k in range(200)])
    assert np.abs(many).max() <= 0.075 and np.abs(many).max() > 0.07


def test_kitti_drive_0048_labels_agree_with_disturbances_and_calibration(tmp_path):
    cfg = kitti_config(output_size=[128, 48])
    result = generate(cfg, tmp_path / "ds")
    # 5 frames -> 4 train / 1 test; 2 samples each, 1 seen sample per training frame
    assert result.totals == {"train": 8, "test": 2, "seen": 4, "all": 14}
    manifest = read_manifest(tmp_path / "ds")
    assert manifest["config_hash"] == cfg.config_hash() and manifest["totals"] == result.totals
    assert not (tmp_path / "ds" / PARTIAL_DIR).exists()
    assert verify_dataset(tmp_path / "ds").ok
    d_thr = np.asarray(cfg.d_thr_vector)
    seen_indices = []
    frames_by_split: dict[str, set[str]] = {}
    for path in shard_paths(tmp_path / "ds"):
        with ShardReader(path) as r:
            labels = r.labels()
            calib = r.calibration
            attrs = r.attrs
            assert r.image_shape == (48, 128, 3)
            assert attrs["output_size"] == [128, 48] and attrs["d_thr"] == list(d_thr)
            left, right = r.pair(0)
            assert left.std() > 5 and right.std() > 5  # real image content, not blank
        frames_by_split.setdefault(attrs["split"], set()).update(labels["frame"])
        for i, k in enumerate(labels["sample_index"]):
            seen_indices.append(int(k))
            d = labels["disturbance"][i]
            np.testing.assert_array_equal(d, disturbance_for(cfg.seed, k, d_thr, 1.5))
            assert np.all(np.abs(d) <= 1.5 * d_thr)
            label = wode_label(calib, d, d_thr)
            assert labels["wode"][i] == pytest.approx(label.wode, rel=1e-6)
            assert labels["delta"][i] == pytest.approx(label.delta, rel=1e-12)
            np.testing.assert_allclose(labels["weights"][i], label.weights, rtol=1e-12)
            assert attrs["delta_thr"] == pytest.approx(label.delta_thr, rel=1e-12)
            x, y, w, h = labels["crop"][i]
            assert x >= 0 and y >= 0 and w > 0 and h > 0 and x + w <= 1392 and y + h <= 512
    assert sorted(seen_indices) == list(range(14))
    assert not frames_by_split["train"] & frames_by_split["test"]
    assert frames_by_split["seen"] == frames_by_split["train"]
    assert all(f.startswith("2011_09_26_drive_0048_extract") for f in frames_by_split["train"])


def test_byte_identical_for_workers_and_backends(tmp_path):
    cfg = kitti_config(samples_per_frame=1, seen_samples_per_frame=1, samples_per_shard=2)
    generate(cfg, tmp_path / "w1", RunOptions(workers=1))
    generate(cfg, tmp_path / "w2", RunOptions(workers=2))
    reference = tree_bytes(tmp_path / "w1")
    assert len(reference) == 1 + 5  # manifest + ceil(4/2) + 1 + 2 shards
    assert tree_bytes(tmp_path / "w2") == reference
    pytest.importorskip("distributed")
    generate(cfg, tmp_path / "dask", RunOptions(workers=2, backend="dask"))
    assert tree_bytes(tmp_path / "dask") == reference


def test_rerun_keeps_good_shards_and_remakes_damaged_ones(tmp_path):
    cfg = kitti_config(seen_samples_per_frame=0)
    out = tmp_path / "ds"
    first = generate(cfg, out)
    reference = tree_bytes(out)
    again = generate(cfg, out)
    assert again.generated_shards == 0 and again.kept_shards == len(first.shards)
    victim = out / first.shards[1].path
    victim.write_bytes(victim.read_bytes()[:-10])
    (out / first.shards[2].path).unlink()
    run = prepare_run(cfg, out)
    assert run.total_samples == first.totals["all"]
    remade = sum(first.shards[i].stop - first.shards[i].start for i in (1, 2))
    assert run.kept_samples == run.total_samples - remade
    reported: list[int] = []
    repaired = run_prepared(run, progress=reported.append)
    assert repaired.generated_shards == 2
    assert sorted(reported) == sorted(first.shards[i].count for i in (1, 2))
    assert tree_bytes(out) == reference


def test_other_config_in_existing_output_is_refused(tmp_path):
    out = tmp_path / "ds"
    generate(kitti_config(seen_samples_per_frame=0), out)
    before = tree_bytes(out)
    with pytest.raises(ConfigError, match="holds a dataset of another config"):
        generate(kitti_config(seen_samples_per_frame=0, seed=1), out)
    assert tree_bytes(out) == before
    result = generate(
        kitti_config(seen_samples_per_frame=0, seed=1), out, RunOptions(overwrite=True)
    )
    assert result.kept_shards == 0 and verify_dataset(out).ok
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty and holds no calq dataset"):
        generate(kitti_config(), tmp_path / "other")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from calq_datagen.cli import main; main()", *args]


def test_sigkill_halfway_then_resume_is_byte_identical(tmp_path):
    args = [
        "generate",
        "kitti_0926",
        "--data-root",
        str(KITTI_ROOT),
        "--output-size",
        "64x24",
        "--samples-per-frame",
        "4",
        "--samples-per-shard",
        "1",
        "--no-progress",
    ]
    cfg = load_config(
        "kitti_0926",
        data_root=KITTI_ROOT,
        overrides={"output_size": [64, 24], "samples_per_frame": 4, "samples_per_shard": 1},
    )
    generate(cfg, tmp_path / "full")
    reference = tree_bytes(tmp_path / "full")
    n_shards = len(read_manifest(tmp_path / "full")["shards"])
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        _cli(*args, "--out", str(out)),
        cwd=Path(__file__).resolve().parents[2],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    partial = out / PARTIAL_DIR
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            done = len(list(partial.glob("*-shard-*.json"))) if partial.is_dir() else 0
            if done >= n_shards // 3:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the generator finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert not (out / "manifest.json").exists()
    kept_before = len(list(partial.glob("*-shard-*.json")))
    assert 0 < kept_before < n_shards
    rerun = subprocess.run(
        _cli(*args, "--out", str(out)),
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert rerun.returncode == 0, rerun.stderr
    assert f"({kept_before} kept)" in rerun.stdout
    assert tree_bytes(out) == reference
    assert verify_dataset(out).ok


def _peak_rss_mb(samples_per_frame: int, out: Path) -> float:
    code = (
        "from calq_datagen.run.config import load_config\n"
        "from calq_datagen.run.generate import generate\n"
        f"cfg = load_config('kitti_0926', data_root={str(KITTI_ROOT)!r}).replace("
        f"output_size=None, samples_per_frame={samples_per_frame}, seen_samples_per_frame=0,"
        " samples_per_shard=1000)\n"
        f"r = generate(cfg, {str(out)!r})\n"
        "print(r.totals['all'], r.peak_rss_mb)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    n, peak = proc.stdout.split()
    assert int(n) == 5 * samples_per_frame
    return float(peak)


def test_peak_memory_does_not_grow_with_samples(tmp_path):
    # Full-size (1392x512) samples: 4.3 MB each, so keeping them would add ~65 MB at 4x. One
    # shard per split holds every sample, so the writer's memory is what is measured.
    one = _peak_rss_mb(1, tmp_path / "x1")
    four = _peak_rss_mb(4, tmp_path / "x4")
    assert four <= one * 1.10, (one, four)


def test_wode_of_a_500_sample_synthetic_run_spans_0_to_2():
    """Label-only: the disturbances the synthetic pipeline draws for samples 0..499."""
    from calq_datagen.synthetic import default_calibration

    cfg = load_config("synthetic")
    d_thr = np.asarray(cfg.d_thr_vector)
    calib = default_calibration()
    wode = np.array(
        [
            wode_label(calib, disturbance_for(cfg.seed, k, d_thr, cfg.range_factor), d_thr).wode
            for k in range(500)
        ]
    )
    assert wode.min() < 0.2 and 1.6 < wode.max() < 2.5
    assert 0.5 < np.median(wode) < 1.0
    counts, _ = np.histogram(wode, bins=np.arange(0.0, 2.01, 0.25))
    assert counts.sum() == 500 and np.count_nonzero(counts) >= 7  # no gaps from 0 to 1.75


def test_run_options_refuse_unknown_backend_and_no_workers():
    with pytest.raises(ConfigError, match="backend 'spark'"):
        RunOptions(backend="spark")
    with pytest.raises(ConfigError, match="workers: expected an integer >= 1"):
        RunOptions(workers=0)
    assert RunOptions(workers=2).workers == 2
