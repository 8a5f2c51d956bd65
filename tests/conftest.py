import os
import shutil
import tempfile

import jax

import gyrojax  # noqa: F401  (sets float64 mode, as a user's import would)

# One persistent compilation cache per test process, shared through the environment with the
# processes it starts (CLI runs, notebook kernels): they compile many of the same functions
# (fits of equal-length tau grids, filters, simulators) as the tests themselves. Each xdist
# worker gets its own directory: JAX writes cache entries without a lock, and a worker must
# never read a half-written entry of another.
# The process that makes the directory (the xdist controller, or a serial run) removes it
# at the end; a directory the user named is theirs and stays.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="gyrojax-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]
if os.environ.get("PYTEST_XDIST_WORKER"):
    _CACHE = os.path.join(_CACHE, os.environ["PYTEST_XDIST_WORKER"])
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
