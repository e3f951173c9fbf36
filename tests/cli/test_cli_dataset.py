"""``calq-datagen generate / stats / verify / inspect`` end to end, and the bad-input paths."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI_CALIB, KITTI_EXTRACT, KITTI_ROOT, REPO_ROOT

from calq_datagen.cli import main
from calq_datagen.cli.dataset import rendering_progress
from calq_datagen.geometry.wode import wode_label
from calq_datagen.run.config import load_config
from calq_datagen.run.plan import disturbance_for
from calq_datagen.shards import ShardReader, read_manifest, shard_paths

pytestmark = pytest.mark.usefixtures("shared_data")
TINY = ["--output-size", "64x24", "--samples-per-frame", "2", "--no-progress"]
DRIVE = KITTI_EXTRACT.name


def run(capsys, *args: str) -> tuple[int, str, str]:
    """Run the CLI in-process; (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as info:
        main(list(args))
    captured = capsys.readouterr()
    return info.value.code, captured.out, captured.err


def kitti_copy(tmp_path: Path) -> Path:
    """A KITTI root holding drive 0048 as symlinks, so single images can be broken."""
    root = tmp_path / "kitti"
    date = root / KITTI_CALIB.parent.name
    date.mkdir(parents=True)
    (date / KITTI_CALIB.name).symlink_to(KITTI_CALIB)
    for src in KITTI_EXTRACT.rglob("*"):
        dst = date / DRIVE / src.relative_to(KITTI_EXTRACT)
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(src)
    return root


def assert_nothing_half_written(out: Path) -> None:
    if out.exists():
        leftovers = [p for p in out.rglob("*") if ".tmp-" in p.name]
        assert leftovers == []


def test_end_to_end_generate_stats_verify_inspect(tmp_path, capsys):
    out = tmp_path / "ds"
    code, text, _ = run(
        capsys, "generate", "kitti_0926", "--data-root", str(KITTI_ROOT), "--out", str(out), *TINY
    )
    assert code == 0
    assert "18 samples (train 8, test 2, seen 8)" in text and "samples/s" in text
    args = ["generate", "kitti_0926", "--data-root", str(KITTI_ROOT), "--out", str(out), *TINY]
    code, text, _ = run(capsys, *args, "--json")  # the same command again: resumes, all kept
    summary = json.loads(text)
    assert code == 0 and summary["generated_shards"] == 0 and summary["kept_shards"] == 3
    assert summary["totals"]["all"] == 18 and len(summary["config_hash"]) == 64
    code, text, _ = run(capsys, "stats", "--shards", str(out), "--plot", str(out / "stats.png"))
    assert code == 0 and "[train] 8 samples, images 64x24x3" in text and "wode min" not in text
    assert "  wode                  median " in text and "(--full: every table)" in text
    assert len(text.splitlines()) == 2 + 3 * 3  # header, per split: its line, wode, flatness; plot
    assert (out / "stats.png").read_bytes()[:4] == b"\x89PNG"
    code, full, _ = run(capsys, "stats", "--shards", str(out), "--full")
    assert code == 0 and "wode min" in full and "#" in full  # percentiles and histograms
    code, text, _ = run(capsys, "stats", "--shards", str(out), "--json")
    stats = json.loads(text)
    assert code == 0 and stats["total"] == 18 and stats["splits"]["seen"]["n"] == 8
    code, text, _ = run(capsys, "stats", "--shards", str(shard_paths(out, "test")[0]))
    assert code == 0 and "[test] 2 samples" in text
    code, text, _ = run(capsys, "verify", "--shards", str(out))
    assert code == 0 and text.startswith("ok")
    code, text, _ = run(capsys, "verify", "--shards", str(out), "--json")
    assert code == 0 and json.loads(text) == {
        "ok": True,
        "checked": 3,
        "checksums": True,
        "bad": {},
    }
    code, text, _ = run(
        capsys, "inspect", "--shards", str(out), "--index", "3", "--out", str(tmp_path / "p.png")
    )
    assert code == 0 and "wode" in text and (tmp_path / "p.png").is_file()
    args = ["inspect", "--shards", str(out), "--index", "3", "--out", str(tmp_path / "q.png")]
    code, record, _ = run(capsys, *args, "--json")
    doc = json.loads(record)
    assert code == 0 and doc["png"] == str(tmp_path / "q.png") and len(doc["disturbance"]) == 6
    assert f"{doc['wode']:.4f}" in text
    # the stored label of sample 3 is WODE of disturbance_for(seed, 3) with the calibration
    cfg = load_config("kitti_0926", data_root=KITTI_ROOT)
    d = disturbance_for(cfg.seed, 3, cfg.d_thr_vector, cfg.range_factor)
    stored = float(text.split("wode ")[1].split()[0])
    from calq_datagen.formats import load_calibration

    expected = wode_label(load_calibration(KITTI_CALIB), d, np.asarray(cfg.d_thr_vector)).wode
    assert stored == pytest.approx(expected, abs=1e-4)


def test_flipped_byte_is_caught_by_verify(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["generate", "kitti_0926", "--data-root", str(KITTI_ROOT), "--out", str(out), *TINY]
    assert run(capsys, *args, "--samples-per-shard", "4")[0] == 0
    shard = shard_paths(out, "train")[1]
    data = bytearray(shard.read_bytes())
    data[len(data) * 2 // 3] ^= 0x10
    shard.write_bytes(bytes(data))
    code, text, _ = run(capsys, "verify", "--shards", str(out))
    assert code == 1
    assert "1 bad shard(s)" in text and "train/shard-00001.h5" in text and "checksum" in text
    code, text, _ = run(capsys, "verify", "--shards", str(out), "--json")
    doc = json.loads(text)
    assert code == 1 and not doc["ok"] and list(doc["bad"]) == ["train/shard-00001.h5"]


def test_missing_data_root_exit_2_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DATA_ROOT", raising=False)
    out = tmp_path / "ds"
    code, _, err = run(capsys, "generate", "kitti_0926", "--out", str(out), *TINY)
    assert code == 2 and err.count("\n") == 1 and "DATA_ROOT" in err
    assert not out.exists()


def test_unknown_pipeline_key_exit_2(tmp_path, capsys):
    text = (REPO_ROOT / "pipelines" / "kitti_0926.yaml").read_text() + "sample_per_frame: 3\n"
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    code, _, err = run(
        capsys, "generate", str(bad), "--data-root", "x", "--out", str(tmp_path / "o")
    )
    assert code == 2 and err.count("\n") == 1 and "unknown key 'sample_per_frame'" in err
    assert not (tmp_path / "o").exists()


def test_corrupt_png_stops_naming_the_file_or_is_skipped(tmp_path, capfd):
    capsys = capfd  # file-descriptor level: OpenCV's own logging must not add lines
    root = kitti_copy(tmp_path)
    bad = root / "2011_09_26" / DRIVE / "image_02" / "data" / "0000000007.png"
    bad.unlink()
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 200)
    out = tmp_path / "ds"
    args = ["generate", "kitti_0926", "--data-root", str(root), "--out", str(out), *TINY]
    code, _, err = run(capsys, *args, "--samples-per-shard", "1")
    assert code == 2 and err.count("\n") == 1 and "0000000007.png" in err
    assert not (out / "manifest.json").exists()
    assert_nothing_half_written(out)
    code, text, _ = run(capsys, *args, "--samples-per-shard", "1", "--skip-bad", "--overwrite")
    assert code == 0 and "skipped 1 unreadable frame(s)" in text
    manifest = read_manifest(out)
    skipped = f"{DRIVE}/0000000007"
    assert manifest["skipped_frames"] == [skipped]
    # 2 samples of the frame are lost, and 2 seen samples more when it is a training frame
    assert manifest["totals"]["all"] in (14, 16)
    frames = set()
    for path in shard_paths(out):
        with ShardReader(path) as r:
            frames |= set(r.labels()["frame"])
    assert skipped not in frames and len(frames) == 4
    # skipping is deterministic: the same bytes with two workers
    out2 = tmp_path / "ds2"
    args2 = ["generate", "kitti_0926", "--data-root", str(root), "--out", str(out2), *TINY]
    assert run(capsys, *args2, "--samples-per-shard", "1", "--skip-bad", "--workers", "2")[0] == 0
    assert _tree(out2) == _tree(out)


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_missing_right_image_exit_2(tmp_path, capsys):
    root = kitti_copy(tmp_path)
    (root / "2011_09_26" / DRIVE / "image_03" / "data" / "0000000006.png").unlink()
    out = tmp_path / "ds"
    args = ["generate", "kitti_0926", "--data-root", str(root), "--out", str(out), *TINY]
    code, _, err = run(capsys, *args)
    assert code == 2 and err.count("\n") == 1 and "0000000006" in err
    assert not (out / "manifest.json").exists()
    assert_nothing_half_written(out)


def test_unwritable_output_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    args = ["generate", "kitti_0926", "--data-root", str(KITTI_ROOT), *TINY]
    code, _, err = run(capsys, *args, "--out", str(blocker / "ds"))
    assert code == 2 and err.count("\n") == 1 and str(blocker) in err
    if os.geteuid() != 0:  # root ignores permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        code, _, err = run(capsys, *args, "--out", str(ro))
        assert code == 2 and "not writable" in err


def test_existing_output_with_other_config_exit_2(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["generate", "kitti_0926", "--data-root", str(KITTI_ROOT), "--out", str(out), *TINY]
    assert run(capsys, *args)[0] == 0
    before = read_manifest(out)
    code, _, err = run(capsys, *args, "--seed", "9")
    assert code == 2 and err.count("\n") == 1 and "another config" in err
    assert read_manifest(out) == before
    assert run(capsys, "verify", "--shards", str(out))[0] == 0


def test_bad_stats_and_inspect_arguments_exit_2(tmp_path, capsys):
    code, _, err = run(capsys, "stats", "--shards", str(tmp_path))
    assert code == 2 and "no shards found" in err
    code, _, err = run(capsys, "verify", "--shards", str(tmp_path / "missing"))
    assert code == 2
    junk = tmp_path / "shard-00000.h5"
    junk.write_bytes(b"junk")
    code, _, err = run(
        capsys, "inspect", "--shards", str(junk), "--index", "0", "--out", str(tmp_path / "x.png")
    )
    assert code == 2 and "not a readable HDF5 shard" in err


@pytest.mark.slow
def test_make_dataset_kitti_0926(tmp_path):
    """`make dataset SEQ=kitti_0926 DATA_ROOT=../shared/data/kitti` on drive 0048."""
    if shutil.which("make") is None:
        pytest.skip("make not installed")
    out = tmp_path / "kitti_0926"
    proc = subprocess.run(
        ["make", "dataset", "SEQ=kitti_0926", f"DATA_ROOT={KITTI_ROOT}", f"OUT={out}"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "[train]" in proc.stdout and (out / "stats.png").is_file()
    assert read_manifest(out)["totals"]["all"] == 5 * 8 + 4 * 2


def test_rendering_bar_appears_only_once_rendering_starts(capsys):
    synthetic = load_config(str(REPO_ROOT / "pipelines" / "synthetic.yaml"))
    with rendering_progress(synthetic, enabled=True) as rendered:
        assert rendered is not None
        assert capsys.readouterr().err == ""  # an already rendered sequence shows no bar
        rendered(3)
    err = capsys.readouterr().err
    assert "rendering" in err and f"3/{synthetic.source.frames}" in err and "pair" in err
    with rendering_progress(synthetic, enabled=False) as rendered:
        assert rendered is None
    kitti = load_config("kitti_0926", data_root=KITTI_ROOT)
    with rendering_progress(kitti, enabled=True) as rendered:
        assert rendered is None


def test_generate_geometry_option_makes_a_drift_dataset_of_a_real_source(tmp_path, capsys):
    """``--geometry drift`` on the KITTI excerpt: the depth from SGBM, one fixed crop."""
    out = tmp_path / "drift"
    argv = ["generate", "kitti_0926", "--data-root", str(KITTI_ROOT), "--out", str(out)]
    code, _, err = run(capsys, *argv, "--geometry", "drift", *TINY)
    assert code == 0, err
    crops, fixed = set(), set()
    for path in shard_paths(out):
        with ShardReader(path) as r:
            assert r.attrs["geometry"] == "drift"
            fixed.add(tuple(r.attrs["drift_crop"]))
            crops |= {tuple(int(v) for v in c) for c in r.labels()["crop"]}
    assert len(fixed) == 1 and crops == fixed
    code, _, err = run(capsys, *argv, "--geometry", "sideways", *TINY)
    assert code == 2 and "--geometry" in err and len(err.strip().splitlines()) == 1
