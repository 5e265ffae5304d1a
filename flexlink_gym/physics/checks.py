"""The validators of every public argument: one real-number check, one range check, one integer check.

Each raises ValueError naming the field, the value and the allowed range, e.g.
"max_torque=-1 is invalid: expected a finite number in (0, inf) [N·m]".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _interval(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    return f"{'(' if low_open or low is None else '['}{lo}, {hi}{')' if high_open or high is None else ']'}"


def _inside(v: float, low, high, low_open: bool, high_open: bool) -> bool:
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    return ok


def is_number(value: Any) -> bool:
    """A real number (Python or numpy), not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_real(name: str, value: Any, low: float | None = None, high: float | None = None, low_open: bool = False,
               high_open: bool = False, unit: str = "", optional: bool = False) -> float | None:
    """value as a float if it is a finite number in the interval; ValueError otherwise."""
    if value is None and optional:
        return None
    if not (is_number(value) and _inside(float(value), low, high, low_open, high_open)):
        allowed = f"a finite number in {_interval(low, high, low_open, high_open)}" + (f" [{unit}]" if unit else "")
        raise ValueError(f"{name}={value!r} is invalid: expected {'None or ' if optional else ''}{allowed}")
    return float(value)


def check_range(name: str, value: Any, low: float | None = None, high: float | None = None, low_open: bool = False,
                high_open: bool = False, optional: bool = False) -> tuple[float, float] | None:
    """value as (lo, hi) floats with lo <= hi, both in the interval; ValueError otherwise."""
    if value is None and optional:
        return None
    expected = (f"expected {'None or ' if optional else ''}(low, high) with low <= high in "
                f"{_interval(low, high, low_open, high_open)}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is invalid: {expected}") from None
    if not (lo <= hi and _inside(lo, low, high, low_open, high_open) and _inside(hi, low, high, low_open, high_open)):
        raise ValueError(f"{name}={value!r} is invalid: {expected}")
    return lo, hi


def check_integer(name: str, value: Any, low: int = 1, high: int | None = None, optional: bool = False) -> int | None:
    """value as an int if it is an integer (not a bool) in low..high; ValueError otherwise."""
    if value is None and optional:
        return None
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not (ok and value >= low and (high is None or value <= high)):
        allowed = f"an integer >= {low}" if high is None else f"an integer in {low}..{high}"
        raise ValueError(f"{name}={value!r} is invalid: expected {'None or ' if optional else ''}{allowed}")
    return int(value)


def check_writable_dir(name: str, path: Any) -> None:
    """ValueError naming `name` unless `path` is a writable directory or can be created as one (a
    temporary file is written and removed: permission bits alone mislead on /proc, read-only mounts
    and as root). Call it before any computation whose results go there."""
    import tempfile
    from pathlib import Path

    target = Path(path)
    if target.exists() and not target.is_dir():
        raise ValueError(f"{name}={str(path)!r} is invalid: it exists and is not a directory")
    existing = target
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{name}={str(path)!r} is invalid: {str(existing)!r} is a file, not a directory")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise ValueError(f"{name}={str(path)!r} is invalid: cannot write in {str(existing)!r} ({exc.strerror})") from None
