"""The parallel, deterministic, resumable shard generator.

A run turns a :class:`~calq_datagen.run.config.PipelineConfig` into a dataset folder (layout in
:mod:`calq_datagen.shards`):

1. **Plan** (:mod:`~calq_datagen.run.plan`, main process, cheap): open the source's frames
   (:mod:`~calq_datagen.run.frames`), split them by frame into ``train`` / ``test``; ``train``
   and ``test`` get ``samples_per_frame`` samples per frame, ``seen`` gets
   ``seen_samples_per_frame`` fresh samples of each training frame, cut into shard jobs.
2. **Seeding**: the disturbance of global sample ``k`` is drawn from
   ``np.random.default_rng([seed, k])`` alone, so the content does not depend on the number of
   workers, the backend or the order in which shards finish.
3. **Run** (:mod:`~calq_datagen.run.backends`): one task per shard (joblib ``loky`` processes,
   or Dask). A task (:mod:`~calq_datagen.run.worker`) reads each frame's images once, makes its
   samples, writes the shard through a temporary name, and records a sidecar
   ``OUT/.partial/<split>-shard-NNNNN.json`` (checksum, count, fingerprint of the plan).
   Workers return only that small record.
4. **Finish** (:mod:`~calq_datagen.run.output`): ``manifest.json`` is written last,
   atomically; then ``.partial`` is removed.

Re-running the same command resumes: shards whose file checksum matches their record (sidecar
or manifest) and whose plan fingerprint is unchanged are kept; the rest are made again. An
output folder holding another config is refused unless ``overwrite``.

:func:`generate` runs it all silently; a command line that shows progress calls its two steps,
:func:`prepare_run` (which knows how many samples the run has and keeps) and
:func:`run_prepared`, with a :data:`~calq_common.progress.Progress` for each.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from calq_common.errors import ConfigError, SourceError
from calq_common.lock import FolderLock
from calq_common.progress import Progress
from calq_datagen import __version__
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.run.backends import BACKENDS, execute
from calq_datagen.run.config import PipelineConfig
from calq_datagen.run.frames import open_frames, probe_channels
from calq_datagen.run.info import dataset_info
from calq_datagen.run.output import (
    ShardResult,
    finish_output,
    kept_record,
    prepare_output,
    remove_temporaries,
    stray_shards,
)
from calq_datagen.run.plan import Plan, ShardJob, plan_jobs, samples_per_frame_of, split_frames_for
from calq_datagen.run.sampling import label_high
from calq_datagen.run.sequence import SPLIT as SEQUENCE_SPLIT
from calq_datagen.run.spec import DriftSettings, LabelSpec, RunSpec, SequenceSplitLayout
from calq_datagen.shards import SCHEMA_VERSION, SPLITS
from calq_datagen.sources.base import single_calibration
from calq_datagen.sources.frame import StereoFrame


@dataclass(frozen=True)
class RunOptions:
    """How a run executes (none of it enters the config hash or the data).

    Args:
        workers: parallel worker processes (1: in this process); at most the CPU count
            (:func:`capped_workers`).
        backend: ``"loky"`` (joblib processes) or ``"dask"`` (``scheduler`` address, or a local
            cluster of ``workers`` processes).
        scheduler: the Dask scheduler address (``backend="dask"``).
        overwrite: replace a dataset of another config (or of this one) in the output folder.
        skip_bad: skip (and count) frames whose images cannot be read instead of stopping.
        allow_upscale: accept an ``output_size`` larger than the input images.
    """

    workers: int = 1
    backend: str = "loky"
    scheduler: str | None = None
    overwrite: bool = False
    skip_bad: bool = False
    allow_upscale: bool = False

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend {self.backend!r}: expected one of {', '.join(BACKENDS)}")
        if int(self.workers) < 1:
            raise ConfigError(f"workers: expected an integer >= 1, got {self.workers!r}")
        object.__setattr__(self, "workers", capped_workers(self.workers))


@dataclass(frozen=True)
class PreparedRun:
    """A planned run whose output folder is claimed: what is kept and what is still to make."""

    config: PipelineConfig
    out: Path
    options: RunOptions
    plan: Plan
    spec: RunSpec
    kept: dict[str, ShardResult]
    pending: tuple[ShardJob, ...]
    delta_thr: float
    unmatched: int
    started: float
    lock: FolderLock
    notes: tuple[str, ...] = ()

    @property
    def total_samples(self) -> int:
        """Samples of the whole plan."""
        return self.plan.totals["all"]

    @property
    def kept_samples(self) -> int:
        """Samples of the plan already in kept shards."""
        return self.total_samples - sum(j.capacity for j in self.pending)


@dataclass(frozen=True)
class GenerateResult:
    """Summary of a run."""

    out: Path
    config_hash: str
    totals: dict[str, int]
    shards: tuple[ShardResult, ...]
    generated_shards: int
    kept_shards: int
    generated_samples: int
    skipped_frames: tuple[str, ...]
    unmatched_images: int
    seconds: float
    peak_rss_mb: float
    image_shape: tuple[int, int, int]
    workers: int
    backend: str
    notes: tuple[str, ...] = ()

    @property
    def samples_per_s(self) -> float:
        return self.generated_samples / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        t = self.totals
        more = "".join(f", {k} {t[k]}" for k in ("drift", "sequence") if k in t)
        lines = [
            f"dataset {self.out}: {t.get('all', 0)} samples "
            f"(train {t.get('train', 0)}, test {t.get('test', 0)}, seen {t.get('seen', 0)}{more}), "
            f"images {self.image_shape[1]}x{self.image_shape[0]}x{self.image_shape[2]}",
            f"made {self.generated_samples} samples in {self.generated_shards} shards "
            f"({self.kept_shards} kept) in {self.seconds:.1f} s = {self.samples_per_s:.1f} "
            f"samples/s with {self.workers} {self.backend} worker(s)"
            + (f"; peak RSS per worker {self.peak_rss_mb:.0f} MB" if self.generated_shards else ""),
            f"config hash {self.config_hash[:16]}",
        ]
        if self.unmatched_images:
            lines.append(f"left out {self.unmatched_images} image(s) without a stereo partner")
        if self.skipped_frames:
            lines.append(
                f"skipped {len(self.skipped_frames)} unreadable frame(s): "
                + ", ".join(self.skipped_frames[:5])
                + (" ..." if len(self.skipped_frames) > 5 else "")
            )
        return "\n".join(lines + list(self.notes))


def _frames(
    config: PipelineConfig,
    options: RunOptions,
    frames: Sequence[StereoFrame] | None,
    progress: Progress | None,
) -> tuple[list[StereoFrame], int]:
    """The frames to generate from and the number of images left unpaired."""
    if frames is None:
        found = open_frames(
            config, workers=options.workers, skip_bad=options.skip_bad, progress=progress
        )
        frames, unmatched = list(found.frames), found.unmatched
    else:
        frames, unmatched = list(frames), 0
    if not frames:
        raise SourceError("no frames to generate from")
    return frames, unmatched


def _run_spec(
    config: PipelineConfig,
    out: Path,
    calib: StereoCalibration,
    channels: int,
    skip_bad: bool,
    plan: Plan,
) -> RunSpec:
    """The recipe every task shares: sample settings, image shape and the shards' info."""
    sequence = None
    if config.sequence_split is not None:
        sequence = SequenceSplitLayout(plan.start_of(SEQUENCE_SPLIT), config.sequence_split.frames)
    info = dataset_info(config, calib, channels)
    spec = RunSpec(
        out=str(out.resolve()),
        info=info,
        compression=config.compression,
        labels=LabelSpec.of(config),
        with_e_epi=config.with_e_epi,
        skip_bad=skip_bad,
        drift=DriftSettings.of(config),
        sequence=sequence,
    )
    high = label_high(spec, calib)  # None for uniform sampling
    return dataclasses.replace(spec, info=dataclasses.replace(info, label_high=high))


