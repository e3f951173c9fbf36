"""A loader whose worker processes fill a recycled pool of shared-memory batch buffers (issue 27,
section 4): the ``buffers: recycled`` side of :func:`calq_train.loader.make_loader`.

torch's ``DataLoader`` hands every worker batch over in a fresh shared-memory segment whose
pages are allocated, zeroed and freed again per batch (BENCHMARKS section 2: about 0.27 ms per
1.1 MB sample, a third of the reading rate). Here the main process allocates ``slots`` shared
buffers once (one slot: both images of a batch, ``(2, B, h, w, C)`` uint8); a worker reads
each sample of its batch straight into a free slot (:meth:`ShardDataset.read_into`, one
``preadv`` per image of an uncompressed shard) and sends back only the slot's number with the
small ``target`` and ``position`` arrays.

Batches, their content and their order are those of torch's loader for the same batch sampler
(the same :class:`~calq_train.loader.EpochShuffleSampler` and seed); only where the images
live differs.

The release contract: a batch's ``left`` and ``right`` are views of a slot. The loader takes a
slot back only when nothing in the main process still refers to its memory (the storage's use
count: the batch's tensors, a view or a numpy array of them). It looks at the slots it handed
out each time a batch is requested, so a plain ``for batch in loader`` recycles a slot two
batches later. A consumer that keeps batches (``list(loader)``) keeps correct batches: when no
slot is free while such a slot is held, that slot's memory is left to the consumer and a fresh
one takes its place in the pool (torch's cost, for that batch alone). ``target`` and
``position`` are the consumer's own tensors.

Workers are persistent (started at the first iteration, as torch's ``persistent_workers``),
ignore SIGINT (a Ctrl-C reaches the main process, which stops them) and leave when the main
process goes. A worker's exception is raised in the main process, with its type and message,
for the batch it was reading, its traceback as the cause; a worker that dies is named in a
RuntimeError. Either, or any exception (Ctrl-C included) while waiting for a batch, closes the
loader (workers joined, buffers freed); the next iteration starts it again. :meth:`close`,
garbage collection and interpreter exit close it too. The shared buffers are torch's
(``file_descriptor`` strategy: unlinked at creation, freed with the last mapping), so no name
is left in ``/dev/shm`` even when a process is killed.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection as mpc
import os
import random
import signal
import traceback
import weakref
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.multiprocessing  # registers the shared-tensor pickling
from torch.utils.data import BatchSampler, DataLoader

from calq_train.data import batch_index, collate_batch

_WAIT_S = 5.0  # how often a waiting process checks that the other side is still there
_JOIN_S = 10.0  # how long close() waits for a worker before terminating it

Batch = dict[str, torch.Tensor]


class WorkerTracebackError(Exception):
    """The traceback of an exception raised in a loader worker (the cause of the one raised in
    the main process)."""


@dataclass(frozen=True)
class _WorkerError:
    worker: int
    kind: type[BaseException]
    message: str
    trace: str

    def exception(self) -> BaseException:
        """The worker's exception as the main process raises it: same type and message where
        the type takes one argument, else a RuntimeError naming it."""
        try:
            exc = self.kind(self.message)
            if str(exc) != self.message:
                raise TypeError
        except Exception:
            exc = RuntimeError(f"{self.kind.__name__} in loader worker: {self.message}")
        exc.__cause__ = WorkerTracebackError(f"loader worker {self.worker}:\n{self.trace}")
        return exc


def _use_count(t: torch.Tensor) -> int:
    """References to ``t``'s storage (tensors, views and arrays over it); -1 where torch
    does not say."""
    count = getattr(torch._C, "_storage_Use_Count", None)
    return -1 if count is None else int(count(t.untyped_storage()._cdata))


def _shared_uint8(shape: tuple[int, ...], touch: bool) -> torch.Tensor:
    """An uninitialised uint8 tensor in shared memory (zeroed once with ``touch``, so that its
    pages exist before the workers write them)."""
    n = int(np.prod(shape))
    storage = torch.UntypedStorage._new_shared(n)
    t = torch.empty(0, dtype=torch.uint8).set_(storage).view(shape)
    return t.zero_() if touch else t


def fill_batch(
    dataset: Any, items: Sequence[int], left: np.ndarray, right: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Read the batch ``items`` of ``dataset`` into ``left`` and ``right`` ((B, h, w, C) uint8,
    B at least the batch's size); its (target (b, L) float32, position (b,) int64), the batch
    :meth:`ShardDataset.__getitems__` gives. A dataset with ``read_batch_into``
    (:class:`~calq_train.data.ShardDataset`, :class:`~calq_train.datasets.UnionDataset`) reads
    in place; any other batch-aware one has its ``__getitems__`` copied in."""
    idx = batch_index(items, len(dataset))
    read_batch_into = getattr(dataset, "read_batch_into", None)
    if read_batch_into is not None:
        return read_batch_into(idx, left, right)
    batch = dataset.__getitems__(list(items))  # any other batch-aware dataset: one copy
    b = len(idx)
    left[:b], right[:b] = batch["left"].numpy(), batch["right"].numpy()
    return batch["target"].numpy(), batch["position"].numpy()


