"""Boundary checks on concrete inputs, run before any jit trace.

Inside a trace (a user's ``jit`` or ``vmap``) values are unknown, so only shapes are
checked there; concrete arrays are also checked for NaN/inf.
"""

import jax
import numpy as np


def is_traced(value) -> bool:
    """Whether ``value`` is a tracer (inside a user's ``jit``/``vmap``)."""
    return isinstance(value, jax.core.Tracer)


def array(name: str, value, ndim: int | None = None, min_ndim: int | None = None):
    """``value`` as an array (left as is when traced), checked for rank and finiteness.

    Raises:
        ValueError: naming ``name``, for a wrong rank, a non-numeric or non-finite value.
    """
    if not is_traced(value):
        try:
            value = np.asarray(value)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be an array of numbers: {error}") from None
        if not np.issubdtype(value.dtype, np.number) and value.dtype != bool:
            raise ValueError(f"{name} must be numeric, got dtype {value.dtype}")
    if ndim is not None and value.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(value.shape)}")
    if min_ndim is not None and value.ndim < min_ndim:
        raise ValueError(
            f"{name} must be at least {min_ndim}-D, got shape {tuple(value.shape)}"
        )
    if not is_traced(value) and not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or inf")
    return value


def weight(name: str, value, size: int):
    """A ``(size, size)`` weight matrix; a scalar means ``value * I``."""
    value = array(name, value)
    if value.ndim == 0:
        value = value * np.eye(size, dtype=np.float32)
    if value.shape[-2:] != (size, size):
        raise ValueError(
            f"{name} must be ({size}, {size}), got shape {tuple(value.shape)}"
        )
    return value


def trailing_shape(name: str, value, shape: tuple[int, ...]):
    """Check that the last ``len(shape)`` axes of ``value`` are ``shape``."""
    if tuple(value.shape[-len(shape) :]) != tuple(shape):
        raise ValueError(
            f"{name} must have trailing shape {tuple(shape)}, got {tuple(value.shape)}"
        )
