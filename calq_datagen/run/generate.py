"""The parallel, deterministic, resumable shard generator.

A run turns a :class:`~calq_datagen.run.config.PipelineConfig` into a dataset folder (layout in
:mod:`calq_datagen.shards`):

1. **Plan** (main process, cheap): list the source's frames, split them by frame into
   ``train`` / ``test``; ``train`` and ``test`` get ``samples_per_frame`` samples per frame,
   ``seen`` gets ``seen_samples_per_frame`` fresh samples of each training frame. Global sample
   indices run ``train``, then ``test``, then ``seen``, grouped by frame; each split is cut into
   shards of ``samples_per_shard`` consecutive indices.
2. **Seeding**: the disturbance of global sample ``k`` is drawn from
   ``np.random.default_rng([seed, k])`` alone, so the content does not depend on the number of
   workers, the backend or the order in which shards finish.
3. **Run**: one task per shard (joblib ``loky`` processes, or Dask). A task reads each frame's
   images once, makes its samples, writes the shard through a temporary name, and records a
   sidecar ``OUT/.partial/<split>-shard-NNNNN.json`` (checksum, count, fingerprint of the plan).
   Workers return only that small record.
4. **Finish**: ``manifest.json`` is written last, atomically; then ``.partial`` is removed.

Re-running the same command resumes: shards whose file checksum matches their record (sidecar
or manifest) and whose plan fingerprint is unchanged are kept; the rest are made again. An
output folder holding another config is refused unless ``overwrite``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import resource
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from calq_common.errors import ConfigError, ImageError, ShardError, SourceError
from calq_common.images import read_image
from calq_datagen import __version__
from calq_datagen.geometry.disturbance import sample_disturbance
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.sample import Sample, make_sample
from calq_datagen.geometry.wode import wode_label
from calq_datagen.run.config import PipelineConfig
from calq_datagen.shards import (
    MANIFEST_NAME,
    SCHEMA_VERSION,
    SPLITS,
    ShardWriter,
    read_manifest,
    sha256_file,
    shard_name,
    write_manifest,
    write_text,
)
from calq_datagen.sources import open_source, split_by_sequence, split_frames
from calq_datagen.sources.base import single_calibration

PARTIAL_DIR = ".partial"
BACKENDS = ("loky", "dask")
_CONFIG_RECORD = "config.json"


# -- the plan -------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameSamples:
    """One frame and the global sample indices a shard makes from it."""

    frame: Any  # calq_datagen.sources.Frame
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
class RunSpec:
    """What every task needs besides its job: the sample recipe and the shard attributes."""

    out: str
    d_thr: tuple[float, ...]
    range_factor: float
    seed: int
    output_size: tuple[int, int] | None
    alpha: float
    method: str
    with_e_epi: bool
    compression: str
    image_shape: tuple[int, int, int]
    attrs: dict[str, Any]
    skip_bad: bool


@dataclass(frozen=True)
class ShardResult:
    """What a task returns (and what its sidecar records)."""

    path: str
    split: str
    start: int
    stop: int
    count: int
    sha256: str
    fingerprint: str
    skipped_frames: tuple[str, ...] = ()
    seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def entry(self) -> dict[str, Any]:
        """The manifest entry of this shard."""
        return {
            "path": self.path,
            "split": self.split,
            "count": self.count,
            "start": self.start,
            "stop": self.stop,
            "sha256": self.sha256,
            "fingerprint": self.fingerprint,
            "skipped_frames": list(self.skipped_frames),
        }

    @classmethod
    def from_entry(cls, e: dict[str, Any]) -> ShardResult:
        return cls(
            path=e["path"],
            split=e["split"],
            start=int(e["start"]),
            stop=int(e["stop"]),
            count=int(e["count"]),
            sha256=e["sha256"],
            fingerprint=e.get("fingerprint", ""),
            skipped_frames=tuple(e.get("skipped_frames", ())),
        )


@dataclass(frozen=True)
class Plan:
    """Frames per split and the shard jobs, in global sample order."""

    frames: dict[str, tuple[Any, ...]]
    jobs: tuple[ShardJob, ...]
    totals: dict[str, int]


def _fingerprint(config_hash: str, path: str, groups: Iterable[FrameSamples]) -> str:
    items = [
        [g.frame.frame_id, str(g.frame.left_path), str(g.frame.right_path), list(g.sample_indices)]
        for g in groups
    ]
    text = json.dumps([config_hash, path, items], separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def plan_jobs(
    frames_by_split: dict[str, Sequence[Any]],
    samples_per_frame: dict[str, int],
    samples_per_shard: int,
    config_hash: str,
) -> Plan:
    """Cut every split into shard jobs of consecutive global sample indices.

    Args:
        frames_by_split: frames of ``train``, ``test`` and ``seen`` (``seen`` = train frames).
        samples_per_frame: samples per frame of each split.
        samples_per_shard: shard capacity.
        config_hash: enters each job's fingerprint.
    """
    jobs: list[ShardJob] = []
    totals: dict[str, int] = {}
    offset = 0
    for split in SPLITS:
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
    return Plan({s: tuple(frames_by_split.get(s, ())) for s in SPLITS}, tuple(jobs), totals)


# -- one shard (runs in a worker) ------------------------------------------------------------


def disturbance_for(seed: int, k: int, d_thr: Sequence[float], range_factor: float) -> np.ndarray:
    """The disturbance (6,) of global sample ``k``: from ``default_rng([seed, k])`` alone."""
    rng = np.random.default_rng([int(seed), int(k)])
    return sample_disturbance(rng, np.asarray(d_thr, dtype=np.float64), range_factor)


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux ``clear_refs`` 5); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    """Peak resident memory of this process in MB: since the last reset (Linux ``VmHWM``), else
    over the process lifetime (``ru_maxrss``)."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_shard(job: ShardJob, spec: RunSpec) -> ShardResult:
    """Make and write one shard, record its sidecar, return its record.

    Reads each frame's images once and makes its samples in order. An unreadable frame (or one
    whose size does not match its calibration) raises :class:`ImageError` naming the file, and
    the temporary shard is removed; with ``spec.skip_bad`` the frame is skipped and listed in
    the result instead.
    """
    cv2.setNumThreads(1)
    _reset_peak_rss()  # so that peak_rss_mb is this task's, not the worker's earlier work
    t0 = time.perf_counter()
    out = Path(spec.out)
    skipped: list[str] = []
    d_thr = np.asarray(spec.d_thr, dtype=np.float64)
    rectification = RectificationSpec(spec.output_size, spec.alpha, spec.method)

    def make(left: np.ndarray, right: np.ndarray, frame: Any, k: int, cache: dict) -> Sample:
        d = disturbance_for(spec.seed, k, spec.d_thr, spec.range_factor)
        return make_sample(
            left, right, frame.calibration, d, d_thr, rectification, prefiltered=cache
        )

    writer = ShardWriter(
        out / job.path,
        image_shape=spec.image_shape,
        capacity=job.capacity,
        attrs={**spec.attrs, "split": job.split},
        compression=spec.compression,
        extra_labels=("e_epi", "matches") if spec.with_e_epi else (),
        fsync=False,  # resume re-verifies each kept shard's sha256 instead (see ShardWriter)
    )
    with writer:
        for group in job.groups:
            frame, (k0, *rest) = group.frame, group.sample_indices
            try:
                left, right = frame.load()
                cache: dict = {}  # this frame's prefiltered raw images, shared by its samples
                first = make(left, right, frame, k0, cache)  # checks the image sizes
            except ImageError:
                if not spec.skip_bad:
                    raise
                skipped.append(str(frame.frame_id))
                continue
            _append(writer, frame, k0, first, spec.with_e_epi)
            del first
            for k in rest:
                _append(writer, frame, k, make(left, right, frame, k, cache), spec.with_e_epi)
    result = ShardResult(
        path=job.path,
        split=job.split,
        start=job.start,
        stop=job.stop,
        count=writer.count,
        sha256=str(writer.sha256),
        fingerprint=job.fingerprint,
        skipped_frames=tuple(skipped),
        seconds=time.perf_counter() - t0,
        peak_rss_mb=_peak_rss_mb(),
    )
    record = json.dumps(result.entry(), sort_keys=True, indent=1)
    write_text(out / PARTIAL_DIR / job.record_name, record + "\n")
    return result


