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


def initial_state_vector(T, name, value, size):
    """The default continuous state of a plant as a `BasicVector_[T]` (the
    model vector Drake copies into every new context): zeros when `value`
    is None, else `value` checked to be `size` finite numbers."""
    from pydrake.systems.framework import BasicVector_
    x0 = np.zeros(size) if value is None else require_shape(
        name, value, (size,))
    vector = BasicVector_[T](size)
    for i, x in enumerate(x0):
        vector.SetAtIndex(i, T(float(x)))
    return vector
