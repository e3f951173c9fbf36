"""The loader with recycled shared batch buffers (calq_train.ringloader, issue 27 section 4):
the batches of torch's loader, slots never overwritten while referred to, worker errors,
Ctrl-C, and nothing left behind (workers, shared memory) once it is closed or collected."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import REPO_ROOT
from interrupt_support import interruptible
from torch.utils.data import DataLoader
from train_support import write_shards

from calq_common.errors import ShardError
from calq_train import ringloader
from calq_train.data import ShardDataset
from calq_train.datasets import UnionDataset
from calq_train.loader import LoaderSpec, make_loader
from calq_train.ringloader import RingLoader, WorkerTracebackError

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_shards(
        tmp_path_factory.mktemp("ring"), {"train": 23, "test": 5}, size=(64, 48), channels=3
    )


@pytest.fixture(scope="module")
def other(tmp_path_factory):
    return write_shards(
        tmp_path_factory.mktemp("ring2"), {"train": 9, "test": 2}, size=(64, 48), channels=3, seed=7
    )


def _epochs(loader, epochs=2):
    """Every batch of ``epochs`` epochs, each cloned as it arrives (a plain for loop)."""
    out = []
    for e in range(epochs):
        loader.batch_sampler.sampler.set_epoch(e)
        out.append([{k: v.clone() for k, v in b.items()} for b in loader])
    return out


def _same(a, b):
    assert len(a) == len(b)
    for ea, eb in zip(a, b, strict=True):
        assert len(ea) == len(eb)
        for x, y in zip(ea, eb, strict=True):
            assert x.keys() == y.keys()
            for k in x:
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), k


def _alive(pid: int) -> bool:
    """Whether ``pid`` exists (a zombie counts: it was not reaped)."""
    return Path(f"/proc/{pid}").exists()


def _shm_mappings() -> int:
    maps = Path("/proc/self/maps").read_text().splitlines()
    return sum("/dev/shm/torch_" in line for line in maps)


@pytest.mark.parametrize("workers", [1, 2])
def test_same_batches_as_torch_over_two_epochs(root, workers):
    ds = ShardDataset(root, "train")
    spec = LoaderSpec(4, workers, shuffle=True, seed=11)
    torch_loader = make_loader(ds, LoaderSpec(4, workers, shuffle=True, seed=11, buffers="torch"))
    ring = make_loader(ds, spec)
    assert isinstance(ring, RingLoader) and isinstance(torch_loader, DataLoader)
    assert type(torch_loader) is DataLoader and len(ring) == len(torch_loader) == 6
    got, want = _epochs(ring), _epochs(torch_loader)
    _same(got, want)
    assert [len(b["target"]) for b in got[0]] == [4, 4, 4, 4, 4, 3]
    assert [b["position"].tolist() for b in got[0]] != [b["position"].tolist() for b in got[1]]
    ring.close()


def test_same_batches_for_a_weighted_union(root, other):
    union = UnionDataset([ShardDataset(root, "train"), ShardDataset(other, "train")], [1.0, 3.0])
    spec = LoaderSpec(5, 2, shuffle=True, seed=3, drop_last=True)
    ring = make_loader(union, spec)
    assert isinstance(ring, RingLoader)
    in_process = LoaderSpec(5, 0, shuffle=True, seed=3, drop_last=True)
    _same(_epochs(ring), _epochs(make_loader(union, in_process)))
    ring.close()


def test_which_loader_make_loader_gives(root):
    ds = ShardDataset(root, "test")
    assert type(make_loader(ds, LoaderSpec(2, 0))) is DataLoader
    assert type(make_loader(ds, LoaderSpec(2, 1, buffers="torch"))) is DataLoader
    assert type(make_loader(ds, LoaderSpec(2, 1, pin_memory=True))) is DataLoader
    with pytest.raises(ValueError, match="buffers: expected one of recycled, torch"):
        make_loader(ds, LoaderSpec(2, 1, buffers="pinned"))


def test_slots_recycled_in_a_loop_and_never_overwritten_while_held(root):
    ds = ShardDataset(root, "train")
    loader = make_loader(ds, LoaderSpec(2, 2, shuffle=True, seed=1, prefetch_factor=1))
    want = _epochs(make_loader(ds, LoaderSpec(2, 0, shuffle=True, seed=1)), 1)[0]
    assert isinstance(loader, RingLoader)
    # a plain loop: the slots of the pool (2 workers x 1 + 2) come round again and again
    pointers = {b["left"].data_ptr() for b in loader}
    assert len(pointers) <= loader.depth + 2 < len(want)
    # held across the next batches: the previous batch, a numpy view, a sliced view
    previous, arrays, views = None, [], []
    for k, b in enumerate(loader):
        if previous is not None:
            assert torch.equal(previous["left"], want[k - 1]["left"])
        previous = b
        arrays.append(b["right"].numpy())
        views.append(b["left"][-1:].permute(0, 3, 1, 2))
        time.sleep(0.01)  # let the workers fill every free slot
    for k, (a, v) in enumerate(zip(arrays, views, strict=True)):
        assert (a == want[k]["right"].numpy()).all()
        assert torch.equal(v, want[k]["left"][-1:].permute(0, 3, 1, 2))
    # every batch kept: each one intact
    _same([list(loader)], [want])
    loader.close()


def test_an_unfinished_epoch_then_a_whole_one(root):
    ds = ShardDataset(root, "train")
    loader = make_loader(ds, LoaderSpec(3, 2, shuffle=True, seed=4))
    want = _epochs(make_loader(ds, LoaderSpec(3, 0, shuffle=True, seed=4)))
    first = iter(loader)
    next(first)
    loader.batch_sampler.sampler.set_epoch(0)
    again = [{k: v.clone() for k, v in b.items()} for b in loader]
    _same([again], want[:1])
    with pytest.raises(RuntimeError, match="replaced by a newer one"):
        next(first)
    loader.close()


class _Broken(ShardDataset):
    """A dataset whose item 7 cannot be read (in the workers: they are forked)."""

    def read_into(self, i, left, right):
        if i == 7:
            raise ShardError("shard-00000.h5: sample 7 is unreadable")
        super().read_into(i, left, right)


def test_a_worker_exception_is_one_clear_error(root):
    ds = _Broken(root, "train")
    loader = make_loader(ds, LoaderSpec(4, 2))
    assert isinstance(loader, RingLoader)
    seen = []
    with pytest.raises(ShardError) as info:
        for b in loader:
            seen.append(b["position"].tolist())
    assert str(info.value) == "shard-00000.h5: sample 7 is unreadable"
    assert isinstance(info.value.__cause__, WorkerTracebackError)
    assert "read_into" in str(info.value.__cause__)
    assert seen == [[0, 1, 2, 3]]  # the batches before the broken one, in order
    assert loader.worker_pids == []
    # the next iteration starts afresh (and fails the same way)
    with pytest.raises(ShardError, match="sample 7"):
        list(loader)


def test_a_dead_worker_is_named(root):
    loader = make_loader(ShardDataset(root, "train"), LoaderSpec(2, 2))
    assert isinstance(loader, RingLoader)
    it = iter(loader)
    next(it)
    victim = loader.worker_pids[1]
    os.kill(victim, signal.SIGKILL)
    with pytest.raises(RuntimeError, match=r"loader worker 1 \(pid \d+\) exited unexpectedly"):
        for _ in it:
            pass
    assert loader.worker_pids == [] and not _alive(victim)


def test_interrupt_while_waiting_closes_the_loader(root, monkeypatch):
    loader = make_loader(ShardDataset(root, "train"), LoaderSpec(2, 2))
    assert isinstance(loader, RingLoader)
    it = iter(loader)
    next(it)
    pids = loader.worker_pids

    real, calls = ringloader.mpc.wait, []

    def interrupted(*args, **kwargs):  # Ctrl-C once, while the loader waits for a batch
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ringloader.mpc, "wait", interrupted)
    with pytest.raises(KeyboardInterrupt):
        for _ in it:
            pass
    assert loader.worker_pids == [] and not any(_alive(p) for p in pids)


@pytest.mark.parametrize("how", ["close", "garbage"])
def test_nothing_left_after_close_or_collection(root, how):
    gc.collect()
    mappings, shm_files = _shm_mappings(), set(os.listdir("/dev/shm"))
    loader = make_loader(ShardDataset(root, "train"), LoaderSpec(4, 2, shuffle=True))
    assert isinstance(loader, RingLoader)
    n = sum(len(b["target"]) for b in loader)
    pids = loader.worker_pids
    assert n == 23 and len(pids) == 2 and all(_alive(p) for p in pids)
    assert _shm_mappings() > mappings
    if how == "close":
        loader.close()
    del loader
    gc.collect()
    assert not any(_alive(p) for p in pids)
    assert _shm_mappings() == mappings
    assert set(os.listdir("/dev/shm")) <= shm_files


_CTRL_C_SCRIPT = """
import sys
from calq_train.loader import LoaderSpec, make_loader
loader = make_loader(sys.argv[1], LoaderSpec(2, 2, shuffle=True), "train")
epoch = 0
try:
    while True:
        loader.batch_sampler.sampler.set_epoch(epoch)
        for batch in loader:
            if epoch == 0:
                print(*loader.worker_pids, flush=True)
                epoch = 1
        epoch += 1
except KeyboardInterrupt:
    sys.exit(130)
"""


def test_ctrl_c_to_the_process_group_leaves_no_worker(root):
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    cmd = [sys.executable, "-c", _CTRL_C_SCRIPT, str(root)]
    with interruptible(cmd, stdout=subprocess.PIPE, env=env, text=True) as p:
        assert p.stdout is not None
        pids = [int(v) for v in p.stdout.readline().split()]
        time.sleep(0.5)
        os.killpg(p.pid, signal.SIGINT)
        assert p.wait(timeout=60) == 130
    deadline = time.monotonic() + 10
    while any(_alive(q) for q in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(pids) == 2 and not any(_alive(q) for q in pids)
