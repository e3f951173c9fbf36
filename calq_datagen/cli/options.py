"""Click parameter types shared by the verbs: sizes, vectors, camera pairs."""

from __future__ import annotations

import click
import numpy as np


class SizeType(click.ParamType):
    """``WxH`` in pixels, e.g. ``696x256``; returns ``(width, height)``."""

    name = "WxH"

    def convert(self, value, param, ctx):  # type: ignore[override]
        if isinstance(value, tuple):
            return value
        try:
            w, h = (int(v) for v in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        if w <= 0 or h <= 0:
            self.fail(f"expected WxH with two positive integers, got {value!r}", param, ctx)
        return (w, h)


class VectorType(click.ParamType):
    """Comma-separated floats of a fixed length (``n``), e.g. a 6-DoF disturbance."""

    def __init__(self, n: int, what: str):
        self.n = n
        self.name = what

    def convert(self, value, param, ctx):  # type: ignore[override]
        if isinstance(value, np.ndarray):
            return value
        try:
            parts = [float(v) for v in str(value).split(",")]
        except ValueError:
            parts = []
        if len(parts) != self.n or not np.all(np.isfinite(parts)):
            self.fail(f"expected {self.n} comma-separated numbers, got {value!r}", param, ctx)
        return np.asarray(parts, dtype=np.float64)


class CameraPairType(click.ParamType):
    """Two KITTI camera numbers, e.g. ``02,03``; returns ``("02", "03")``."""

    name = "NN,NN"

    def convert(self, value, param, ctx):  # type: ignore[override]
        if isinstance(value, tuple):
            return value
        parts = [p.strip() for p in str(value).split(",")]
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            self.fail(f"expected two camera numbers like 02,03, got {value!r}", param, ctx)
        return tuple(p.zfill(2) for p in parts)


SIZE = SizeType()
DISTURBANCE = VectorType(6, "x,y,z,a,b,g")
CAMERAS = CameraPairType()
