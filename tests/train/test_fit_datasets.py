"""Training on several datasets (issue 25 section 2): ``fit --shards A --shards B:W`` and the
config's ``datasets:``, the mix the weights draw, the mismatches refused before training, the
checkpoint's record of every dataset, resume, and ``eval`` of such a checkpoint on one folder
(another sequence's included)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import REPO_ROOT, SHARED_DATA
from test_cli_train import run_cli
from train_support import pinhole_calibration, write_shards

from calq_common.errors import ConfigError
from calq_datagen.shards import read_manifest, sha256_file, write_manifest
from calq_train.checkpoint import datasets_of, load_checkpoint, save_checkpoint
from calq_train.cli import main
from calq_train.config import DatasetSource, load_config, parse_dataset
from calq_train.data import ShardDataset, split_index
from calq_train.datasets import UnionDataset
from calq_train.loader import EpochShuffleSampler, LoaderSpec, Mix, make_loader

FAST = ["--epochs", 1, "--batch-size", 4, "--workers", 0, "--no-progress"]


def assert_one_line_error(code: int, err: str, *needles: str) -> str:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def set_attr(root: Path, key: str, value) -> Path:
    """Set a root attribute of every shard of ``root`` and update the manifest's checksums."""
    manifest = read_manifest(root)
    for entry in manifest["shards"]:
        with h5py.File(root / entry["path"], "a") as f:
            f.attrs[key] = value
        entry["sha256"] = sha256_file(root / entry["path"])
    write_manifest(root, manifest)
    return root


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    """Three tiny folders of the same output size (128x128, gray): two to train on, a third
    of another rig (calibration) and seed for cross-sequence evaluation."""
    base = tmp_path_factory.mktemp("datasets")
    return {
        "a": write_shards(base / "seq_a", {"train": 8, "test": 4}, seed=1),
        "b": write_shards(base / "seq_b", {"train": 6, "test": 4}, seed=2),
        "c": write_shards(
            base / "seq_c",
            {"train": 4, "test": 6},
            seed=3,
            calibration=pinhole_calibration((640, 480)),
        ),
    }


@pytest.fixture(scope="module")
def two_dataset_run(folders, tmp_path_factory) -> Path:
    """A 1-epoch run on seq_a and seq_b (weight 2), from the command line."""
    out = tmp_path_factory.mktemp("run") / "ab"
    args = ["fit", "--shards", folders["a"], "--shards", f"{folders['b']}:2", "--out", out]
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in [*args, *FAST]])
    assert info.value.code in (0, None)
    return out


# -- the grammar and the config key --------------------------------------------------------


def test_shards_grammar():
    assert parse_dataset("data/a") == DatasetSource("data/a", 1.0)
    assert parse_dataset("data/a:2.5") == DatasetSource("data/a", 2.5)
    assert parse_dataset("C:/data/a") == DatasetSource("C:/data/a", 1.0)  # not a number
    assert parse_dataset("runs/x:3:1") == DatasetSource("runs/x:3", 1.0)
    for bad in ("a:0", "a:-1", "a:nan", "a:inf"):
        with pytest.raises(ConfigError, match="positive weight"):
            parse_dataset(bad)


def test_config_key_datasets(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump({"datasets": [{"shards": "a"}, {"shards": "b", "weight": 2}]}))
    config = load_config(path)
    assert config.datasets == (DatasetSource("a", 1.0), DatasetSource("b", 2.0))
    assert config.to_dict()["datasets"] == [
        {"shards": "a", "weight": 1.0},
        {"shards": "b", "weight": 2.0},
    ]
    for bad, needle in (
        ({"datasets": "a"}, "datasets: expected a list"),
        ({"datasets": [{"shards": "a", "weight": 0}]}, "datasets[0].weight"),
        ({"datasets": [{"folder": "a"}]}, "unknown key 'datasets[0].folder'"),
        ({"datasets": [{"weight": 1}]}, "datasets[0].shards"),
    ):
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
            load_config(path)


# -- the mix --------------------------------------------------------------------------------


