"""The plan of a run (pure, no I/O): frames per split, shard jobs of consecutive global sample
indices, their fingerprints, and the seeding of each sample's disturbance.

Global sample indices run ``train``, then ``test``, then ``seen`` (then ``drift``, the test
frames again, when the pipeline has a drift split, then ``sequence``, frames past the source's,
when it has a sequence split: :mod:`~calq_datagen.run.sequence`), grouped by frame; each split
is cut into shards of ``samples_per_shard`` consecutive indices. The disturbance of global
sample ``k`` is drawn from ``np.random.default_rng([seed, k])`` alone (:func:`sample_rng`;
uniform, or label-balanced in the train and seen splits of ``sampling: balanced``,
:mod:`~calq_datagen.run.sampling`), so the content does not depend on the number of workers,
the backend or the order in which shards finish.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calq_datagen.geometry.disturbance import sample_disturbance
from calq_datagen.run.config import PipelineConfig
from calq_datagen.run.sequence import sequence_frames
from calq_datagen.shards import SCHEMA_VERSION, SPLITS, shard_name
from calq_datagen.sources import split_by_sequence, split_frames
from calq_datagen.sources.frame import StereoFrame


@dataclass(frozen=True)
class FrameSamples:
    """One frame and the global sample indices a shard makes from it."""

    frame: StereoFrame
    sample_indices: tuple[int, ...]


@dataclass(frozen=True)
class ShardJob:
    """One task: the shard ``path`` (relative to OUT) holding samples ``start .. stop - 1``."""

    path: str
    split: str
    start: int
    stop: int
    groups: tuple[FrameSamples, ...]
    fingerprint: str

    @property
    def capacity(self) -> int:
        return self.stop - self.start

    @property
    def record_name(self) -> str:
        return f"{self.split}-{Path(self.path).name}.json"


@dataclass(frozen=True)
class Plan:
    """Frames per split (the splits the run makes) and the shard jobs, in global sample order."""

    frames: dict[str, tuple[StereoFrame, ...]]
    jobs: tuple[ShardJob, ...]
    totals: dict[str, int]

    def start_of(self, split: str) -> int:
        """The global index of ``split``'s first sample (its offset)."""
        return sum(self.totals[s] for s in SPLITS[: SPLITS.index(split)] if s in self.totals)


def _fingerprint(config_hash: str, path: str, groups: Iterable[FrameSamples]) -> str:
    items = [
        [g.frame.frame_id, str(g.frame.left_path), str(g.frame.right_path), list(g.sample_indices)]
        for g in groups
    ]
    # the schema version enters so that a resumed run remakes the shards of an older version
    text = json.dumps([config_hash, SCHEMA_VERSION, path, items], separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def plan_jobs(
    frames_by_split: Mapping[str, Sequence[StereoFrame]],
    samples_per_frame: Mapping[str, int],
    samples_per_shard: int,
    config_hash: str,
) -> Plan:
    """Cut every split into shard jobs of consecutive global sample indices.

    Args:
        frames_by_split: frames of ``train``, ``test`` and ``seen`` (``seen`` = train frames),
            and ``drift`` and ``sequence`` when the run has those splits.
        samples_per_frame: samples per frame of each split; the splits it names are made (in
            :data:`~calq_datagen.shards.SPLITS` order).
        samples_per_shard: shard capacity.
        config_hash: enters each job's fingerprint.
    """
    jobs: list[ShardJob] = []
    totals: dict[str, int] = {}
    offset = 0
    splits = [s for s in SPLITS if s in samples_per_frame]
    for split in splits:
        frames = tuple(frames_by_split.get(split, ()))
        K = samples_per_frame.get(split, 0)
        n = len(frames) * K
        totals[split] = n
        for shard, a in enumerate(range(0, n, samples_per_shard)):
            b = min(a + samples_per_shard, n)
            groups = tuple(
                FrameSamples(
                    frames[f],
                    tuple(offset + j for j in range(max(a, f * K), min(b, (f + 1) * K))),
                )
                for f in range(a // K, (b - 1) // K + 1)
            )
            path = f"{split}/{shard_name(shard)}"
            fp = _fingerprint(config_hash, path, groups)
            jobs.append(ShardJob(path, split, offset + a, offset + b, groups, fp))
        offset += n
    totals["all"] = offset
    return Plan({s: tuple(frames_by_split.get(s, ())) for s in splits}, tuple(jobs), totals)


def sample_rng(seed: int, k: int) -> np.random.Generator:
    """The generator of global sample ``k``'s disturbance: ``default_rng([seed, k])``."""
    return np.random.default_rng([int(seed), int(k)])


def disturbance_for(seed: int, k: int, d_thr: Sequence[float], range_factor: float) -> np.ndarray:
    """The uniform disturbance (6,) of global sample ``k``: from :func:`sample_rng` alone."""
    rng = sample_rng(seed, k)
    return sample_disturbance(rng, np.asarray(d_thr, dtype=np.float64), range_factor)


def split_frames_for(
    config: PipelineConfig, frames: Sequence[StereoFrame]
) -> dict[str, list[StereoFrame]]:
    """``{"train", "test", "seen"}`` frame lists: the configured split; seen = train frames;
    with a drift split also ``drift`` = the test frames; with a sequence split also
    ``sequence``, frames past the source's (:func:`~calq_datagen.run.sequence.sequence_frames`)."""
    sp = config.split
    if sp.test_sequences is not None:
        parts = split_by_sequence(list(frames), list(sp.test_sequences))
    else:
        parts = split_frames(list(frames), ratio=sp.ratio, seed=sp.seed)
    train, test = list(parts["train"]), list(parts["test"])
    out = {"train": train, "test": test, "seen": train}
    if config.drift_split is not None:
        out["drift"] = test
    if config.sequence_split is not None:
        out["sequence"] = sequence_frames(frames, config.sequence_split, config.source.seed or 0)
    return out


def samples_per_frame_of(config: PipelineConfig) -> dict[str, int]:
    """Samples per frame of each split: ``samples_per_frame`` for train and test,
    ``seen_samples_per_frame`` for seen, ``drift_split.samples_per_frame`` for drift, 1 for
    sequence (only when the pipeline has those splits)."""
    out = {
        "train": config.samples_per_frame,
        "test": config.samples_per_frame,
        "seen": config.seen_samples_per_frame,
    }
    if config.drift_split is not None:
        out["drift"] = config.drift_split.samples_per_frame
    if config.sequence_split is not None:
        out["sequence"] = 1
    return out
