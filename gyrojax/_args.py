"""Checks of scalar arguments shared by the library's public functions.

Each names the argument and says what it must be: a wrong type is a TypeError, a value out of
range a ValueError, with the same message. `real` and `whole` take Python or numpy numbers
(settings, not data); `check_fs` lets a traced rate (inside jit/vmap) through unchecked.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np


def concrete(x):
    """`x` as a numpy array, or None when it is a tracer (inside jit/vmap)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def real(value, name: str, what: str = "a finite number", ok=None) -> float:
    """`value` as a finite float for which `ok(value)` holds (bools are not numbers here)."""
    try:
        v = None if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        v = None
    message = f"`{name}` must be {what}, got {value!r}"
    if v is None:
        raise TypeError(message)
    if not math.isfinite(v) or (ok is not None and not ok(v)):
        raise ValueError(message)
    return v


def whole(value, name: str, minimum: int, what: str | None = None) -> int:
    """`value` as an int of at least `minimum` (an integral float or a bool is not one)."""
    message = f"`{name}` must be {what or f'an int >= {minimum}'}, got {value!r}"
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(message)
    if value < minimum:
        raise ValueError(message)
    return int(value)


def real_array(value, name: str, what: str = "an array of finite numbers", ok=None):
    """`value` as a float64 JAX array whose values are finite and pass `ok` (elementwise);
    a traced array is not checked."""
    try:
        a = jnp.asarray(value, dtype=jnp.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be {what}, got {value!r}") from None
    v = concrete(a)
    if v is not None and not (np.all(np.isfinite(v)) and (ok is None or np.all(ok(v)))):
        raise ValueError(f"`{name}` must be {what}, got {v}")
    return a


def check_fs(fs, name: str = "fs"):
    """A positive, finite sample rate [Hz] as a float (a traced one is returned as is)."""
    if isinstance(fs, jax.core.Tracer):
        return fs
    return real(fs, name, "a positive, finite sample rate in Hz", lambda v: v > 0)


def first_nonfinite(block: np.ndarray, row_offset: int = 0) -> tuple[int, int] | None:
    """(row, column) of the first NaN/inf in a 2-D block, or None."""
    bad = ~np.isfinite(block)
    if not bad.any():
        return None
    row, col = np.argwhere(bad)[0]
    return int(row) + row_offset, int(col)
