import jax

import gyrojax  # noqa: F401  (sets float64 mode, as a user's import would)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