def _drawn_per_dataset(union: UnionDataset, epoch: int, seed: int = 0) -> np.ndarray:
    """How many items of each dataset one shuffled epoch of the train loader draws."""
    loader = make_loader(union, LoaderSpec(4, workers=0, shuffle=True, seed=seed))
    loader.batch_sampler.sampler.set_epoch(epoch)  # type: ignore[union-attr]
    positions = np.concatenate([b["position"].numpy() for b in loader])
    assert positions.size == len(union)
    return np.bincount(union.part_of(positions), minlength=len(union.parts))


def test_weights_change_the_mix(folders):
    parts = [ShardDataset(folders[k], "train") for k in ("a", "b")]  # 8 and 6 samples
    assert list(_drawn_per_dataset(UnionDataset(parts), 0)) == [8, 6]  # the plain union
    for epoch in (0, 1, 2):
        assert list(_drawn_per_dataset(UnionDataset(parts, [1.0, 2.0]), epoch)) == [6, 8]
        assert list(_drawn_per_dataset(UnionDataset(parts, [1.0, 6.0]), epoch)) == [3, 11]
    assert list(_drawn_per_dataset(UnionDataset(parts, [3.0, 1.0]), 0)) == [11, 3]
    # a fixed seed draws the same; another epoch another order
    orders = [
        list(EpochShuffleSampler(14, shuffle=True, seed=4, mix=Mix((8, 6), (1.0, 2.0))))
        for _ in range(2)
    ]
    assert orders[0] == orders[1]
    later = EpochShuffleSampler(14, shuffle=True, seed=4, mix=Mix((8, 6), (1.0, 2.0)))
    later.set_epoch(1)
    assert list(later) != orders[0]


def test_equal_weights_draw_the_order_of_one_dataset(folders):
    plain = list(EpochShuffleSampler(14, shuffle=True, seed=9))
    for weights in ((1.0, 1.0), (2.5, 2.5)):
        mixed = EpochShuffleSampler(14, shuffle=True, seed=9, mix=Mix((8, 6), weights))
        assert list(mixed) == plain
    one = ShardDataset(folders["a"], "train")
    union = UnionDataset([one])
    for key in ("left", "target", "position"):
        assert np.array_equal(union.__getitems__([3, 1])[key], one.__getitems__([3, 1])[key])


def test_union_batches_hold_each_dataset_item(folders):
    a, b = (ShardDataset(folders[k], "train") for k in ("a", "b"))
    union = UnionDataset([a, b])
    batch = union.__getitems__([0, 9, -1])
    assert np.array_equal(batch["left"][0], a[0]["left"]) and np.array_equal(
        batch["right"][1], b[1]["right"]
    )
    assert np.array_equal(batch["target"][2], b[5]["target"])
    assert list(union.part_of(batch["position"].numpy())) == [0, 1, 1]
    assert list(batch["position"]) == [0, len(a.index) + 1, len(a.index) + 5]
    with pytest.raises(IndexError):
        union.__getitems__([14])


# -- fit on two folders ------------------------------------------------------------------------


def test_checkpoint_records_both_datasets(two_dataset_run, folders):
    ckpt = load_checkpoint(two_dataset_run / "best.pt")
    entries = ckpt["data"]["datasets"]
    assert [e["shards"] for e in entries] == [str(folders["a"]), str(folders["b"])]
    assert [e["train_samples"] for e in entries] == [8, 6]
    assert [e["test_samples"] for e in entries] == [4, 4]
    assert [e["weight"] for e in entries] == [1.0, 2.0]
    assert [e["share"] for e in entries] == pytest.approx([6 / 14, 8 / 14], abs=1e-6)
    for e, key in zip(entries, ("a", "b"), strict=True):
        index = split_index(folders[key], "train")
        assert e["manifest_sha256"] == index.manifest_sha256
        assert e["config_hash"] == index.config_hash and e["output_size"] == [128, 128]
    # `data` itself stays the first dataset's (check prepares live pairs like it)
    assert ckpt["data"]["shards"] == str(folders["a"])
    assert ckpt["data"]["manifest_sha256"] == entries[0]["manifest_sha256"]
    assert ckpt["config"]["datasets"] == [
        {"shards": str(folders["a"]), "weight": 1.0},
        {"shards": str(folders["b"]), "weight": 2.0},
    ]
    assert datasets_of(ckpt) == entries


