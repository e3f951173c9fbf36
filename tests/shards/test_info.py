"""DatasetInfo, the one decoding of a shard's root attributes: what the generator writes reads
back equal, older shards get the contract's defaults, unusable attributes are one line, and a
generated dataset's info is what its pipeline asked for."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from calq_common.errors import ShardError
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.run.config import from_dict
from calq_datagen.run.generate import generate
from calq_datagen.shards import (
    DatasetInfo,
    SampleRecord,
    ShardLayout,
    ShardReader,
    ShardWriter,
    shard_paths,
)
from calq_datagen.synthetic.render import default_calibration

H, W = 12, 32


def _info(**more) -> DatasetInfo:
    calib = default_calibration()
    return DatasetInfo(
        calibration_json=calib.to_json(),
        d_thr=(0.05, 0.05, 0.05, 0.01, 0.01, 0.01),
        delta_thr=0.25,
        range_factor=1.5,
        seed=3,
        rectification=RectificationSpec((W, H), 0.0, "fast"),
        pipeline=json.dumps({"name": "rig", "alpha": 0.0, "method": "fast", "source": {}}),
        image_shape=(H, W, 3),
        **more,
    )


def _write(path: Path, info: DatasetInfo) -> Path:
    img = np.zeros((H, W, 3), np.uint8)
    record = SampleRecord(img, img, 0.5, 0.1, np.zeros(6), np.ones(6), (0, 0, W, H), "f0", 0)
    attrs = {**info.to_attrs(), "split": "train"}
    with ShardWriter(path, ShardLayout((H, W, 3)), capacity=1, attrs=attrs) as w:
        w.append(record)
    return path


@pytest.mark.parametrize(
    "more",
    [
        {},
        {
            "geometry": "drift",
            "labels": ("wode", "misalignment_px"),
            "label_thresholds": {"wode": 1.0, "misalignment_px": 2.5},
            "disparities_px": (8.0, 32.0),
            "crop": (1, 2, 30, 10),
            "sampling": "balanced",
            "label_high": 1.75,
        },
    ],
)
def test_what_is_written_reads_back_equal(tmp_path: Path, more: dict) -> None:
    info = _info(**more)
    with ShardReader(_write(tmp_path / "shard-00000.h5", info)) as r:
        back = r.info
        attrs = r.attrs
    assert back == info and back.calibration == default_calibration()
    assert back.pipeline_name == "rig" and back.source_kind is None
    # uniform datasets record neither sampling nor label_high, paper ones no drift_crop
    assert ("drift_crop" in attrs) == (info.crop is not None)
    assert ("label_high" in attrs) == (info.sampling == "balanced")


def test_older_shards_get_the_defaults_and_bad_ones_one_line() -> None:
    v1 = {"calibration": default_calibration().to_json(), "delta_thr": 0.25, "d_thr": [0.05] * 6}
    info = DatasetInfo.from_attrs(v1, (H, W, 1), "old.h5")
    assert (info.geometry, info.labels, info.sampling) == ("paper", ("wode",), "uniform")
    assert info.label_thresholds == {"wode": 1.0} and info.output_size == (W, H)
    assert info.crop is None and info.label_high is None
    assert info.thresholds_of(["wode"]) == {"wode": 1.0}
    with pytest.raises(ShardError, match=r"^old.h5: unusable shard attributes") as exc:
        DatasetInfo.from_attrs({"calibration": "{}"}, (H, W, 1), "old.h5")
    assert "\n" not in str(exc.value)
    broken = dataclasses.replace(info, calibration_json="{}")
    with pytest.raises(ShardError, match="unusable calibration attribute"):
        _ = broken.calibration


def test_a_generated_dataset_records_its_recipe(tmp_path: Path) -> None:
    config = from_dict(
        {
            "name": "info-tiny",
            "source": {
                "kind": "synthetic",
                "root": str(tmp_path / "frames"),
                "frames": 3,
                "image_size": [232, 86],
            },
            "d_thr": 0.05,
            "samples_per_frame": 1,
            "output_size": [116, 43],
            "alpha": 0.2,
            "labels": ["wode", "misalignment_px"],
            "geometry": "drift",
        }
    )
    generate(config, tmp_path / "ds")
    with ShardReader(shard_paths(tmp_path / "ds", "train")[0]) as r:
        info = r.info
    assert info.rectification == RectificationSpec((116, 43), 0.2, "fast")
    assert info.image_shape == (43, 116, 3) and info.pipeline == config.to_json()
    assert info.labels == ("wode", "misalignment_px", "misalignment_px_exact")
    assert info.geometry == "drift" and info.crop is not None and info.source_kind == "synthetic"
    assert info.label_thresholds["misalignment_px"] > 0 and info.d_thr == (0.05,) * 6
