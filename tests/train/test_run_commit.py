"""Issue 28, defect 1: a checkpoint, its checksum and the metrics row are one unit.

The kill-at-every-step test: a fit-like loop (the real :func:`commit_epoch` and
:func:`repair_run`, checkpoints of a few bytes) is killed after, and during, every write step of
every epoch -- the first, an improving one, one that does not improve -- and then also during
the recovery; every time the repaired folder holds epoch ``e`` or ``e - 1`` whole (``best.pt``
the best epoch of ``metrics.csv``, each epoch once, the checksums right, nothing staged), and
continuing it ends as the uninterrupted run. Then the issue's own state (``last.pt`` of epoch 2
with epoch 1's checksum and metrics, as the per-file writer left it) through ``fit --resume``.
"""

from __future__ import annotations

import contextlib
import csv
import math
import shutil
from pathlib import Path

import pytest
from train_support import write_shards

from calq_common import commit
from calq_common.commit import JOURNAL, STAGED, commit_files, recover_files
from calq_common.errors import CheckpointError
from calq_train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    load_checkpoint,
    save_checkpoint,
)
from calq_train.cli import main
from calq_train.config import load_config
from calq_train.fit import fit
from calq_train.rundir import METRICS_COLUMNS, commit_epoch, metrics_text, repair_run

TEST_LOSS = (3.0, 2.0, 2.5, 1.0)  # epoch 3 does not improve: its commit has no best.pt
EPOCHS = len(TEST_LOSS)
STEPS = ("_stage", "_write_journal", "_move", "_drop")


class Killed(BaseException):
    """Stands for SIGKILL: nothing after the step runs (no handler catches a BaseException)."""


def _row(epoch: int) -> dict[str, float]:
    return {k: 0.0 for k in METRICS_COLUMNS} | {"epoch": epoch, "test_loss": TEST_LOSS[epoch - 1]}


def _state(history: list[dict[str, float]], best_epoch: int) -> dict:
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "model": {"w": float(len(history))},
        "model_spec": {},
        "normalisation": {},
        "config": {},
        "data": {},
        "epoch": len(history),
        "history": history,
        "best_epoch": best_epoch,
        "best_test_loss": TEST_LOSS[best_epoch - 1],
    }


def train(out: Path, epochs: int = EPOCHS) -> None:
    """What fit does to its run folder: repair, then one commit per epoch."""
    ckpt = repair_run(out)
    history = list(ckpt["history"]) if ckpt else []
    best_epoch = int(ckpt["best_epoch"]) if ckpt else 0
    while len(history) < epochs:
        history.append(_row(len(history) + 1))
        best = TEST_LOSS[best_epoch - 1] if best_epoch else math.inf
        improved = TEST_LOSS[len(history) - 1] < best
        best_epoch = len(history) if improved else best_epoch
        text = metrics_text(history, METRICS_COLUMNS)
        commit_epoch(out, _state(history, best_epoch), improved, text)


def _metrics_epochs(out: Path) -> list[int]:
    if not (out / "metrics.csv").is_file():
        return []
    with open(out / "metrics.csv") as f:
        return [int(r["epoch"]) for r in csv.DictReader(f)]


def assert_whole(out: Path, epochs: tuple[int, ...]) -> int:
    """The folder holds one whole epoch of ``epochs``; returns it."""
    assert not list(out.glob(f"*{STAGED}")) and not (out / JOURNAL).exists()
    assert not list(out.glob("*.tmp-*"))
    if not (out / "last.pt").exists():
        assert 0 in epochs and not list(out.iterdir())
        return 0
    last, best = load_checkpoint(out / "last.pt"), load_checkpoint(out / "best.pt")
    done = int(last["epoch"])
    assert done in epochs
    assert _metrics_epochs(out) == list(range(1, done + 1))  # no epoch lost or counted twice
    losses = TEST_LOSS[:done]
    assert best["epoch"] == last["best_epoch"] == 1 + losses.index(min(losses))
    return done