def test_resume_takes_the_stored_datasets_and_keeps_the_weights(
    capsys, two_dataset_run, folders, tmp_path
):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("last.pt", "last.pt.sha256", "best.pt", "best.pt.sha256", "metrics.csv"):
        (run / name).write_bytes((two_dataset_run / name).read_bytes())
    code, _, err = run_cli(
        capsys, "fit", "--resume", "--out", run, "--shards", folders["a"], "--shards", folders["b"]
    )
    assert_one_line_error(code, err, "resume must keep the dataset weights", str(folders["b"]))
    code, _, err = run_cli(capsys, "fit", "--resume", "--out", run, "--shards", folders["a"])
    assert_one_line_error(code, err, "trained on 2 dataset(s), resumed with 1")
    code, out, err = run_cli(
        capsys, "fit", "--resume", "--out", run, "--epochs", 2, "--no-progress"
    )
    assert code == 0, err
    assert (
        "resuming" in out and "datasets: " in out and load_checkpoint(run / "last.pt")["epoch"] == 2
    )


def test_fit_from_the_config_key_and_the_command_line_replacing_it(
    capsys, folders, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)  # the default run folder, runs/seq_a+seq_c, lands here
    config = tmp_path / "train.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "datasets": [
                    {"shards": str(folders["a"])},
                    {"shards": str(folders["c"]), "weight": 3},
                ]
            }
        )
    )
    code, out, err = run_cli(capsys, "fit", "--config", config, *FAST)
    assert code == 0, err
    entries = load_checkpoint(tmp_path / "runs" / "seq_a+seq_c" / "last.pt")["data"]["datasets"]
    assert [(e["shards"], e["weight"]) for e in entries] == [
        (str(folders["a"]), 1.0),
        (str(folders["c"]), 3.0),
    ]
    # --shards replaces the config's datasets
    code, out, err = run_cli(
        capsys, "fit", "--config", config, "--shards", folders["b"], "--out", tmp_path / "r", *FAST
    )
    assert code == 0, err
    entries = load_checkpoint(tmp_path / "r" / "last.pt")["data"]["datasets"]
    assert [e["shards"] for e in entries] == [str(folders["b"])] and "datasets:" not in out


def test_no_data_and_a_folder_twice_are_one_line(capsys, folders, tmp_path):
    code, _, err = run_cli(capsys, "fit", "--out", tmp_path / "r")
    assert_one_line_error(code, err, "no data", "--shards PATH[:WEIGHT]")
    code, _, err = run_cli(capsys, "fit")
    assert_one_line_error(code, err, "no data")
    code, _, err = run_cli(
        capsys, "fit", "--shards", folders["a"], "--shards", f"{folders['a']}:2", "--out", tmp_path
    )
    assert_one_line_error(code, err, "given twice")
    code, _, err = run_cli(capsys, "fit", "--shards", f"{folders['a']}:-2")
    assert_one_line_error(code, err, "--shards", "positive weight")


# -- mismatches ---------------------------------------------------------------------------------


def _mismatched(kind: str, root: Path) -> tuple[Path, str]:
    """A folder unlike seq_a in ``kind``, and what the refusal says of it."""
    if kind == "output size":
        return write_shards(root, {"train": 4, "test": 2}, size=(160, 128)), "160x128"
    if kind == "channels":
        return write_shards(root, {"train": 4, "test": 2}, channels=3), "3"
    if kind == "labels":
        folder = write_shards(root, {"train": 4, "test": 2}, harm_labels=True)
        return folder, "misalignment_px"
    if kind == "geometry":
        return set_attr(write_shards(root, {"train": 4, "test": 2}), "geometry", "drift"), "drift"
    folder = set_attr(write_shards(root, {"train": 4, "test": 2}), "d_thr", [0.01] * 6)
    return folder, "wode is relative to it"