def prepare_run(
    config: PipelineConfig,
    out: str | Path,
    options: RunOptions | None = None,
    *,
    frames: Sequence[StereoFrame] | None = None,
    progress: Progress | None = None,
) -> PreparedRun:
    """Open the source, plan the run, claim ``out`` and find the shards an earlier run left.

    Args:
        config: the resolved pipeline.
        out: the dataset folder.
        options: how the run executes (default :class:`RunOptions`).
        frames: the frames to use instead of opening ``config.source`` (tests, tools).
        progress: called with the number of synthetic pairs just rendered, when the source's
            sequence must be rendered first.
    """
    options = RunOptions() if options is None else options
    started = time.perf_counter()
    out = Path(out)
    frames, unmatched = _frames(config, options, frames, progress)
    calib = single_calibration(frames)
    by_split = split_frames_for(config, frames)
    plan = plan_jobs(
        by_split, samples_per_frame_of(config), config.samples_per_shard, config.config_hash()
    )
    channels = probe_channels(frames, options.skip_bad)
    _validate_output_size(config, calib, options.allow_upscale)
    spec = _run_spec(config, out, calib, channels, options.skip_bad, plan)
    state = prepare_output(out, config, options.overwrite)
    try:
        kept, pending, notes = _sort_jobs(plan, out, state.records, config.config_hash())
    except BaseException:
        state.lock.release()
        raise
    delta_thr = spec.info.delta_thr
    return PreparedRun(
        config,
        out,
        options,
        plan,
        spec,
        kept,
        tuple(pending),
        delta_thr,
        unmatched,
        started,
        state.lock,
        tuple(notes),
    )


