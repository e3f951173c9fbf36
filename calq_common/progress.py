"""The one progress type of calq, and the one place that sets up a progress bar.

Library functions that report progress take ``progress: Progress | None``: a callable that is
called with the number of items just finished (frames, samples, trials, batches). They never
create bars themselves; a command line creates one with :func:`progress_bar` and hands its
callable in, so the library stays free of tqdm and silent under tests.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TextIO

Progress = Callable[[int], None]
"""Called with the number of items just finished."""


def no_progress(n: int) -> None:
    """A :data:`Progress` that reports nothing."""


@contextmanager
def progress_bar(
    *,
    total: int | None,
    desc: str,
    unit: str,
    initial: int = 0,
    enabled: bool = True,
    leave: bool = True,
) -> Iterator[Progress]:
    """A tqdm bar on stderr (rate and ETA) for the duration of the ``with`` block.

    Yields the :data:`Progress` callable that advances it; with ``enabled=False`` (or when
    stderr is not wanted) it yields :func:`no_progress` and draws nothing.
    """
    if not enabled:
        yield no_progress
        return
    from tqdm import tqdm

    with tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        leave=leave,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
    ) as bar:
        yield bar.update


def say(message: str, file: TextIO | None = None) -> None:
    """Print one line on ``file`` (default stderr) without breaking a progress bar that is
    drawn on stderr or stdout."""
    from tqdm import tqdm

    tqdm.write(message, file=file or sys.stderr)