@pytest.mark.parametrize("kind", ["output size", "channels", "labels", "geometry", "d_thr"])
def test_mismatch_is_refused_before_training(capsys, folders, tmp_path, kind):
    other, needle = _mismatched(kind, tmp_path / "other")
    out = tmp_path / "run"
    config = tmp_path / "train.yaml"  # the labels compared are those trained
    trained = ["wode", "misalignment_px"] if kind == "labels" else ["wode"]
    config.write_text(yaml.safe_dump({"labels": trained}))
    code, stdout, err = run_cli(
        capsys,
        "fit",
        "--shards",
        folders["a"],
        "--shards",
        other,
        "--config",
        config,
        "--out",
        out,
        *FAST,
    )
    line = assert_one_line_error(code, err, str(folders["a"]), str(other), kind, needle)
    assert line.startswith("calq-train: error: datasets ")
    assert stdout == "" and not out.exists()


def test_labels_not_trained_may_differ(capsys, folders, tmp_path):
    extra = write_shards(tmp_path / "extra", {"train": 4, "test": 2}, harm_labels=True)
    out = tmp_path / "run"
    code, _, err = run_cli(
        capsys, "fit", "--shards", folders["a"], "--shards", extra, "--out", out, *FAST
    )
    assert code == 0, err  # both hold wode, the label trained; the harm labels are extra


def test_grey_and_colour_datasets_train_together_when_the_network_reads_grey(
    capsys, folders, tmp_path
):
    colour, _ = _mismatched("channels", tmp_path / "colour")
    config = tmp_path / "grey.yaml"
    config.write_text(yaml.safe_dump({"grayscale": True}))
    out = tmp_path / "run"
    argv = ["fit", "--shards", folders["a"], "--shards", colour, "--config", config]
    code, _, err = run_cli(capsys, *argv, "--out", out, *FAST)
    assert code == 0, err
    assert load_checkpoint(out / "last.pt")["model_spec"]["in_channels"] == 1


def test_d_thr_may_differ_for_the_physical_labels(capsys, folders, tmp_path):
    a = write_shards(tmp_path / "a", {"train": 4, "test": 2}, harm_labels=True, seed=4)
    b = set_attr(
        write_shards(tmp_path / "b", {"train": 4, "test": 2}, harm_labels=True), "d_thr", [0.01] * 6
    )
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"labels": ["misalignment_px"]}))
    code, _, err = run_cli(
        capsys,
        "fit",
        "--shards",
        a,
        "--shards",
        b,
        "--config",
        config,
        "--out",
        tmp_path / "r",
        *FAST,
    )
    assert code == 0, err
    entries = load_checkpoint(tmp_path / "r" / "last.pt")["data"]["datasets"]
    assert [e["d_thr"][0] for e in entries] == [0.05, 0.01]


# -- eval and older checkpoints --------------------------------------------------------------


def test_eval_of_a_two_dataset_checkpoint_on_one_folder(capsys, two_dataset_run, folders, tmp_path):
    ckpt = tmp_path / "best.pt"
    for name in ("best.pt", "best.pt.sha256"):
        (tmp_path / name).write_bytes((two_dataset_run / name).read_bytes())
    for key, same in (("c", False), ("b", True)):  # c: another rig's sequence, same size
        out = tmp_path / f"eval_{key}"
        args = ["eval", "--checkpoint", ckpt, "--shards", folders[key], "--out", out]
        code, _, err = run_cli(capsys, *args, "--workers", 0, "--device", "cpu")
        assert code == 0, err
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["n"] == 6 if key == "c" else 4
        assert metrics["shards"] == str(folders[key])
        assert metrics["same_data_as_training"] is same
    # the test split of either training dataset may give the decision sigma, another's not
    code, _, err = run_cli(
        capsys, "eval", "--checkpoint", ckpt, "--shards", folders["c"], "--out", tmp_path / "e",
        "--workers", 0, "--store-sigma",
    )  # fmt: skip
    assert_one_line_error(code, err, "was not trained on these shards")
    code, _, err = run_cli(
        capsys, "eval", "--checkpoint", ckpt, "--shards", folders["b"], "--out", tmp_path / "e",
        "--workers", 0, "--store-sigma",
    )  # fmt: skip
    assert code == 0, err
    assert str(folders["b"]) in load_checkpoint(ckpt)["sigma_source"]


