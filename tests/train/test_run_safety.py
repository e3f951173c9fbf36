"""Issue 18, training side: an existing run is never replaced silently, one commit per epoch
(killed at every write, then resumed), verified shards, damaged shards as one line, sigma
stored only on request, check's warnings and the checkpoint's checksum file."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch
from train_support import pinhole_calibration, trained_run, write_shards

from calq_check.check import check_pair
from calq_check.cli import main as check_main
from calq_common.errors import CheckpointError, ConfigError, DamagedDataError, ShardError
from calq_train.checkpoint import load_checkpoint
from calq_train.cli import main
from calq_train.config import load_config
from calq_train.evaluate import EvalOptions, evaluate
from calq_train.fit import FitSafety, fit

QUICK = {"batch_size": 4, "workers": 0, "eval_batch_size": 8}


def quiet(line: str) -> None:
    pass


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_shards(
        tmp_path_factory.mktemp("safety") / "shards", {"train": 8, "test": 4}, seed=3
    )


def cli(capsys, *args, main=main) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


# 2 -------------------------------------------------------------------------------------------


def test_fit_refuses_an_existing_run_unless_resume_or_overwrite(shards, tmp_path, capsys):
    config = load_config(None, {"epochs": 1, **QUICK})
    run = tmp_path / "run"
    fit(shards, run, config, log=quiet)
    before = (run / "best.pt").read_bytes()
    code, _, err = cli(
        capsys,
        "fit",
        "--shards",
        shards,
        "--out",
        run,
        "--epochs",
        "1",
        "--workers",
        "0",
        "--no-progress",
    )
    assert code == 2 and "holds a run" in err and "--resume" in err and "--overwrite" in err
    assert len(err.strip().splitlines()) == 1
    assert (run / "best.pt").read_bytes() == before
    code, _, err = cli(
        capsys,
        "fit",
        "--shards",
        shards,
        "--out",
        run,
        "--epochs",
        "1",
        "--workers",
        "0",
        "--batch-size",
        "4",
        "--no-progress",
        "--overwrite",
    )
    assert code == 0, err


# 3 -------------------------------------------------------------------------------------------


def _essence(run) -> tuple:
    """What an interrupted-and-resumed run must share with an uninterrupted one."""
    last, best = load_checkpoint(run / "last.pt"), load_checkpoint(run / "best.pt")
    with open(run / "metrics.csv") as f:
        rows = [(r["epoch"], r["train_loss"], r["test_loss"]) for r in csv.DictReader(f)]
    weights = lambda c: [v.numpy().tobytes() for v in c["model"].values()]  # noqa: E731
    return (last["epoch"], last["best_epoch"], best["epoch"], weights(last), weights(best), rows)


class _Killed(BaseException):
    """Stands for SIGKILL: no handler catches it."""


def _kill_after_step(monkeypatch, at: int) -> dict[str, int]:
    """Patch the unit commit's steps (:mod:`calq_common.commit`) to die after the ``at``-th."""
    from calq_common import commit

    calls = {"n": 0}
    for name in ("_stage", "_write_journal", "_move", "_drop"):
        real = getattr(commit, name)

        def step(*args, _real=real):
            _real(*args)
            calls["n"] += 1
            if calls["n"] == at:
                raise _Killed(f"killed after step {at}")

        monkeypatch.setattr(commit, name, step)
    return calls