def _append(writer: ShardWriter, frame: Any, k: int, s: Sample, with_e_epi: bool) -> None:
    extra: dict[str, Any] = {}
    if with_e_epi:
        e = epipolar_error(s.left, s.right)
        extra = {"e_epi": e.e_epi, "matches": e.matches}
    label = s.label
    writer.append(
        left=s.left,
        right=s.right,
        wode=label.wode,
        delta=label.delta,
        disturbance=s.disturbance,
        weights=label.weights,
        crop=s.crop,
        frame=str(frame.frame_id),
        sample_index=k,
        **extra,
    )


# -- the run --------------------------------------------------------------------------------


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

    @property
    def samples_per_s(self) -> float:
        return self.generated_samples / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        t = self.totals
        lines = [
            f"dataset {self.out}: {t.get('all', 0)} samples "
            f"(train {t.get('train', 0)}, test {t.get('test', 0)}, seen {t.get('seen', 0)}), "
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
        return "\n".join(lines)


@dataclass(frozen=True)
class _Output:
    """The output folder's state before a run."""

    out: Path
    records: dict[str, ShardResult] = field(default_factory=dict)


def _calq_entries(out: Path) -> list[Path]:
    return [out / n for n in (*SPLITS, PARTIAL_DIR, MANIFEST_NAME) if (out / n).exists()]


def _existing_hash(out: Path) -> str | None:
    if (out / MANIFEST_NAME).is_file():
        try:
            return str(read_manifest(out)["config_hash"])
        except ShardError:
            return "unreadable manifest"
    rec = out / PARTIAL_DIR / _CONFIG_RECORD
    if rec.is_file():
        try:
            return str(json.loads(rec.read_text())["config_hash"])
        except (OSError, ValueError, KeyError, TypeError):
            return "unreadable record"
    return None


def _remove_dataset(out: Path) -> None:
    for p in _calq_entries(out):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def prepare_output(out: Path, config: PipelineConfig, overwrite: bool) -> _Output:
    """Check and claim the output folder; load the records of a resumable earlier run.

    Raises :class:`ShardError` when the folder cannot be written and :class:`ConfigError` when
    it holds another config (unless ``overwrite``, which removes the old dataset first).
    """
    h = config.config_hash()
    if out.exists() and not out.is_dir():
        raise ShardError(f"{out}: output exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ShardError(f"{out}: cannot create the output folder ({exc.strerror})") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise ShardError(f"{out}: output folder is not writable")
    existing = _existing_hash(out)
    if overwrite:
        try:
            _remove_dataset(out)
        except OSError as exc:
            raise ShardError(f"{out}: cannot remove the old dataset ({exc.strerror})") from exc
    elif existing is not None and existing.startswith("unreadable"):
        raise ShardError(f"{out}: holds an {existing} of an earlier run; use --overwrite")
    elif existing is not None and existing != h:
        raise ConfigError(
            f"{out}: holds a dataset of another config (hash {existing[:12]}, this run "
            f"{h[:12]}); use --overwrite or another --out"
        )
    elif existing is None and any(out.iterdir()):
        raise ConfigError(f"{out}: folder is not empty and holds no calq dataset; use --overwrite")
    partial = out / PARTIAL_DIR
    try:
        partial.mkdir(exist_ok=True)
        record = {"config": config.to_dict(), "config_hash": h}
        write_text(partial / _CONFIG_RECORD, json.dumps(record, sort_keys=True) + "\n")
    except (OSError, ShardError) as exc:
        raise ShardError(f"{out}: output folder is not writable ({exc})") from exc
    state = _Output(out)
    if (out / MANIFEST_NAME).is_file():
        for e in read_manifest(out)["shards"]:
            state.records[e["path"]] = ShardResult.from_entry(e)
    for rec in sorted(partial.glob("*.json")):
        if rec.name == _CONFIG_RECORD:
            continue
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            r = ShardResult.from_entry(json.loads(rec.read_text()))
            state.records[r.path] = r
    _remove_temporaries(out)  # leftovers of a killed run
    return state


def _remove_temporaries(out: Path) -> None:
    for folder in (*SPLITS, PARTIAL_DIR):
        if (out / folder).is_dir():
            for tmp in (out / folder).glob("*.tmp-*"):
                with contextlib.suppress(OSError):
                    tmp.unlink()


def _keep(job: ShardJob, out: Path, records: dict[str, ShardResult]) -> ShardResult | None:
    r = records.get(job.path)
    path = out / job.path
    if r is None or r.fingerprint != job.fingerprint or (r.start, r.stop) != (job.start, job.stop):
        return None
    if not path.is_file() or sha256_file(path) != r.sha256:
        return None
    return r


def _probe_channels(frames: Sequence[Any], skip_bad: bool) -> int:
    for f in frames:
        try:
            img = read_image(f.left_path)
        except ImageError:
            if skip_bad:
                continue
            raise
        return 1 if img.ndim == 2 or img.shape[2] == 1 else 3
    raise SourceError("no readable frame in the source (every frame was skipped as bad)")


@dataclass(frozen=True)
class SourceFrames:
    """The frames of a source and what it could not pair."""

    frames: tuple[Any, ...]
    unmatched: int = 0
    report: tuple[str, ...] = ()


def open_frames(
    config: PipelineConfig, *, workers: int = 1, skip_bad: bool = False, progress: bool = False
) -> SourceFrames:
    """The source's frames (paths only), limited to ``max_frames``.

    Images the source could not pair (a missing left or right image) are an error naming them,
    or with ``skip_bad`` left out and counted. A ``source.calibration`` of a KITTI or EuRoC
    source replaces the calibration found next to the images. ``workers`` renders the synthetic
    sequence in parallel when it must be made first.
    """
    src = config.source
    options = src.options()
    bar: list[Any] = []
    if src.kind == "synthetic":
        options["workers"] = workers

        def rendered(n: int) -> None:  # called only when the sequence must be rendered
            if not bar:
                bar.append(tqdm(total=src.frames, unit="pair", desc="rendering", file=sys.stderr))
            bar[0].update(n)

        if progress:
            options["progress"] = rendered
    try:
        source = open_source(src.kind, src.root, **options)
    finally:
        for b in bar:
            b.close()
    frames = list(source.frames())
    report = getattr(source, "report", None)
    unmatched = int(getattr(report, "unmatched", 0) or 0)
    lines = tuple(report.lines()) if report is not None else ()
    if unmatched and not skip_bad:
        detail = "; ".join(line.strip() for line in lines[1:] if "only in" in line)
        raise SourceError(
            f"{src.root}: {unmatched} image(s) without a stereo partner ({detail}); "
            "add the missing images or pass --skip-bad to leave them out"
        )
    if src.calibration is not None and src.kind in ("kitti", "euroc"):
        from calq_datagen.formats import load_calibration

        calib = load_calibration(src.calibration)
        frames = [dataclasses.replace(f, calibration=calib) for f in frames]
    if config.max_frames is not None:
        frames = frames[: config.max_frames]
    if not frames:
        raise SourceError(f"{src.root}: the source has no frames")
    return SourceFrames(tuple(frames), unmatched, lines)


def split_frames_for(config: PipelineConfig, frames: Sequence[Any]) -> dict[str, list[Any]]:
    """``{"train", "test", "seen"}`` frame lists: the configured split; seen = train frames."""
    sp = config.split
    if sp.test_sequences is not None:
        parts = split_by_sequence(list(frames), list(sp.test_sequences))
    else:
        parts = split_frames(list(frames), ratio=sp.ratio, seed=sp.seed)
    train, test = list(parts["train"]), list(parts["test"])
    return {"train": train, "test": test, "seen": train}


def _execute(
    pending: Sequence[ShardJob],
    spec: RunSpec,
    workers: int,
    backend: str,
    scheduler: str | None,
) -> Iterator[ShardResult]:
    if not pending:
        return
    if backend == "dask":
        yield from _execute_dask(pending, spec, workers, scheduler)
        return
    if workers == 1:
        threads = cv2.getNumThreads()
        try:
            for job in pending:
                yield run_shard(job, spec)
        finally:
            cv2.setNumThreads(threads)
        return
    from joblib import Parallel, delayed

    parallel = Parallel(n_jobs=workers, backend="loky", return_as="generator_unordered")
    yield from parallel(delayed(run_shard)(job, spec) for job in pending)


def _execute_dask(
    pending: Sequence[ShardJob], spec: RunSpec, workers: int, scheduler: str | None
) -> Iterator[ShardResult]:
    try:
        import logging

        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ConfigError(
            "--backend dask needs the dask and distributed packages (pip install calq[dask])"
        ) from exc
    with contextlib.ExitStack() as stack:
        if scheduler:
            try:
                client = stack.enter_context(Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})"
                ) from exc
        else:
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                )
            )
            client = stack.enter_context(Client(cluster))
        futures = [client.submit(run_shard, job, spec, pure=False) for job in pending]
        for fut in as_completed(futures):
            yield fut.result()


