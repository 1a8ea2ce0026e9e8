"""Checks of arguments at the entry of public functions.

Each raises a :class:`ValueError` that names the argument and says what was wrong.
"""

from __future__ import annotations

import numpy as np


def as_points(name: str, a, dim: int = 2, min_count: int = 0) -> np.ndarray:
    """``a`` as a finite float64 array of shape ``(N, dim)`` with ``N >= min_count``."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array of shape (N, {dim}), got {type(a).__name__}") from exc
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (N, {dim}), got {arr.shape}")
    if arr.shape[0] < min_count:
        raise ValueError(f"{name}: at least {min_count} points are needed, got {arr.shape[0]}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} row(s) have NaN or infinite values (first at index {int(np.flatnonzero(bad)[0])})")
    return arr


def same_length(names: tuple[str, ...], *arrays: np.ndarray) -> None:
    """All arrays have the same first dimension."""
    lengths = [len(a) for a in arrays]
    if len(set(lengths)) > 1:
        desc = ", ".join(f"{n} has {k}" for n, k in zip(names, lengths))
        raise ValueError(f"mismatched lengths: {desc}")


def as_matrix(name: str, a, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` as a finite float64 array of exactly ``shape``."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: has NaN or infinite values")
    return arr


def positive(name: str, value: float) -> float:
    """A finite number > 0."""
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


def in_range(name: str, value: float, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> float:
    """A finite number in [lo, hi] (or open at either end)."""
    v = float(value)
    ok = np.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ValueError(f"{name}: must be in {lb}{lo}, {hi}{rb}, got {value!r}")
    return v


def at_least(name: str, value, minimum: float) -> float:
    """A finite number >= ``minimum`` (ints stay ints)."""
    try:
        ok = np.isfinite(value) and value >= minimum
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"{name}: must be >= {minimum}, got {value!r}")
    return value


def check_fields_at_least(obj, minimum: float, *names: str) -> None:
    """:func:`at_least` for several fields of an options object."""
    for name in names:
        at_least(name, getattr(obj, name), minimum)
