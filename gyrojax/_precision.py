"""Where gyrojax gets float64.

Allan statistics of 10^7-10^9 sample logs need float64 accumulation: a float32 cumulative sum
of a 10^7-sample log keeps only a few significant digits of the second differences. JAX runs in
float32 unless `jax_enable_x64` is set, so importing gyrojax sets it, once, here. A user who
never touched the JAX configuration therefore gets float64 results; float32 input arrays are
accepted and promoted. Entry points call `require_float64()` so that turning x64 off again after
import raises a clear error instead of silently degrading a result.
"""

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


def require_float64() -> None:
    """Raise if JAX's x64 mode was switched off after gyrojax was imported."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "gyrojax needs float64: jax_enable_x64 was turned off after gyrojax was imported. "
            "Leave it on (gyrojax sets it at import)."
        )


def as_float64(value, name: str) -> jnp.ndarray:
    """Convert `value` to a float64 JAX array, rejecting non-numeric input by `name`."""
    array = np.asarray(value) if not isinstance(value, jax.Array) else value
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise TypeError(f"`{name}` must be a real numeric array, got dtype {array.dtype}")
    return jnp.asarray(array, dtype=jnp.float64)
