"""Argument checks shared by every module. Each raises :class:`~lenscal.errors.InputError` with a
message that names the argument (``what``, e.g. "option `radial`") and what was expected."""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["check_points", "check_flag", "check_int", "check_number", "check_pair", "check_image_size"]


def check_points(q, name="q") -> np.ndarray:
    """``q`` as a float64 (N, 2) array of pixels; NaN rows (missing points) are allowed, inf is not."""
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be an (N, 2) array of pixel coordinates") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"`{name}` must have shape (N, 2), got {a.shape}")
    if np.isinf(a).any():
        raise InputError(f"`{name}` has infinite coordinates")
    return a


def check_flag(v, what: str) -> bool:
    """A true/false option (Python or numpy bool; 0/1 and strings are refused)."""
    if not isinstance(v, (bool, np.bool_)):
        raise InputError(f"{what} must be true or false, got {v!r}")
    return bool(v)


def check_int(v, what: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer option (not a bool, not a float) within [minimum, maximum]."""
    ok = not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, np.integer))
    if ok and ((minimum is not None and v < minimum) or (maximum is not None and v > maximum)):
        ok = False
    if not ok:
        if minimum is not None and maximum is not None:
            raise InputError(f"{what} must be an integer {minimum}..{maximum}, got {v!r}")
        if minimum == 1 and maximum is None:
            raise InputError(f"{what} must be a positive integer, got {v!r}")
        bound = f" >= {minimum}" if minimum is not None else (f" <= {maximum}" if maximum is not None else "")
        raise InputError(f"{what} must be an integer{bound}, got {v!r}")
    return int(v)


def check_number(v, what: str, *, minimum: float | None = None, strictly_positive=False) -> float:
    """A finite real number (not a bool), ``>= minimum`` / ``> 0`` when asked."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(v)):
        raise InputError(f"{what} must be a finite number, got {v!r}")
    f = float(v)
    if strictly_positive and not f > 0:
        raise InputError(f"{what} must be a finite number > 0, got {v!r}")
    if minimum is not None and f < minimum:
        raise InputError(f"{what} must be a finite number >= {minimum:g}, got {v!r}")
    return f


def check_pair(v, name: str) -> np.ndarray:
    """Two finite numbers (a single number is used for both), as a float64 (2,) array."""
    try:
        a = np.array(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be two numbers") from None
    if a.size == 1:
        a = np.repeat(a, 2)
    if a.size != 2 or not np.all(np.isfinite(a)):
        raise InputError(f"`{name}` must be two finite numbers, got {v!r}")
    return a


def check_image_size(s, name="image_size") -> tuple[int, int]:
    """``(width, height)``: two positive integers (integral floats accepted)."""
    try:
        w, h = s
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be [width, height], got {s!r}") from None
    for label, val in (("width", w), ("height", h)):
        if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, np.integer)) and not (
                isinstance(val, (float, np.floating)) and float(val).is_integer()):
            raise InputError(f"`{name}` {label} must be a positive integer, got {val!r}")
        if val < 1:
            raise InputError(f"`{name}` {label} must be a positive integer, got {val!r}")
    return int(w), int(h)
