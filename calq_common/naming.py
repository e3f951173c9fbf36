"""The order of names that people expect: ``img_2`` before ``img_10``."""

from __future__ import annotations

import re


def natural_key(text: str) -> tuple[int | str, ...]:
    """Sort key that orders ``img_2`` before ``img_10``."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text))
