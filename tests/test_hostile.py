"""Issue 18 end to end, as a hostile user: kill a running ``generate`` (and check that its
workers go too), a second run on a locked folder, ``--overwrite`` on the user's own files, and
corrupted data met by ``verify``, ``fit`` and ``generate``. A tiny KITTI dataset (64x24)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import KITTI_ROOT, REPO_ROOT

from calq_common.lock import folder_lock

pytestmark = pytest.mark.usefixtures("shared_data")

ENV = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
DATAGEN = [sys.executable, "-c", "from calq_datagen.cli import main; main()"]
TRAIN = [sys.executable, "-c", "from calq_train.cli import main; main()"]
TINY = [
    "generate",
    "kitti_0926",
    "--data-root",
    str(KITTI_ROOT),
    "--max-frames",
    "5",
    "--samples-per-frame",
    "16",
    "--samples-per-shard",
    "2",
    "--output-size",
    "64x24",
    "--no-progress",
]


def run(cmd: list[str], *args: object) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*cmd, *map(str, args)], capture_output=True, text=True, env=ENV, cwd=REPO_ROOT
    )


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def shard_tree(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and (p.suffix == ".h5" or p.name == "manifest.json")
    }


def one_line(p: subprocess.CompletedProcess) -> str:
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    return lines[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "ds"
    p = run(DATAGEN, *TINY, "--out", out)
    assert p.returncode == 0, p.stderr
    return out


def test_kill_and_lock_then_resume_to_identical_bytes(reference, tmp_path):
    out = tmp_path / "ds"
    first = subprocess.Popen(
        [*DATAGEN, *TINY, "--out", str(out), "--workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
        cwd=REPO_ROOT,
    )
    deadline = time.monotonic() + 60
    while not list((out / ".partial").glob("*shard-*.json")):
        assert first.poll() is None and time.monotonic() < deadline, "generate ended too soon"
        time.sleep(0.005)
    os.kill(first.pid, signal.SIGSTOP)  # frozen mid-run, holding the folder's lock
    workers = children(first.pid)
    try:
        t0 = time.monotonic()
        second = run(DATAGEN, *TINY, "--out", out, "--overwrite")
        assert second.returncode == 2 and time.monotonic() - t0 < 30
        assert f"in use by another calq process (pid {first.pid})" in one_line(second)
    finally:
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
    assert not (out / "manifest.json").exists()
    assert workers, "the run had no loky workers"
    end = time.monotonic() + 15
    while any(alive(w) for w in workers) and time.monotonic() < end:
        time.sleep(0.1)
    assert not any(alive(w) for w in workers), "loky workers outlived their parent"
    again = run(DATAGEN, *TINY, "--out", out)
    assert again.returncode == 0, again.stderr
    assert shard_tree(out) == shard_tree(reference)


def test_overwrite_spares_the_users_files(tmp_path):
    out = tmp_path / "mine"
    (out / "train").mkdir(parents=True)
    (out / "train" / "labels.csv").write_text("frame,label\n")
    p = run(DATAGEN, *TINY, "--out", out, "--overwrite")
    assert p.returncode == 2 and "train/labels.csv" in one_line(p)
    assert (out / "train" / "labels.csv").read_text() == "frame,label\n"


def test_corruption_is_caught_and_a_lost_manifest_rebuilt(reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    shard = out / "train" / "shard-00000.h5"
    pristine = shard.read_bytes()
    flipped = bytearray(pristine)
    flipped[len(pristine) // 3] ^= 0xFF
    shard.write_bytes(bytes(flipped))
    v = run(DATAGEN, "verify", "--shards", out)
    assert v.returncode == 1 and "train/shard-00000.h5" in v.stdout
    f = run(
        TRAIN, "fit", "--shards", out, "--out", tmp_path / "run", "--epochs", "1", "--no-progress"
    )
    assert f.returncode == 1 and "shard-00000.h5: checksum differs" in one_line(f)
    assert not (tmp_path / "run" / "best.pt").exists()
    shard.write_bytes(pristine)
    manifest = (out / "manifest.json").read_bytes()
    (out / "manifest.json").unlink()
    v = run(DATAGEN, "verify", "--shards", out)
    assert v.returncode == 1 and "no manifest: unfinished or damaged" in v.stdout
    g = run(DATAGEN, *TINY, "--out", out)
    assert g.returncode == 0, g.stderr
    assert (out / "manifest.json").read_bytes() == manifest
    assert run(DATAGEN, "verify", "--shards", out).returncode == 0


def test_fit_on_a_locked_run_folder_fails_naming_the_holder(reference, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with folder_lock(run_dir):
        f = run(
            TRAIN,
            "fit",
            "--shards",
            reference,
            "--out",
            run_dir,
            "--epochs",
            "1",
            "--input-size",
            "128x128",
        )
    assert f.returncode == 2 and f"pid {os.getpid()}" in one_line(f)