def _worker_loop(
    dataset: Any, conn: mpc.Connection, worker: int, slots: list[torch.Tensor], seed: int
) -> None:
    """A worker: fill the slot of each task ``(key, slot, items, fresh)`` (``fresh``: the
    slot's new buffer, or None), answer ``(key, slot, (target, position) or _WorkerError)``;
    leave on None, on a closed pipe or when the main process is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    torch.manual_seed(seed + worker)
    random.seed(seed + worker)
    parent = os.getppid()
    arrays = [s.numpy() for s in slots]
    try:
        while True:
            if not conn.poll(_WAIT_S):
                if os.getppid() != parent:
                    return
                continue
            task = conn.recv()
            if task is None:
                return
            key, slot, items, fresh = task
            if fresh is not None:
                slots[slot], arrays[slot] = fresh, fresh.numpy()
            try:
                answer: Any = fill_batch(dataset, items, arrays[slot][0], arrays[slot][1])
            except Exception as exc:
                trace = traceback.format_exc()
                answer = _WorkerError(worker, type(exc), str(exc), trace)
            conn.send((key, slot, answer))
    except (EOFError, OSError):
        return
    finally:
        close = getattr(dataset, "close", None)
        if close is not None:
            close()


def _shutdown(processes: list[Any], conns: list[mpc.Connection]) -> None:
    """Tell every worker to leave, wait for it (terminate it after ``_JOIN_S``), close the
    pipes. Idempotent; also run by the loader's finaliser."""
    for conn in conns:
        with contextlib.suppress(OSError, ValueError):
            conn.send(None)
    for p in processes:
        p.join(_JOIN_S)
        if p.is_alive():
            p.terminate()
            p.join()
    for conn in conns:
        conn.close()
    processes.clear()
    conns.clear()


class _Pool:
    """The started side of a :class:`RingLoader`: its worker processes and pipes, its slots,
    and where each slot is (free, being filled, filled, or handed to the consumer)."""

    def __init__(self, dataset: Any, workers: int, n_slots: int, shape: tuple[int, ...], seed: int):
        self.slots = [_shared_uint8((2, *shape), touch=True) for _ in range(n_slots)]
        self.base = [_use_count(s) for s in self.slots]
        self.free: deque[int] = deque(range(n_slots))
        self.handed: deque[int] = deque()  # yielded, perhaps still referred to
        self.in_flight: dict[int, int] = {}  # task key -> slot
        self.ready: dict[int, tuple[int, Any]] = {}  # task key -> (slot, answer)
        self.stale: list[set[int]] = [set() for _ in range(workers)]  # slots renewed since
        self.sent = 0  # task keys handed out so far
        self.processes: list[Any] = []
        self.conns: list[mpc.Connection] = []
        ctx = multiprocessing.get_context()
        try:
            for w in range(workers):
                mine, theirs = ctx.Pipe()
                args = (dataset, theirs, w, self.slots, seed)
                p = ctx.Process(target=_worker_loop, args=args, name=f"calq-loader-{w}")
                p.daemon = True
                p.start()
                theirs.close()
                self.processes.append(p)
                self.conns.append(mine)
        except BaseException:
            _shutdown(self.processes, self.conns)
            raise

    def submit(self, items: Sequence[int]) -> None:
        """Send the batch ``items`` to the next worker (round robin) with a free slot."""
        if not self.free:  # every slot is filling or held: take over the oldest held one
            self.renew(self.handed.popleft())
        slot = self.free.popleft()
        w = self.sent % len(self.conns)
        fresh = None
        if slot in self.stale[w]:
            self.stale[w].discard(slot)
            fresh = self.slots[slot]
        self.conns[w].send((self.sent, slot, list(items), fresh))
        self.in_flight[self.sent] = slot
        self.sent += 1

    def renew(self, slot: int) -> None:
        """Leave ``slot``'s buffer to whoever still refers to it; a fresh one takes its place
        (sent to each worker with its next task for that slot)."""
        self.slots[slot] = _shared_uint8(tuple(self.slots[slot].shape), touch=False)
        self.base[slot] = _use_count(self.slots[slot])
        for stale in self.stale:
            stale.add(slot)
        self.free.append(slot)

    def reclaim(self) -> None:
        """Handed-out slots that nothing in this process refers to any more become free (all
        but the last handed out where torch gives no use count)."""
        keep: deque[int] = deque()
        for k, slot in enumerate(self.handed):
            count = _use_count(self.slots[slot])
            unused = k < len(self.handed) - 1 if count < 0 else count <= self.base[slot]
            (self.free if unused else keep).append(slot)
        self.handed = keep

    def collect(self) -> None:
        """Wait for at least one answer and file every answer that came (``ready``); a
        RuntimeError naming the worker when one died."""
        while True:
            got = mpc.wait([*self.conns, *(p.sentinel for p in self.processes)], _WAIT_S)
            answered = False
            for conn in self.conns:
                if conn not in got:
                    continue
                while conn.poll():
                    try:
                        key, slot, answer = conn.recv()
                    except (EOFError, OSError):  # its worker is gone: named below
                        break
                    del self.in_flight[key]
                    self.ready[key] = (slot, answer)
                    answered = True
            if answered:
                return
            for w, p in enumerate(self.processes):
                if not p.is_alive():
                    raise RuntimeError(
                        f"loader worker {w} (pid {p.pid}) exited unexpectedly "
                        f"(exit code {p.exitcode})"
                    )

    def drain(self) -> None:
        """Wait for every task in flight; the slots of unconsumed batches become free."""
        while self.in_flight:
            self.collect()
        self.free.extend(slot for slot, _ in self.ready.values())
        self.ready.clear()