def _killing(monkeypatch, at: int, during: bool) -> dict[str, int]:
    """Patch the commit steps: the ``at``-th call (from 0) is killed, after it completed or
    (``during``) half-way through (a staged file half written, a journal's temporary file
    half written and never renamed)."""
    calls = {"n": 0}
    for name in STEPS:
        real = getattr(commit, name)

        def step(*args, _real=real, _name=name):
            calls["n"] += 1
            if calls["n"] - 1 == at and during and _name in ("_stage", "_write_journal"):
                path, data = args
                body = data if isinstance(data, bytes) else str(data).encode()
                target = path if _name == "_stage" else path.with_name("commit-pending.tmp-1.json")
                target.write_bytes(body[: len(body) // 2])
                raise Killed(f"during step {at}")
            _real(*args)
            if calls["n"] - 1 == at:
                raise Killed(f"after step {at}")

        monkeypatch.setattr(commit, name, step)
    return calls


def _count_steps(tmp_path, monkeypatch) -> list[str]:
    """The names of the steps of an uninterrupted run, in order."""
    names: list[str] = []
    for name in STEPS:
        real = getattr(commit, name)

        def step(*args, _real=real, _name=name):
            names.append(_name)
            _real(*args)

        monkeypatch.setattr(commit, name, step)
    (tmp_path / "count").mkdir()
    train(tmp_path / "count")
    monkeypatch.undo()
    return names


def _epoch_of_step(n_steps_per_epoch: list[int], at: int) -> int:
    for e, total in enumerate(n_steps_per_epoch, start=1):
        if at < total:
            return e
        at -= total
    raise AssertionError(at)


@pytest.mark.parametrize("during", [False, True], ids=["after", "during"])
def test_a_kill_at_every_step_resumes_to_a_whole_epoch(tmp_path, monkeypatch, during):
    steps = _count_steps(tmp_path, monkeypatch)
    per_epoch = [12, 12, 8, 12]  # 5 (or 3) staged, the journal, 5 (3) renames, the removal
    assert len(steps) == sum(per_epoch)
    reference = tmp_path / "reference"
    reference.mkdir()
    train(reference)
    tried = 0
    for at, name in enumerate(steps):
        if during and name not in ("_stage", "_write_journal"):
            continue  # a rename and a removal have no half-way
        out = tmp_path / f"k{at}"
        out.mkdir()
        _killing(monkeypatch, at, during)
        with pytest.raises(Killed):
            train(out)
        monkeypatch.undo()
        e = _epoch_of_step(per_epoch, at)
        snapshot = tmp_path / f"s{at}"
        shutil.copytree(out, snapshot)
        repair_run(out)
        assert_whole(out, (e - 1, e))
        for rat in range(0 if during else 4):  # the recovery killed too, then recovered
            again = tmp_path / f"k{at}r{rat}"
            shutil.copytree(snapshot, again)
            _killing(monkeypatch, rat, during=False)
            with contextlib.suppress(Killed):
                repair_run(again)
            monkeypatch.undo()
            repair_run(again)
            assert assert_whole(again, (e - 1, e)) == assert_whole(out, (e - 1, e))
        train(out)
        assert assert_whole(out, (EPOCHS,)) == EPOCHS
        for name in ("last.pt", "best.pt"):
            assert load_checkpoint(out / name) == load_checkpoint(reference / name), (at, name)
        assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
        tried += 1
    print(f"kill-at-every-step: {tried} kills ({'during' if during else 'after'} a step)")


def test_commit_files_is_all_or_nothing(tmp_path, monkeypatch):
    old = [("a.bin", b"old a"), ("b.txt", b"old b")]
    new = [("a.bin", b"new a" * 100), ("b.txt", b"new b")]
    for at in range(6):  # 2 staged, the journal, 2 renames, the removal
        folder = tmp_path / str(at)
        folder.mkdir()
        commit_files(folder, old)
        _killing(monkeypatch, at, during=False)
        with pytest.raises(Killed):
            commit_files(folder, new)
        monkeypatch.undo()
        rolled = recover_files(folder, ["a.bin", "b.txt"])
        assert rolled == (2 <= at < 5)  # after the journal's removal nothing is pending
        expect = new if at >= 2 else old
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == dict(expect)


def test_a_damaged_pending_commit_is_one_line(tmp_path, monkeypatch):
    commit_files(tmp_path, [("a.bin", b"old")])
    _killing(monkeypatch, 1, during=False)  # killed after the journal
    with pytest.raises(Killed):
        commit_files(tmp_path, [("a.bin", b"new")])
    monkeypatch.undo()
    (tmp_path / f"a.bin{STAGED}").write_bytes(b"bad")
    with pytest.raises(OSError, match=r"a\.bin: a pending commit .* lists it"):
        recover_files(tmp_path)


def test_a_checkpoint_being_committed_reads_as_its_new_bytes(tmp_path, monkeypatch):
    """A reader (check, eval) between the rename of best.pt and of its checksum: the pending
    journal vouches for the new bytes; a flipped bit is still caught."""
    path = tmp_path / "best.pt"
    save_checkpoint(_state([_row(1)], 1), path)
    _killing(monkeypatch, 3, during=False)  # 2 staged, the journal, best.pt renamed
    with pytest.raises(Killed):
        save_checkpoint(_state([_row(1), _row(2)], 2), path)
    monkeypatch.undo()
    assert load_checkpoint(path)["epoch"] == 2
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged checkpoint"):
        load_checkpoint(path)


def test_a_checksum_that_no_kill_explains_is_not_repaired_away(tmp_path):
    """``last.pt`` and ``metrics.csv`` of the same epoch, the checksum file disagreeing: damage
    (here of the checksum file; a flipped bit in ``last.pt`` reads the same), not a kill."""
    train(tmp_path, 2)
    (tmp_path / "last.pt.sha256").write_text(f"{'0' * 64}  last.pt\n")
    with pytest.raises(CheckpointError, match="no interrupted write explains it"):
        repair_run(tmp_path)


def _cli(capsys, *args) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def test_the_issue_state_resumes_through_fit_resume(tmp_path, capsys):
    """``last.pt`` of epoch 2, ``last.pt.sha256`` and ``metrics.csv`` still of epoch 1 (the
    per-file writer killed between ``last.pt`` and its checksum): ``fit --resume`` repairs the
    folder and trains on; today's ``fit --resume`` stopped on the checksum."""
    shards = write_shards(tmp_path / "shards", {"train": 4, "test": 4}, seed=3)
    quick = {"batch_size": 4, "workers": 0, "eval_batch_size": 8, "norm_samples": 4}
    run = tmp_path / "run"
    fit(shards, run, load_config(None, {"epochs": 1, **quick}), log=lambda s: None)
    epoch1 = {n: (run / n).read_bytes() for n in ("last.pt.sha256", "metrics.csv")}
    fit(shards, run, load_config(None, {"epochs": 2, **quick}), resume=True, log=lambda s: None)
    for name, data in epoch1.items():
        (run / name).write_bytes(data)
    assert load_checkpoint(run / "last.pt", verify=False)["epoch"] == 2
    base = ["fit", "--shards", shards, "--out", run, "--workers", "0", "--no-progress"]
    code, out, err = _cli(capsys, *base, "--resume", "--epochs", "3")
    assert code == 0, err
    assert "resuming" in out and "after epoch 2" in out and "epoch 3/3" in out
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    losses = [float(r["test_loss"]) for r in rows]
    assert load_checkpoint(run / "best.pt")["epoch"] == 1 + losses.index(min(losses))
    assert load_checkpoint(run / "last.pt")["epoch"] == 3


def test_a_checkpoint_is_not_rewritten_under_a_running_fit(tmp_path):
    """eval --store-sigma into the folder of a fit that runs: refused at once, not a second
    writer in the middle of the fit's commit."""
    from calq_common.errors import LockError
    from calq_common.lock import folder_lock

    save_checkpoint(_state([_row(1)], 1), tmp_path / "best.pt")
    with folder_lock(tmp_path, "run folder"), pytest.raises(LockError, match="in use"):
        save_checkpoint(_state([_row(1), _row(2)], 2), tmp_path / "best.pt")
    assert load_checkpoint(tmp_path / "best.pt")["epoch"] == 1
