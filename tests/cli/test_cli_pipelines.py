"""The shipped pipelines: ``calq-datagen pipelines``, the package they ship in, and the EuRoC
sequences that share pipelines/euroc.yaml (each the config its own file used to be)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import pytest
from conftest import REPO_ROOT

from calq_datagen.cli import main
from calq_datagen.recipes import (
    EUROC_VARIANTS,
    euroc_name,
    pipelines_dir,
    recipe_names,
    sequence_recipe,
    with_variant,
)
from calq_datagen.run.config import find_pipeline, load_config

# The config hashes of the eleven EuRoC files before they became one recipe (DATA_ROOT=/data):
# the same hash, so the same datasets.
EUROC_HASHES = {
    "euroc_mh01": "623379b2df2a8bd1",
    "euroc_mh02": "38b86e6525e28c51",
    "euroc_mh03": "ba6d4e3e9e7a9a8f",
    "euroc_mh04": "24a6e7f0f5a0b46d",
    "euroc_mh05": "e4a2fa71e7e2210b",
    "euroc_v101": "92a3125950008d4b",
    "euroc_v102": "1518ac748ac654cf",
    "euroc_v103": "a30b6acedd975a66",
    "euroc_v201": "cff84eddab0c492c",
    "euroc_v202": "3eca89570ecd5230",
    "euroc_v203": "2e60db1056c31633",
}


def run(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main(list(args))
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def test_the_recipes_are_the_package_calq_datagen_pipelines():
    assert pipelines_dir().resolve() == (REPO_ROOT / "pipelines").resolve()
    assert (pipelines_dir() / "synthetic.yaml").is_file()
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    setuptools = project["tool"]["setuptools"]
    assert setuptools["package-data"]["calq_datagen.pipelines"] == ["*.yaml"]
    assert "calq_datagen*" in setuptools["packages"]["find"]["include"]


def test_euroc_names_and_their_hashes():
    assert (
        euroc_name("MH_01_easy") == "euroc_mh01" and euroc_name("V2_03_difficult") == "euroc_v203"
    )
    assert set(EUROC_VARIANTS) == set(EUROC_HASHES)
    for name, sequence in EUROC_VARIANTS.items():
        assert find_pipeline(name).name == "euroc.yaml"
        config = load_config(name, data_root="/data")
        assert config.name == name and config.source.sequences == (sequence,)
        assert config.config_hash()[:16] == EUROC_HASHES[name], name
    assert load_config("euroc", data_root="/data").name == "euroc_mh01"  # the recipe itself


def test_a_variant_changes_name_and_sequence_only():
    data = {"name": "x", "source": {"kind": "euroc", "sequences": ["A"]}, "seed": 3}
    assert with_variant("euroc_v202", data) == {
        "name": "euroc_v202",
        "source": {"kind": "euroc", "sequences": ["V2_02_medium"]},
        "seed": 3,
    }
    assert with_variant("kitti_0926", data) is data


def test_a_pipeline_file_of_that_name_is_not_rewritten(tmp_path, monkeypatch):
    own = tmp_path / "pipelines" / "euroc_v101.yaml"
    own.parent.mkdir()
    text = (pipelines_dir() / "euroc.yaml").read_text().replace("MH_01_easy", "MH_05_difficult")
    own.write_text(text)
    monkeypatch.chdir(tmp_path)
    config = load_config("euroc_v101", data_root="/data")
    assert config.name == "euroc_mh01" and config.source.sequences == ("MH_05_difficult",)


def test_pipelines_lists_every_generation_recipe(capsys):
    code, out, err = run(capsys, "pipelines")
    assert code == 0 and err == ""
    lines = out.strip().splitlines()
    names = recipe_names()
    assert len(lines) == len(names) + 1 and lines[-1].startswith(f"({len(names)} pipelines in ")
    assert {"synthetic", "kitti_0926", "euroc_mh01", "euroc_v203", "euroc_mh01_bag"} <= set(names)
    assert not {"train_small", "euroc"} & set(names)  # training configs, the shared recipe
    synthetic = next(x for x in lines if x.startswith("synthetic "))
    assert synthetic.split()[:3] == ["synthetic", "synthetic", "drift"]
    v101 = next(x for x in lines if x.startswith("euroc_v101 "))
    assert v101.split()[1:3] == ["euroc", "paper"] and v101.endswith("V1_01_easy")
    code, out, _ = run(capsys, "pipelines", "--json")
    records = json.loads(out)
    assert [r["name"] for r in records] == names
    assert {"name", "kind", "geometry", "labels", "root", "sequences"} == set(records[0])


def test_generate_finds_a_shipped_pipeline_outside_the_checkout(tmp_path):
    """By name from another folder: the lookup is the package's, not the working folder's."""
    code = "from calq_datagen.run.config import find_pipeline; print(find_pipeline('synthetic'))"
    found = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert found.endswith("pipelines/synthetic.yaml") and not found.startswith(str(tmp_path))


def test_sequence_names_the_euroc_recipe_by_its_sequence(capsys, tmp_path, shared_data):
    from conftest import EUROC_ROOT

    assert sequence_recipe("euroc", "V1_02_medium") == "euroc_v102"
    assert sequence_recipe("euroc_mh01", "V2_03_difficult") == "euroc_v203"
    tiny = ["--max-frames", "2", "--samples-per-frame", "1", "--output-size", "64x40"]
    args = ["generate", "euroc", "--sequence", "V1_01_easy", "--data-root", str(EUROC_ROOT)]
    code, out, err = run(capsys, *args, "--out", str(tmp_path / "d"), *tiny, "--json")
    assert code == 0, err
    overrides = {"max_frames": 2, "samples_per_frame": 1, "output_size": [64, 40]}
    same = load_config("euroc_v101", data_root=EUROC_ROOT, overrides=overrides)
    assert json.loads(out)["config_hash"] == same.config_hash()
    for pipeline, sequence, message in (
        ("kitti_0926", "V1_01_easy", "only the EuRoC recipe (euroc) takes a sequence"),
        ("euroc", "V9_09", "--sequence: expected one of MH_01_easy,"),
    ):
        code, _, err = run(capsys, "generate", pipeline, "--sequence", sequence, "--out", "x")
        assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, err
