"""A child process that a Ctrl-C reaches, for the tests that send one (``killpg`` SIGINT).

A process started in the background of a non-interactive shell (``cmd &``, ``nohup``) has
SIGINT ignored, and a child inherits an ignored signal across ``exec``: its Python then never
installs the KeyboardInterrupt handler, and a test's SIGINT is lost (the run finishes, or loops
on until killed). :func:`interruptible` starts the child with SIGINT at its default, as a
terminal's foreground job has it, in its own session; on leaving, a child still running is
killed with its whole process group, so that a failed test leaves no process behind."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def interruptible(cmd: list[str], **kwargs: Any) -> Iterator[subprocess.Popen]:
    """``subprocess.Popen(cmd, start_new_session=True, **kwargs)`` with SIGINT not ignored in
    the child (a Python handler in this process for the moment of the start: a handled signal
    is reset to its default across ``exec``, an ignored one is not)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        p = subprocess.Popen(cmd, start_new_session=True, **kwargs)
    finally:
        signal.signal(signal.SIGINT, old)
    try:
        yield p
    finally:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