def _sort_jobs(
    plan: Plan, out: Path, records: dict[str, ShardResult], config_hash: str
) -> tuple[dict[str, ShardResult], list[ShardJob], list[str]]:
    """The shards an earlier run left that can be kept, the jobs still to run, and what the
    check of the earlier records found (corrected entries, recovered shards, strays)."""
    kept: dict[str, ShardResult] = {}
    pending: list[ShardJob] = []
    notes: list[str] = []
    for job in plan.jobs:
        k = kept_record(job, out, records, config_hash)
        if k is None:
            pending.append(job)
            continue
        kept[job.path] = k.record
        if k.note:
            notes.append(k.note)
    strays = stray_shards(out, {j.path for j in plan.jobs})
    if strays:
        notes.append(
            f"stray shard file(s) not in this dataset: {', '.join(strays)} "
            "(left in place; verify reports them until they are removed)"
        )
    return kept, pending, notes


def _validate_output_size(config: PipelineConfig, calib: StereoCalibration, allow: bool) -> None:
    """Refuse an ``output_size`` larger than the input images unless ``allow``."""
    if config.output_size is None or allow:
        return
    (w, h), (W, H) = config.output_size, calib.image_size
    if w > W or h > H:
        raise ConfigError(
            f"output_size {w}x{h} is larger than the input images ({W}x{H}): upscaling adds "
            "no detail and multiplies the data; pass --allow-upscale to do it anyway"
        )


def capped_workers(workers: int) -> int:
    """``workers`` limited to the CPUs this process may run on."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(int(workers), cpus))


def run_prepared(run: PreparedRun, *, progress: Progress | None = None) -> GenerateResult:
    """Make the pending shards of ``run``, then write its manifest.

    ``progress`` is called with the number of samples of each shard just finished (the kept
    ones, :attr:`PreparedRun.kept_samples`, are not reported). Returns the run's
    :class:`GenerateResult`; the dataset's manifest is in ``out/manifest.json``.
    """
    opts = run.options
    done = dict(run.kept)
    made, peak = 0, 0.0
    try:
        for r in execute(run.pending, run.spec, opts.workers, opts.backend, opts.scheduler):
            done[r.path] = r
            made += r.count
            peak = max(peak, r.peak_rss_mb)
            if progress is not None:
                progress(r.stop - r.start)
        shards = tuple(done[j.path] for j in run.plan.jobs)
        manifest = _manifest(run, shards)
        finish_output(run.out, manifest)
    except BaseException:
        remove_temporaries(run.out)  # the workers are gone: what they left half-written goes too
        raise
    finally:
        run.lock.release()
    return GenerateResult(
        out=run.out,
        config_hash=manifest["config_hash"],
        totals=manifest["totals"],
        shards=shards,
        generated_shards=len(run.pending),
        kept_shards=len(run.kept),
        generated_samples=made,
        skipped_frames=tuple(manifest["skipped_frames"]),
        unmatched_images=run.unmatched,
        seconds=time.perf_counter() - run.started,
        peak_rss_mb=peak,
        image_shape=run.spec.image_shape,
        workers=opts.workers,
        backend=opts.backend,
        notes=run.notes,
    )


def _manifest(run: PreparedRun, shards: Sequence[ShardResult]) -> dict[str, Any]:
    """The manifest of a finished run: config, hash, every shard, totals, what was left out."""
    splits = [s for s in SPLITS if s in run.plan.frames]
    totals = {s: sum(r.count for r in shards if r.split == s) for s in splits}
    totals["all"] = sum(totals[s] for s in splits)
    skipped = sorted({f for r in shards for f in r.skipped_frames})
    sampling = run.spec.sampling
    return {
        **({"sampling": sampling} if sampling != "uniform" else {}),  # uniform: as it was
        "schema_version": SCHEMA_VERSION,
        "calq_version": __version__,
        "config": run.config.to_dict(),
        "config_hash": run.config.config_hash(),
        "image_shape": list(run.spec.image_shape),
        "delta_thr": run.delta_thr,
        "frames": {s: len(run.plan.frames[s]) for s in splits},
        "shards": [r.entry() for r in shards],
        "totals": totals,
        "skipped_frames": skipped,
        "unmatched_images": run.unmatched,
    }


def generate(
    config: PipelineConfig,
    out: str | Path,
    options: RunOptions | None = None,
    *,
    frames: Sequence[StereoFrame] | None = None,
) -> GenerateResult:
    """Generate (or resume) the dataset of ``config`` in ``out``, silently.

    Args:
        config: the resolved pipeline.
        out: the dataset folder.
        options: how the run executes (default :class:`RunOptions`).
        frames: the frames to use instead of opening ``config.source`` (tests, tools).

    Returns:
        The run's :class:`GenerateResult`; the dataset's manifest is in ``out/manifest.json``.
    """
    return run_prepared(prepare_run(config, out, options, frames=frames))


def result_dict(result: GenerateResult) -> dict[str, Any]:
    """JSON-able form of a :class:`GenerateResult` (for ``--json`` and benchmarks)."""
    d = asdict(result)
    d["out"] = str(result.out)
    d["samples_per_s"] = result.samples_per_s
    d["shards"] = [r.entry() for r in result.shards]
    return d
