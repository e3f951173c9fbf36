"""Issue 18, generator side: overwrite safety, the lock, manifest recovery, stale entries and
strays, and the messages and values nobody checked (tiny KITTI runs, 64x24)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
from conftest import KITTI_ROOT

from calq_common.errors import ConfigError, ImageError, LockError, ShardError
from calq_common.lock import folder_lock
from calq_datagen.run import worker
from calq_datagen.run.config import load_config
from calq_datagen.run.frames import open_frames
from calq_datagen.run.generate import RunOptions, capped_workers, generate
from calq_datagen.shards import read_manifest

pytestmark = pytest.mark.usefixtures("shared_data")


def tiny(**overrides):
    base = {
        "output_size": [64, 24],
        "samples_per_frame": 1,
        "seen_samples_per_frame": 1,
        "samples_per_shard": 2,
        "max_frames": 4,
    }
    return load_config("kitti_0926", data_root=KITTI_ROOT, overrides={**base, **overrides})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "out"
    generate(tiny(), out)
    return out


def copy_of(dataset: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(dataset, out)
    return out


def shard_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*.h5"))}


# 1 -------------------------------------------------------------------------------------------


def test_overwrite_never_deletes_the_users_files(tmp_path):
    out = tmp_path / "mine"
    (out / "train").mkdir(parents=True)
    (out / "train" / "labels.csv").write_text("a,b\n")
    (out / "notes.txt").write_text("keep\n")
    with pytest.raises(ConfigError, match="holds no calq dataset"):
        generate(tiny(), out)
    with pytest.raises(ConfigError, match=r"--overwrite removes only.*notes.txt.*train/labels.csv"):
        generate(tiny(), out, RunOptions(overwrite=True))
    assert (out / "train" / "labels.csv").read_text() == "a,b\n"
    assert (out / "notes.txt").is_file()


def test_overwrite_replaces_a_calq_dataset(dataset, tmp_path):
    out = copy_of(dataset, tmp_path)
    r = generate(tiny(seed=3), out, RunOptions(overwrite=True))
    assert (
        read_manifest(out)["config_hash"] == r.config_hash != read_manifest(dataset)["config_hash"]
    )


# 4 -------------------------------------------------------------------------------------------


def test_a_second_run_on_a_locked_folder_fails_at_once_naming_the_pid(dataset, tmp_path):
    out = copy_of(dataset, tmp_path)
    before = shard_bytes(out)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from calq_common.lock import folder_lock;"
            f"l = folder_lock({str(out)!r}); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        with pytest.raises(
            LockError, match=rf"in use by another calq process \(pid {holder.pid}\)"
        ):
            generate(tiny(), out, RunOptions(overwrite=True))
        assert time.perf_counter() - t0 < 10
    finally:
        holder.kill()
        holder.wait()
    assert shard_bytes(out) == before  # the refused run touched nothing
    generate(tiny(), out)  # the dead holder's lock is gone with it
    assert not (out / ".calq.lock").exists()


def test_lock_is_exclusive_within_a_process_too(tmp_path):
    with folder_lock(tmp_path), pytest.raises(LockError, match=f"pid {os.getpid()}"):
        folder_lock(tmp_path)
    folder_lock(tmp_path).release()


# 6 -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["lost", "truncated"])
def test_a_lost_manifest_is_rebuilt_from_intact_shards(dataset, tmp_path, damage):
    out = copy_of(dataset, tmp_path)
    original = (out / "manifest.json").read_bytes()
    if damage == "lost":
        (out / "manifest.json").unlink()
    else:
        (out / "manifest.json").write_bytes(original[: len(original) // 2])
    r = generate(tiny(), out)
    assert r.generated_shards == 0 and r.kept_shards == len(r.shards)
    assert (out / "manifest.json").read_bytes() == original


def test_shards_of_another_config_are_not_adopted(dataset, tmp_path):
    out = copy_of(dataset, tmp_path)
    (out / "manifest.json").unlink()
    with pytest.raises(ConfigError, match="another config"):
        generate(tiny(seed=5), out)


# 7 -------------------------------------------------------------------------------------------


def test_a_rerun_corrects_stale_entries_and_reports_strays(dataset, tmp_path):
    out = copy_of(dataset, tmp_path)
    original = (out / "manifest.json").read_bytes()
    manifest = json.loads(original)
    manifest["shards"][0]["count"] += 5
    manifest["shards"][1]["split"] = "test"
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    stray = out / "train" / "shard-00042.h5"
    shutil.copy(out / manifest["shards"][0]["path"], stray)
    r = generate(tiny(), out)
    assert (out / "manifest.json").read_bytes() == original
    text = r.summary()
    assert f"corrected the record of {manifest['shards'][0]['path']} (count" in text
    assert "stray shard file(s) not in this dataset: train/shard-00042.h5" in text
    assert stray.is_file()


# 9 -------------------------------------------------------------------------------------------


def test_disk_full_is_one_line_naming_the_shard(tmp_path, monkeypatch):
    def full(self, sample):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(worker.ShardWriter, "append", full)
    with pytest.raises(
        ShardError, match=r"^disk full writing .*train/shard-00000\.h5 \(needed about [\d.]+ MB\)$"
    ):
        generate(tiny(), tmp_path / "out")


def test_a_grayscale_image_among_colour_ones_is_named_and_skippable(tmp_path):
    frames = list(open_frames(tiny()).frames)[:4]
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), cv2.imread(str(frames[2].left_path), cv2.IMREAD_GRAYSCALE))
    frames[2] = dataclasses.replace(frames[2], left_path=gray)
    with pytest.raises(ImageError, match=rf"^{gray}: image is grayscale"):
        generate(tiny(), tmp_path / "a", frames=frames)
    r = generate(tiny(), tmp_path / "b", RunOptions(skip_bad=True), frames=frames)
    assert r.skipped_frames == (str(frames[2].frame_id),)


def test_an_output_folder_under_proc_says_why(tmp_path):
    with pytest.raises(ShardError, match="virtual proc file system"):
        generate(tiny(), Path("/proc/calq-hostile/out"))


# 10 ------------------------------------------------------------------------------------------


def test_upscaling_is_refused_unless_allowed(tmp_path):
    with pytest.raises(ConfigError, match=r"output_size 5000x2000 is larger than the input"):
        generate(tiny(output_size=[5000, 2000]), tmp_path / "big")
    assert not (tmp_path / "big").exists()


def test_workers_are_capped_at_the_cpu_count():
    cpus = len(os.sched_getaffinity(0))
    assert capped_workers(1000) == cpus == RunOptions(workers=1000).workers
    assert capped_workers(1) == 1


def test_the_yaml_file_is_validated_before_overrides(tmp_path, repo_root):
    bad = tmp_path / "bad.yaml"
    text = (repo_root / "pipelines" / "kitti_0926.yaml").read_text()
    bad.write_text(text + "\nsamples_per_frame: -3\n")
    cmd = [
        sys.executable,
        "-c",
        "from calq_datagen.cli import main; main()",
        "generate",
        str(bad),
        "--data-root",
        str(KITTI_ROOT),
        "--out",
        str(tmp_path / "o"),
        "--samples-per-frame",
        "2",
        "--workers",
        "1000",
        "--no-progress",
    ]
    p = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()}
    )
    assert p.returncode == 2, p.stderr
    assert "samples_per_frame" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_loky_workers_exit_when_the_parent_dies(tmp_path):
    script = (
        "import os, time\n"
        "from calq_datagen.run.backends import exit_with_parent\n"
        "ready, done = os.pipe()\n"  # the parent is killed only once the child watches it
        "pid = os.fork()\n"
        "if pid == 0:\n"
        "    exit_with_parent(os.getppid()); os.write(done, b'1'); time.sleep(60); os._exit(0)\n"
        "os.read(ready, 1); print(pid, flush=True); time.sleep(60)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    assert wait_gone(child, 10), "the orphaned worker is still running"


def test_pool_workers_leave_ctrl_c_to_the_main_process(tmp_path):
    """A terminal's Ctrl-C reaches every worker of a pool too: with calq's initialiser a worker
    goes on (its main process stops the run), without it a worker dies with a traceback."""
    script = (
        "import os, signal\n"
        "from joblib import Parallel, delayed\n"
        "from calq_common.workers import init_worker\n"
        "def task(i):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    return i\n"
        "pool = Parallel(n_jobs=2, backend='loky', initializer=init_worker,\n"
        "                initargs=(os.getpid(),))\n"
        "print(sum(pool(delayed(task)(i) for i in range(6))))\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert p.returncode == 0 and p.stdout.strip() == "15", p.stderr
    assert "Traceback" not in p.stderr


_NO_DASK_MONITOR = """\
import distributed.process as p
p.AsyncProcess._immediate_exit_when_closed = classmethod(lambda cls, pipe: None)
"""


@pytest.mark.parametrize("monitor", ["shipped", "calq-only"])
def test_dask_workers_exit_when_generate_is_killed(tmp_path, repo_root, monitor):
    """Issue 28, defect 4: ``generate --backend dask`` killed with SIGKILL while its workers
    write shards leaves none of them running. ``calq-only`` takes distributed's own monitor
    out of every process (a ``sitecustomize``), so that calq's watchdog alone must do it."""
    pytest.importorskip("distributed")
    psutil = pytest.importorskip("psutil")
    paths = [os.getcwd()]
    if monitor == "calq-only":
        (tmp_path / "site").mkdir()
        (tmp_path / "site" / "sitecustomize.py").write_text(_NO_DASK_MONITOR)
        paths.insert(0, str(tmp_path / "site"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from calq_datagen.cli import main; main()", "generate"]
    cmd += [str(repo_root / "pipelines" / "kitti_0926.yaml"), "--data-root", str(KITTI_ROOT)]
    cmd += ["--out", str(out), "--backend", "dask", "--workers", "2", "--no-progress"]
    cmd += ["--samples-per-frame", "200"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    parent = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    workers = []
    try:
        end = time.monotonic() + 120
        while not list(out.rglob("*.tmp-*")) and parent.poll() is None:
            assert time.monotonic() < end, "no worker started writing a shard"
            time.sleep(0.2)
        assert parent.poll() is None, parent.stderr.read() if parent.stderr else ""
        workers = psutil.Process(parent.pid).children(recursive=True)
        assert len(workers) >= 2
        parent.kill()
        parent.wait()
        left = [w.pid for w in workers if not wait_gone(w.pid, 15)]
        assert not left, f"workers {left} still run 15 s after their generate was killed"
    finally:
        parent.kill()
        for w in workers:
            with contextlib.suppress(psutil.Error):
                w.kill()


def wait_gone(pid: int, seconds: float) -> bool:
    """Whether ``pid`` ended (or is a zombie) within ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            return True
        if state in ("Z", "X"):
            return True
        time.sleep(0.1)
    return False