def test_a_kill_at_any_write_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    """A real fit killed in an improving epoch's commit (of 12 steps: 5 staged files, the
    journal, 5 renames, the journal's removal) after the first and the last staged file, the
    journal, the renames of last.pt, best.pt and metrics.csv, and the removal; then resumed:
    the uninterrupted run's files. tests/train/test_run_commit.py kills every step of every
    kind of epoch, of fit's own commit_epoch and repair_run."""
    shards = write_shards(tmp_path / "small", {"train": 4, "test": 4}, seed=3)
    config = load_config(None, {"epochs": 2, "lr": 3e-3, "norm_samples": 4, **QUICK})
    ref = tmp_path / "ref"
    fit(shards, ref, config, log=quiet)
    expected = _essence(ref)
    assert expected[:3] == (2, 2, 2)  # epoch 2 improves: its best.pt write is exercised too
    first = tmp_path / "first"
    fit(shards, first, config.replace(epochs=1), log=quiet)
    calls = _kill_after_step(monkeypatch, 0)
    fit(shards, tmp_path / "count", config.replace(epochs=1), log=quiet)
    monkeypatch.undo()
    assert calls["n"] == 12
    for k in (1, 5, 6, 7, 9, 11, 12):
        run = tmp_path / f"k{k}"
        shutil.copytree(first, run)
        _kill_after_step(monkeypatch, k)
        with pytest.raises(_Killed):
            fit(shards, run, config, resume=True, log=quiet)
        monkeypatch.undo()
        fit(shards, run, config, resume=True, log=quiet)
        assert _essence(run) == expected, f"killed after step {k}"


# 5 and 8 --------------------------------------------------------------------------------------


def _flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_fit_and_eval_refuse_a_flipped_byte_and_a_relabelled_shard(tmp_path, capsys):
    root = write_shards(tmp_path / "d", {"train": 8, "test": 4}, seed=4)
    config = load_config(None, {"epochs": 1, **QUICK})
    fit(root, tmp_path / "good", config, log=quiet)
    shard = root / "train" / "shard-00000.h5"
    pristine = shard.read_bytes()
    _flip(shard, len(pristine) // 3)  # inside an image chunk
    with pytest.raises(DamagedDataError, match=r"train/shard-00000\.h5: checksum differs"):
        fit(root, tmp_path / "r1", config, log=quiet)
    code, _, err = cli(capsys, "fit", "--shards", root, "--out", tmp_path / "r2", "--no-progress")
    assert code == 1 and len(err.strip().splitlines()) == 1 and "shard-00000.h5" in err
    with pytest.raises(DamagedDataError):
        evaluate(
            tmp_path / "good" / "best.pt",
            root,
            tmp_path / "e",
            EvalOptions("train", workers=0, device="cpu"),
        )
    fit(
        root,
        tmp_path / "r3",
        config,
        log=quiet,
        safety=FitSafety(verify=False),
    )
    shard.write_bytes(pristine)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["shards"][0]["split"] = "test"
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        ShardError, match="split attribute is 'train', the manifest lists it as 'test'"
    ):
        fit(root, tmp_path / "r4", config, log=quiet)


def _metadata_flip(shard):
    """A copy of ``shard`` with one byte near its end flipped so that HDF5 fails on metadata."""
    import h5py

    data = shard.read_bytes()
    for off in range(len(data) - 1, len(data) - 4000, -1):
        bad = bytearray(data)
        bad[off] ^= 0xFF
        shard.write_bytes(bytes(bad))
        try:
            with h5py.File(shard, "r") as f:
                [k in f for k in ("left", "wode", "frame", "crop")]
                f["frame"][()]
                f["wode"][()]
        except (RuntimeError, KeyError):
            return
        except OSError:
            continue
    raise AssertionError("no metadata byte found")


def test_damaged_hdf5_metadata_is_one_line_naming_the_shard(tmp_path, capsys):
    from calq_datagen.cli import main as datagen_main

    root = write_shards(tmp_path / "d", {"train": 8, "test": 4}, seed=5)
    shard = root / "train" / "shard-00000.h5"
    _metadata_flip(shard)
    with pytest.raises(SystemExit) as info:
        datagen_main(["verify", "--shards", str(root)])
    out, err = capsys.readouterr()
    assert info.value.code == 1 and "Traceback" not in out + err
    assert "train/shard-00000.h5: " in out and "damaged shard" in out
    code, out, err = cli(
        capsys,
        "fit",
        "--shards",
        root,
        "--out",
        tmp_path / "r",
        "--no-verify",
        "--workers",
        "0",
        "--no-progress",
    )
    assert code == 1, err
    assert len(err.strip().splitlines()) == 1 and "shard-00000.h5: damaged shard" in err


