"""Pipeline config: typed loading, unknown keys, bad values, ${DATA_ROOT}, the config hash."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from calq_common.errors import ConfigError
from calq_datagen.recipes import recipe_names
from calq_datagen.run.config import PIPELINES_DIR, PipelineConfig, find_pipeline, load_config

MINIMAL = {
    "name": "unit",
    "source": {"kind": "kitti", "root": "${DATA_ROOT}"},
    "d_thr": 0.05,
    "samples_per_frame": 4,
}


def _write(tmp_path: Path, data: dict, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_minimal_file_gets_the_documented_defaults(tmp_path, monkeypatch):
    monkeypatch.delenv("DATA_ROOT", raising=False)
    cfg = load_config(_write(tmp_path, MINIMAL), data_root="/data/kitti/")
    assert isinstance(cfg, PipelineConfig)
    assert cfg.source.root == "/data/kitti"
    assert cfg.d_thr == 0.05 and cfg.d_thr_vector == (0.05,) * 6
    assert cfg.range_factor == 1.5
    assert cfg.seen_samples_per_frame == 0
    assert cfg.output_size is None
    assert cfg.alpha == 0.0
    assert (cfg.split.ratio, cfg.split.seed, cfg.split.test_sequences) == (0.8, 0, None)
    assert cfg.samples_per_shard == 256
    assert cfg.compression == "none"
    assert cfg.labels == ("wode",) and not cfg.with_e_epi
    assert cfg.method == "fast" and cfg.seed == 0 and cfg.max_frames is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


def test_full_file_round_trips(tmp_path):
    data = {
        **MINIMAL,
        "source": {
            "kind": "kitti",
            "root": "/k",
            "drives": ["2011_09_26_drive_*"],
            "cameras": ["2", "3"],
            "prefer": "extract",
            "calibration": "${DATA_ROOT}/calib.txt",
        },
        "d_thr": [0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
        "output_size": [128, 48],
        "split": {"test_sequences": ["2011_09_26_drive_0048_extract"]},
        "labels": ["wode", "e_epi"],
        "compression": "lzf",
        "seen_samples_per_frame": 0,
        "max_frames": 3,
    }
    cfg = load_config(_write(tmp_path, data), data_root="/d")
    assert cfg.source.cameras == ("02", "03")
    assert cfg.source.calibration == "/d/calib.txt"
    assert cfg.source.options() == {  # calibration of kitti is applied by the generator
        "drives": ["2011_09_26_drive_*"],
        "cameras": ["02", "03"],
        "prefer": "extract",
    }
    assert cfg.d_thr_vector[3] == 0.01 and cfg.output_size == (128, 48)
    assert cfg.with_e_epi and cfg.compression == "lzf" and cfg.max_frames == 3
    assert PipelineConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.replace(seed=5).seed == 5


def test_unknown_keys_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key 'sampels_per_frame'"):
        load_config(_write(tmp_path, {**MINIMAL, "sampels_per_frame": 3}), data_root="/d")
    bad_source = {**MINIMAL, "source": {**MINIMAL["source"], "drive": "x"}}
    with pytest.raises(ConfigError, match=r"unknown key source\.'drive'"):
        load_config(_write(tmp_path, bad_source), data_root="/d")
    with pytest.raises(ConfigError, match=r"unknown key split\.'ratoi'"):
        load_config(_write(tmp_path, {**MINIMAL, "split": {"ratoi": 0.5}}), data_root="/d")


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("d_thr", -0.1, "d_thr: expected a positive number or a list of 6"),
        ("d_thr", [0.1, 0.1], "d_thr: expected a positive number or a list of 6"),
        ("samples_per_frame", 0, "samples_per_frame: expected an integer >= 1"),
        ("samples_per_frame", 2.5, "samples_per_frame: expected an integer"),
        ("seen_samples_per_frame", -1, "seen_samples_per_frame: expected an integer >= 0"),
        ("output_size", [64], r"output_size: expected \[w, h\]"),
        ("output_size", "64x", r"output_size: expected \[w, h\]"),
        ("range_factor", 0, "range_factor: expected a positive number"),
        ("alpha", 2.0, r"alpha: expected a number in \[-1.0, 1.0\]"),
        ("compression", "gzip", "compression: expected one of none, lzf, blosc-lz4"),
        ("labels", ["e_epi"], r"labels: expected \[wode\] or wode first, then any of"),
        ("method", "slow", "method: expected one of fast, reference"),
        ("split", {"ratio": 1.5}, r"split.ratio: expected a number in \[0.0, 1.0\]"),
        ("seed", True, "seed: expected an integer"),
        ("source", {"kind": "kittty", "root": "x"}, "source.kind: expected one of kitti"),
        ("source", {"kind": "kitti", "root": "x", "cameras": ["a", "b"]}, "source.cameras"),
    ],
)
def test_bad_values_name_key_and_expectation(tmp_path, key, value, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_config(_write(tmp_path, {**MINIMAL, key: value}), data_root="/d")
    assert "\n" not in str(info.value) and "p.yaml" in str(info.value)


def test_source_options_must_fit_the_kind(tmp_path):
    euroc = {**MINIMAL, "source": {"kind": "euroc", "root": "/e", "drives": ["x"]}}
    with pytest.raises(ConfigError, match=r"source\.drives: not an option of a euroc source"):
        load_config(_write(tmp_path, euroc))
    synth = {
        "kind": "synthetic",
        "root": "data/s",
        "frames": 4,
        "seed": 2,
        "image_size": "348x128",
        "calibration": "c.txt",
    }
    cfg = load_config(_write(tmp_path, {**MINIMAL, "source": synth}))
    assert cfg.source.options() == {
        "frames": 4,
        "seed": 2,
        "image_size": [348, 128],
        "calibration": "c.txt",
    }
    folder = {"kind": "folder", "root": "/f", "name": "rig", "calibration": "c.yaml"}
    cfg = load_config(_write(tmp_path, {**MINIMAL, "source": folder}))
    assert cfg.source.options() == {"name": "rig", "calibration": "c.yaml"}
    bad = {**MINIMAL, "source": {**synth, "image_size": [0, 3]}}
    with pytest.raises(ConfigError, match=r"source.image_size: expected \[w, h\]"):
        load_config(_write(tmp_path, bad))


def test_missing_required_key(tmp_path):
    data = {k: v for k, v in MINIMAL.items() if k != "d_thr"}
    with pytest.raises(ConfigError, match="missing required key d_thr"):
        load_config(_write(tmp_path, data), data_root="/d")


def test_data_root_from_argument_environment_or_a_clear_error(tmp_path, monkeypatch):
    path = _write(tmp_path, MINIMAL)
    monkeypatch.delenv("DATA_ROOT", raising=False)
    with pytest.raises(ConfigError, match=r"source.root uses \$\{DATA_ROOT\}.*--data-root"):
        load_config(path)
    monkeypatch.setenv("DATA_ROOT", "/env/root")
    assert load_config(path).source.root == "/env/root"
    assert load_config(path, data_root="/arg").source.root == "/arg"
    other = {**MINIMAL, "source": {"kind": "kitti", "root": "${HOME}/x"}}
    with pytest.raises(ConfigError, match=r"unknown variable \$\{HOME\}"):
        load_config(_write(tmp_path, other))


def test_root_without_variable_needs_no_data_root(tmp_path, monkeypatch):
    monkeypatch.delenv("DATA_ROOT", raising=False)
    data = {**MINIMAL, "source": {"kind": "synthetic", "root": "data/s", "frames": 3}}
    assert load_config(_write(tmp_path, data)).source.frames == 3


def test_yaml_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML at line"):
        load_config(bad)
    bad.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="expected a YAML mapping"):
        load_config(bad)
    with pytest.raises(ConfigError, match="pipeline file not found"):
        load_config(tmp_path / "nope.yaml")


def test_config_hash_is_canonical_and_overrides_enter_it(tmp_path):
    path = _write(tmp_path, MINIMAL)
    reordered = _write(tmp_path, dict(reversed(list(MINIMAL.items()))), "q.yaml")
    a = load_config(path, data_root="/d")
    b = load_config(reordered, data_root="/d")
    assert a.to_json() == b.to_json() and a.config_hash() == b.config_hash()
    assert len(a.config_hash()) == 64 and " " not in a.to_json()
    c = load_config(path, data_root="/d", overrides={"seed": 1, "max_frames": None})
    assert c.seed == 1 and c.max_frames is None and c.config_hash() != a.config_hash()
    d = load_config(path, data_root="/d", overrides={"output_size": (64, 24)})
    assert d.output_size == (64, 24)
    with pytest.raises(ConfigError, match="samples_per_shard: expected an integer >= 1"):
        load_config(path, data_root="/d", overrides={"samples_per_shard": 0})
    assert load_config(path, data_root="/elsewhere").config_hash() != a.config_hash()


def test_the_shipped_default_learns_a_label_a_drift_shows():
    """``make dataset`` / ``make train``: the drift geometry and ``misalignment_px`` (BENCHMARKS
    6: WODE is not learnt there); the paper's WODE recipe is its own pair of files."""
    import yaml

    from calq_train.config import config_from_dict

    synthetic = load_config(find_pipeline("synthetic"))
    assert synthetic.geometry == "drift" and "misalignment_px" in synthetic.labels
    paper = load_config(find_pipeline("synthetic_paper"))
    assert paper.geometry == "paper" and tuple(paper.labels) == ("wode",)
    assert paper.source == synthetic.source  # the same rendered frames
    for name, labels in (("train_small", ("misalignment_px",)), ("train_paper", ("wode",))):
        data = yaml.safe_load((PIPELINES_DIR / f"{name}.yaml").read_text())
        assert config_from_dict(data, name).labels == labels


def test_shipped_pipelines_all_load(monkeypatch):
    monkeypatch.setenv("DATA_ROOT", "/data")
    names = set(recipe_names())  # the EuRoC sequences share euroc.yaml
    expected = {"synthetic", "kitti_0926", "euroc_mh01"}
    expected |= {"kitti_0928", "kitti_0929", "kitti_0930", "kitti_1003"}
    expected |= {f"euroc_mh0{i}" for i in range(2, 6)}
    expected |= {f"euroc_v{a}0{b}" for a in (1, 2) for b in (1, 2, 3)}
    assert expected <= names
    for name in names:
        load_config(name)
    kitti = load_config("kitti_0926")
    assert kitti.source.kind == "kitti" and kitti.d_thr == 0.05
    assert kitti.source.root.startswith("/data") and kitti.source.prefer == "extract"
    euroc = load_config("euroc_mh01")
    assert euroc.source.kind == "euroc" and euroc.d_thr == 0.025
    assert euroc.source.sequences == ("MH_01_easy",)
    synthetic = load_config(find_pipeline("synthetic"))
    assert synthetic.source.kind == "synthetic" and synthetic.source.root == "data/synthetic"
