"""Input checks shared by the parameter dataclasses: each raises a
ValueError that names the offending field and value."""

import numpy as np


def require_finite(name, value):
    """Returns `value` as a float array, or raises if any entry is not finite."""
    array = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return array


def require_positive(name, value):
    """Raises unless `value` is a finite scalar > 0 (or all entries are)."""
    array = require_finite(name, value)
    if not np.all(array > 0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return array


def require_nonnegative(name, value):
    array = require_finite(name, value)
    if not np.all(array >= 0):
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return array


def require_shape(name, value, shape):
    array = require_finite(name, value)
    if array.shape != tuple(shape):
        raise ValueError(
            f"{name} must have shape {tuple(shape)}, got {array.shape} "
            f"({value!r})")
    return array