def test_a_checkpoint_of_before_is_one_dataset(capsys, folders, tmp_path):
    """A run written before ``datasets`` existed (no data["datasets"], no config key) reads
    as one dataset of weight 1 and resumes with its --shards."""
    out = tmp_path / "run"
    code, _, err = run_cli(capsys, "fit", "--shards", folders["a"], "--out", out, *FAST)
    assert code == 0, err
    ckpt = load_checkpoint(out / "last.pt")
    del ckpt["data"]["datasets"], ckpt["config"]["datasets"]
    save_checkpoint(ckpt, out / "last.pt")
    old = load_checkpoint(out / "last.pt")
    assert datasets_of(old) == [{**old["data"], "weight": 1.0}]
    code, _, err = run_cli(capsys, "fit", "--resume", "--out", out, "--epochs", 2, "--no-progress")
    assert_one_line_error(code, err, "no data")
    code, _, err = run_cli(
        capsys,
        "fit",
        "--resume",
        "--out",
        out,
        "--shards",
        folders["a"],
        "--epochs",
        2,
        "--no-progress",
    )
    assert code == 0, err
    assert load_checkpoint(out / "last.pt")["epoch"] == 2


# -- the shared KITTI odometry excerpts -------------------------------------------------------

KITTI_ODOMETRY = SHARED_DATA / "kitti_odometry"


@pytest.mark.skipif(not KITTI_ODOMETRY.is_dir(), reason=f"{KITTI_ODOMETRY} not found")
def test_fit_on_both_kitti_odometry_sequences_and_eval_on_each(capsys, tmp_path):
    """Tiny shards of pipelines/kitti_odometry_1.yaml and _2.yaml (5 frames, 256x128): their
    rigs differ (1226x370, 1241x376; d_thr), so WODE is refused and misalignment_px trains on
    both; the checkpoint then evaluates on each sequence."""
    folders = []
    for n in (1, 2):
        folders.append(tmp_path / f"kitti_odometry_{n}")
        done = subprocess.run(
            [
                str(Path(sys.executable).with_name("calq-datagen")), "generate",
                str(REPO_ROOT / "pipelines" / f"kitti_odometry_{n}.yaml"),
                "--data-root", str(KITTI_ODOMETRY), "--out", str(folders[-1]),
                "--max-frames", "5", "--samples-per-frame", "2", "--output-size", "256x128",
                "--no-progress",
            ],
            capture_output=True, text=True, timeout=300, cwd=REPO_ROOT, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
    shards = [a for f in folders for a in ("--shards", f)]
    code, _, err = run_cli(capsys, "fit", *shards, "--out", tmp_path / "wode", *FAST)
    assert_one_line_error(code, err, str(folders[0]), str(folders[1]), "d_thr")
    config = tmp_path / "train.yaml"
    config.write_text(
        yaml.safe_dump({"labels": ["misalignment_px"], "augment": {"enabled": False}})
    )
    run = tmp_path / "run"
    code, _, err = run_cli(capsys, "fit", *shards, "--config", config, "--out", run, *FAST)
    assert code == 0, err
    entries = load_checkpoint(run / "best.pt")["data"]["datasets"]
    assert [e["pipeline_name"] for e in entries] == ["kitti_odometry_1", "kitti_odometry_2"]
    assert [e["source_kind"] for e in entries] == ["kitti_odometry"] * 2
    for n, folder in enumerate(folders, 1):
        out_dir = tmp_path / f"eval_{n}"
        code, _, err = run_cli(
            capsys, "eval", "--checkpoint", run / "best.pt", "--shards", folder, "--out", out_dir,
            "--workers", 0, "--device", "cpu",
        )  # fmt: skip
        assert code == 0, err
        metrics = json.loads((out_dir / "metrics.json").read_text())
        assert metrics["same_data_as_training"] and "misalignment_px" in metrics["labels"]