# 11 ------------------------------------------------------------------------------------------


def test_eval_stores_sigma_only_when_asked_and_on_the_training_test_split(
    tmp_path_factory, tmp_path
):
    run = trained_run(tmp_path_factory)
    ckpt = tmp_path / "best.pt"
    shutil.copy(run / "best.pt", ckpt)
    before = ckpt.read_bytes()
    data = run.parent / "shards"
    cpu = {"workers": 0, "device": "cpu"}
    evaluate(ckpt, data, tmp_path / "a", EvalOptions("test", **cpu))
    evaluate(ckpt, data, tmp_path / "b", EvalOptions("seen", **cpu))
    assert ckpt.read_bytes() == before
    other = write_shards(tmp_path / "other", {"train": 4, "test": 4}, seed=9)
    with pytest.raises(ConfigError, match="was not trained on these shards"):
        evaluate(ckpt, other, tmp_path / "c", EvalOptions("test", store_sigma=True, **cpu))
    with pytest.raises(ConfigError, match="not 'seen'"):
        evaluate(ckpt, data, tmp_path / "d", EvalOptions("seen", store_sigma=True, **cpu))
    assert ckpt.read_bytes() == before
    evaluate(ckpt, data, tmp_path / "e", EvalOptions("test", store_sigma=True, **cpu))
    assert load_checkpoint(ckpt)["sigma_source"].startswith("eval: test")


def _pair(tmp_path):
    import cv2
    from train_support import shifted_pair

    left, right = shifted_pair(np.random.default_rng(0), (128, 128), 1, 1)
    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    cv2.imwrite(str(lp), left)
    cv2.imwrite(str(rp), right)
    return lp, rp


def test_check_warns_on_another_calibration_and_on_synthetic_training(tmp_path, capsys):
    root = write_shards(
        tmp_path / "syn",
        {"train": 8, "test": 4},
        seed=2,
        pipeline={"source": {"kind": "synthetic"}},
    )
    fit(root, tmp_path / "run", load_config(None, {"epochs": 1, **QUICK}), log=quiet)
    best = tmp_path / "run" / "best.pt"
    lp, rp = _pair(tmp_path)
    r = check_pair(best, lp, rp)
    assert len(r.warnings) == 1 and "synthetic data only" in r.warnings[0]
    other = pinhole_calibration((128, 128))
    other = type(other)(**{**other.__dict__, "T_right_left": np.array([-0.4, 0.0, 0.0])})
    r = check_pair(best, lp, rp, other)
    assert any("trained on another calibration" in w for w in r.warnings)
    code, out, err = cli(
        capsys, "check", "--checkpoint", best, "--left", lp, "--right", rp, main=check_main
    )
    assert code == 0 and "prediction +- its error sigma" in out  # a prediction with its sigma
    assert err.count("warning:") == 1


def test_a_flipped_bit_in_best_pt_is_caught_by_check(tmp_path_factory, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run(tmp_path_factory), run)
    best = run / "best.pt"
    ckpt = torch.load(best, weights_only=True)
    tensor = next(v for v in ckpt["model"].values() if v.numel() > 100)
    data = bytearray(best.read_bytes())
    raw = tensor.numpy().tobytes()
    at = bytes(data).find(raw[:64])
    assert at > 0
    data[at + 40] ^= 0x01
    best.write_bytes(bytes(data))
    lp, rp = _pair(tmp_path)
    with pytest.raises(CheckpointError, match=r"best\.pt: damaged checkpoint"):
        check_pair(best, lp, rp)
    code, _, err = cli(
        capsys, "check", "--checkpoint", best, "--left", lp, "--right", rp, main=check_main
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "damaged checkpoint" in err