class RingLoader(DataLoader):
    """A ``DataLoader`` (same batch sampler, same batches, same order) whose ``workers``
    processes fill ``workers * prefetch_factor + 2`` recycled shared batch buffers (the module's
    docstring: the release contract, errors, shutdown).

    ``dataset`` is batch-aware with an ``image_shape`` (h, w, C) (a
    :class:`~calq_train.data.ShardDataset` or :class:`~calq_train.datasets.UnionDataset`:
    read in place; another: its ``__getitems__`` copied into the slot); ``batch_size`` is the
    sampler's.
    """

    def __init__(
        self,
        dataset: Any,
        batch_sampler: BatchSampler,
        batch_size: int,
        workers: int,
        prefetch_factor: int = 2,
        seed: int = 0,
    ):
        if workers < 1:
            raise ValueError(f"a RingLoader needs at least one worker, got {workers}")
        super().__init__(
            dataset,
            batch_sampler=batch_sampler,
            num_workers=workers,
            collate_fn=collate_batch,  # type: ignore[arg-type]  # batches, not lists of items
            persistent_workers=True,
            prefetch_factor=prefetch_factor,
            generator=torch.Generator().manual_seed(seed),
        )
        self.depth = workers * prefetch_factor
        self.shape = (int(batch_size), *(int(v) for v in dataset.image_shape))
        self._pool: _Pool | None = None
        self._finalizer: weakref.finalize | None = None
        self._generation = 0

    def __iter__(self) -> _Epoch:  # type: ignore[override]
        if self._pool is None:
            seed = int(torch.empty((), dtype=torch.int64).random_(generator=self.generator))
            self._pool = _Pool(self.dataset, self.num_workers, self.depth + 2, self.shape, seed)
            pool = self._pool
            self._finalizer = weakref.finalize(self, _shutdown, pool.processes, pool.conns)
        self._generation += 1
        try:
            self._pool.drain()  # an epoch left unfinished
        except BaseException:
            self.close()
            raise
        return _Epoch(self, self._pool, self._generation)

    def close(self) -> None:
        """Stop the workers and free the buffers the pool holds (batches still referred to
        keep theirs); the next iteration starts afresh."""
        if self._finalizer is not None:
            self._finalizer()
        self._pool, self._finalizer = None, None

    @property
    def worker_pids(self) -> list[int]:
        """The running workers' process ids (none before the first iteration)."""
        return [] if self._pool is None else [int(p.pid) for p in self._pool.processes]


class _Epoch(Iterator[Batch]):
    """One pass over a :class:`RingLoader`'s batch sampler."""

    def __init__(self, loader: RingLoader, pool: _Pool, generation: int):
        self._loader, self._pool, self._generation = loader, pool, generation
        self._batches: Iterator[Sequence[int]] = iter(loader.batch_sampler)  # type: ignore[arg-type]
        self._next = pool.sent  # the key of the next batch to yield
        self._sampled = False  # every batch of the sampler sent
        self._finished = False
        self._fill()

    def __len__(self) -> int:
        return len(self._loader)

    def __next__(self) -> Batch:
        if self._finished:
            raise StopIteration
        if self._loader._pool is not self._pool or self._loader._generation != self._generation:
            raise RuntimeError("this loader iterator was closed or replaced by a newer one")
        try:
            return self._step()
        except StopIteration:
            self._finished = True
            raise
        except BaseException:
            self._finished = True
            self._loader.close()
            raise

    def _fill(self) -> None:
        pool = self._pool
        while not self._sampled and len(pool.in_flight) + len(pool.ready) < self._loader.depth:
            items = next(self._batches, None)
            if items is None:
                self._sampled = True
            else:
                pool.submit(items)

    def _step(self) -> Batch:
        pool = self._pool
        pool.reclaim()
        self._fill()
        if self._sampled and self._next == pool.sent:
            raise StopIteration
        while self._next not in pool.ready:
            pool.collect()
        slot, answer = pool.ready.pop(self._next)
        self._next += 1
        if isinstance(answer, _WorkerError):
            pool.free.append(slot)
            raise answer.exception()
        pool.handed.append(slot)
        self._fill()
        target, position = answer
        images, b = pool.slots[slot], len(position)
        return {
            "left": images[0, :b],
            "right": images[1, :b],
            "target": torch.from_numpy(target),
            "position": torch.from_numpy(position),
        }
