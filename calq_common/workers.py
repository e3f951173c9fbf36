"""What every worker process of calq runs first: it leaves Ctrl-C to the main process and ends
once the main process is gone.

A Ctrl-C in a terminal sends SIGINT to the whole foreground process group: to the main process
and to each of its pool workers (joblib ``loky``, a local Dask cluster). The main process stops
the run (exit 130, nothing half-written under a final name); a worker that took the signal too
would only print a ``KeyboardInterrupt`` traceback of its own, so workers ignore it and are
ended by their pool. :func:`exit_with_parent` covers the main process dying without a word
(SIGKILL): pool workers are reparented and no one would stop them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

WATCH_PERIOD_S = 1.0


def exit_with_parent(parent: int) -> None:
    """A daemon thread ends this process once ``parent`` is gone (its parent changes: SIGKILL
    of the main process leaves no one to stop the pool's workers). Nothing when ``parent`` is
    not this process's parent."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCH_PERIOD_S)
        os._exit(1)

    if os.getppid() == parent:
        threading.Thread(target=watch, name="calq-exit-with-parent", daemon=True).start()


def ignore_interrupts() -> None:
    """Ignore SIGINT in this process (a worker: its main process handles Ctrl-C). Nothing when
    called off the main thread, where signal handlers cannot be set."""
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def init_worker(parent: int) -> None:
    """The initialiser of a pool worker whose main process is ``parent``: both of the above."""
    ignore_interrupts()
    exit_with_parent(parent)