def generate(
    config: PipelineConfig,
    out: str | Path,
    *,
    workers: int = 1,
    backend: str = "loky",
    scheduler: str | None = None,
    overwrite: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    frames: Sequence[Any] | None = None,
) -> GenerateResult:
    """Generate (or resume) the dataset of ``config`` in ``out``.

    Args:
        config: the resolved pipeline.
        out: the dataset folder.
        workers: parallel worker processes (1: in this process).
        backend: ``"loky"`` (joblib processes) or ``"dask"`` (``scheduler`` address, or a local
            cluster of ``workers`` processes).
        overwrite: replace a dataset of another config (or of this one) in ``out``.
        skip_bad: skip (and count) frames whose images cannot be read instead of stopping.
        progress: show a tqdm bar (samples/s, ETA) on stderr.
        frames: the frames to use instead of opening ``config.source`` (tests, tools).

    Returns:
        The run's :class:`GenerateResult`; the dataset's manifest is in ``out/manifest.json``.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if int(workers) < 1:
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    workers = int(workers)
    t0 = time.perf_counter()
    out = Path(out)
    h = config.config_hash()
    if frames is None:
        found = open_frames(config, workers=workers, skip_bad=skip_bad, progress=progress)
        frames, unmatched = list(found.frames), found.unmatched
    else:
        frames, unmatched = list(frames), 0
    if not frames:
        raise SourceError("no frames to generate from")
    calib = single_calibration(frames)
    by_split = split_frames_for(config, frames)
    per_frame = {
        "train": config.samples_per_frame,
        "test": config.samples_per_frame,
        "seen": config.seen_samples_per_frame,
    }
    plan = plan_jobs(by_split, per_frame, config.samples_per_shard, h)
    channels = _probe_channels(frames, skip_bad)
    w, hgt = config.output_size if config.output_size is not None else calib.image_size
    image_shape = (int(hgt), int(w), channels)
    d_thr = tuple(float(v) for v in config.d_thr_vector)
    delta_thr = float(wode_label(calib, np.zeros(6), np.asarray(d_thr)).delta_thr)
    attrs = {
        "calibration": calib.to_json(),
        "d_thr": list(d_thr),
        "delta_thr": delta_thr,
        "range_factor": config.range_factor,
        "seed": config.seed,
        "split": "",
        "output_size": [int(w), int(hgt)],
        "pipeline": config.to_json(),
    }
    state = prepare_output(out, config, overwrite)
    spec = RunSpec(
        out=str(out.resolve()),
        d_thr=d_thr,
        range_factor=config.range_factor,
        seed=config.seed,
        output_size=config.output_size,
        alpha=config.alpha,
        method=config.method,
        with_e_epi=config.with_e_epi,
        compression=config.compression,
        image_shape=image_shape,
        attrs=attrs,
        skip_bad=skip_bad,
    )
    done: dict[str, ShardResult] = {}
    pending: list[ShardJob] = []
    for job in plan.jobs:
        kept = _keep(job, out, state.records)
        if kept is not None:
            done[job.path] = kept
        else:
            pending.append(job)
    kept_shards = len(done)
    todo = sum(j.capacity for j in pending)
    made = 0
    peak = 0.0
    bar = tqdm(
        total=plan.totals["all"],
        initial=plan.totals["all"] - todo,
        unit="sample",
        desc=config.name,
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
    )
    try:
        with bar:
            for r in _execute(pending, spec, workers, backend, scheduler):
                done[r.path] = r
                made += r.count
                peak = max(peak, r.peak_rss_mb)
                bar.update(r.stop - r.start)
    except BaseException:
        _remove_temporaries(out)  # the workers are gone: what they left half-written goes too
        raise
    shards = tuple(done[j.path] for j in plan.jobs)
    totals = {s: sum(r.count for r in shards if r.split == s) for s in SPLITS}
    totals["all"] = sum(totals[s] for s in SPLITS)
    skipped = tuple(sorted({f for r in shards for f in r.skipped_frames}))
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "calq_version": __version__,
        "config": config.to_dict(),
        "config_hash": h,
        "image_shape": list(image_shape),
        "delta_thr": delta_thr,
        "frames": {s: len(plan.frames[s]) for s in SPLITS},
        "shards": [r.entry() for r in shards],
        "totals": totals,
        "skipped_frames": list(skipped),
        "unmatched_images": unmatched,
    }
    write_manifest(out, manifest)
    shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)
    return GenerateResult(
        out=out,
        config_hash=h,
        totals=totals,
        shards=shards,
        generated_shards=len(pending),
        kept_shards=kept_shards,
        generated_samples=made,
        skipped_frames=skipped,
        unmatched_images=unmatched,
        seconds=time.perf_counter() - t0,
        peak_rss_mb=peak,
        image_shape=image_shape,
        workers=workers,
        backend=backend,
    )


def result_dict(result: GenerateResult) -> dict[str, Any]:
    """JSON-able form of a :class:`GenerateResult` (for ``--json`` and benchmarks)."""
    d = asdict(result)
    d["out"] = str(result.out)
    d["samples_per_s"] = result.samples_per_s
    d["shards"] = [r.entry() for r in result.shards]
    return d
