"""Per-sample columns of an evaluated split and ``predictions.csv``.

``predictions.csv`` (written by every ``calq-train eval`` beside ``metrics.json``): one row
per sample in split order, columns ``index`` (the sample's position in the split, from 0),
``frame_id``, then ``true_<label>, pred_<label>`` for each label of the checkpoint (label
units), and ``sequence_id, sequence_pos`` when the split has them (the ``sequence`` split:
frames sharing one true drift, :mod:`calq_check.aggregate`).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calq_check.aggregate import Sequences
from calq_common.atomic import atomic_write_text
from calq_common.errors import ShardError
from calq_datagen.shards import ShardReader
from calq_datagen.shards.schema import SEQUENCE_DATASETS
from calq_train.data import SplitIndex


@dataclass(frozen=True)
class SplitColumns:
    """Per sample of a split, in split order: ``frame_id`` (n,) str and, for a split that
    has them in every shard, its :class:`~calq_check.aggregate.Sequences` (else None)."""

    frame_id: np.ndarray
    sequences: Sequences | None


def _sequence_columns(reader: ShardReader, count: int) -> dict[str, np.ndarray]:
    """``sequence_id``, ``sequence_pos`` (count,) int64 of one shard; {} when it has neither."""
    out = {k: np.asarray(v, dtype=np.int64).reshape(-1) for k, v in reader.sequence().items()}
    for k, v in out.items():
        if v.size != count:
            raise ShardError(f"{reader.path}: {k} holds {v.size} values, the shard {count} samples")
    return out


def read_split_columns(index: SplitIndex) -> SplitColumns:
    """The frame ids and (when stored) sequence ids and positions of every sample of a split.

    ShardError when only some shards hold the sequence datasets, or a group repeats a
    position."""
    frames, parts = [], []
    for entry in index.shards:
        with ShardReader(entry.path) as reader:
            frames.append(reader.labels()["frame"])
            parts.append(_sequence_columns(reader, entry.count))
    frame_id = np.concatenate(frames) if frames else np.zeros(0, str)
    if not any(parts):
        return SplitColumns(frame_id, None)
    if not all(parts):
        missing = next(e.path for e, p in zip(index.shards, parts, strict=True) if not p)
        raise ShardError(f"{missing}: no sequence_id, the other shards of the split have one")
    seq = Sequences(*(np.concatenate([p[k] for p in parts]) for k in SEQUENCE_DATASETS))
    pairs = np.stack([seq.sequence_id, seq.sequence_pos], axis=1)
    if len(np.unique(pairs, axis=0)) != len(pairs):
        raise ShardError(
            f"{index.root}: split {index.split!r} repeats a (sequence_id, sequence_pos) pair, "
            "expected each frame of a group once"
        )
    return SplitColumns(frame_id, seq)


def write_predictions(
    path: str | Path,
    columns: SplitColumns,
    labels: Sequence[str],
    pred: np.ndarray,
    truth: np.ndarray,
) -> None:
    """Write ``predictions.csv`` (module docstring) atomically; ``pred``, ``truth`` (n, L)
    label units in split order."""
    names = ["index", "frame_id"]
    for k in labels:
        names += [f"true_{k}", f"pred_{k}"]
    if columns.sequences is not None:
        names += list(SEQUENCE_DATASETS)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    for i in range(len(pred)):
        row: list[object] = [i, columns.frame_id[i]]
        for c in range(len(labels)):
            row += [float(truth[i, c]), float(pred[i, c])]
        if columns.sequences is not None:
            row += [int(columns.sequences.sequence_id[i]), int(columns.sequences.sequence_pos[i])]
        writer.writerow(row)
    atomic_write_text(path, buf.getvalue(), fsync=False)
