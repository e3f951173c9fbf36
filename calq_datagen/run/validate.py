"""Validating the values of a pipeline config (:mod:`calq_datagen.run.config`): every error is
one :class:`ConfigError` of the form ``<where>: <key>: expected <what>, got <value>``.

"Validate" is the name for a config's keys and values; stored shards are *verified*
(:mod:`calq_datagen.shards.verify`) and "check" is ``calq-check``'s verdict on a live rig."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from typing import Any

from calq_common.errors import ConfigError

_VAR = re.compile(r"\$\{([^}]*)\}")


class Validator:
    """Validates one config's values (``where`` names it); builds errors of the form
    ``<where>: <key>: expected <what>, got <value>``."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, key: str, expected: str, value: Any) -> ConfigError:
        return ConfigError(f"{self.where}: {key}: expected {expected}, got {value!r}")

    def keys(self, data: Any, known: tuple[str, ...], required: tuple[str, ...], prefix: str):
        name = prefix.rstrip(".") or "pipeline"
        if not isinstance(data, Mapping):
            raise self.fail(name, "a mapping of keys", data)
        for key in data:
            if key not in known:
                raise ConfigError(
                    f"{self.where}: unknown key {prefix}{key!r}; expected one of {', '.join(known)}"
                )
        for key in required:
            if data.get(key) is None:
                raise ConfigError(f"{self.where}: missing required key {prefix}{key}")

    def integer(self, key: str, value: Any, minimum: int | None = None) -> int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        if not ok or (minimum is not None and value < minimum):
            what = "an integer" if minimum is None else f"an integer >= {minimum}"
            raise self.fail(key, what, value)
        return int(value)

    def number(self, key: str, value: Any, *, positive: bool = False, lo=None, hi=None) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        ok = ok and math.isfinite(value)
        ok = ok and (not positive or value > 0)
        ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
        if not ok:
            what = "a positive number" if positive else "a number"
            if lo is not None and hi is not None:
                what = f"a number in [{lo}, {hi}]"
            raise self.fail(key, what, value)
        return float(value)

    def choice(self, key: str, value: Any, choices: tuple[str, ...]) -> str:
        if value not in choices:
            raise self.fail(key, f"one of {', '.join(choices)}", value)
        return str(value)

    def string(self, key: str, value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(key, "a non-empty string", value)
        return value

    def strings(self, key: str, value: Any) -> tuple[str, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not value:
            raise self.fail(key, "a non-empty list of strings", value)
        return tuple(self.string(key, v) for v in value)


def substitute(c: Validator, key: str, value: str, data_root: str | None) -> str:
    def one(match: re.Match[str]) -> str:
        name = match.group(1)
        if name != "DATA_ROOT":
            raise ConfigError(
                f"{c.where}: {key}: unknown variable ${{{name}}}; only ${{DATA_ROOT}}"
            )
        root = data_root if data_root is not None else os.environ.get("DATA_ROOT")
        if not root:
            raise ConfigError(
                f"{c.where}: {key} uses ${{DATA_ROOT}} but no data root was given "
                "(pass --data-root DIR, or DATA_ROOT=DIR to make)"
            )
        return str(root).rstrip("/") or "/"

    return _VAR.sub(one, value)


def d_thr_value(c: Validator, value: Any) -> float | tuple[float, ...]:
    expected = "a positive number or a list of 6 positive numbers"
    if isinstance(value, list | tuple):
        if len(value) != 6:
            raise c.fail("d_thr", expected, value)
        try:
            return tuple(c.number("d_thr", v, positive=True) for v in value)
        except ConfigError:
            raise c.fail("d_thr", expected, value) from None
    try:
        return c.number("d_thr", value, positive=True)
    except ConfigError:
        raise c.fail("d_thr", expected, value) from None


def size_value(c: Validator, key: str, value: Any) -> tuple[int, int]:
    expected = "[w, h] (or WxH), two positive integers"
    if isinstance(value, str):
        try:
            value = [int(v) for v in value.lower().split("x")]
        except ValueError:
            raise c.fail(key, expected, value) from None
    ok = isinstance(value, list | tuple) and len(value) == 2
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    if not ok:
        raise c.fail(key, expected, value)
    return (int(value[0]), int(value[1]))


def output_size_value(c: Validator, value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        return size_value(c, "output_size", value)
    except ConfigError:
        raise c.fail(
            "output_size", "[w, h] (or WxH), two positive integers, or null", value
        ) from None


def labels_value(c: Validator, value: Any, known: tuple[str, ...]) -> tuple[str, ...]:
    """``known[0]`` (``wode``) first, then any of the other ``known`` labels, each once."""
    expected = f"[{known[0]}] or {known[0]} first, then any of {', '.join(known[1:])} (each once)"
    labels = c.strings("labels", value)
    ok = labels[0] == known[0] and all(k in known for k in labels)
    if not ok or len(set(labels)) != len(labels):
        raise c.fail("labels", expected, list(labels))
    return labels


def disparities_value(c: Validator, value: Any) -> tuple[float, ...]:
    expected = "a non-empty list of positive numbers (pixels)"
    if not isinstance(value, list | tuple) or not value:
        raise c.fail("disparities_px", expected, value)
    try:
        return tuple(c.number("disparities_px", v, positive=True) for v in value)
    except ConfigError:
        raise c.fail("disparities_px", expected, value) from None
