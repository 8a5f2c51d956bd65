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


# The test files, slowest first, in the default run and in the slow one (`-m slow`): their
# summed `--durations=0` times in one run on 2 cores, 2026-12-24 (default: 376, 294, 253, 192,
# 123, 74, 73, 64, 52, 35, 26 and 24 s; slow: 147, 126, 95, 60, 43, 28, 26 and 16 s; the
# slow tests of test_batch.py, added 2026-12-25, about 190 s alone, and the notebooks' runs,
# moved there that day, 190 s). xdist's
# `--dist loadfile` hands out whole files, and by default the files with the most tests first:
# a long file with few tests then started among the last and ran alone at the end. With
# `--no-loadscope-reorder` it follows this order instead (longest first), and the short files
# fill the end. A file not listed runs after these.
_SLOWEST_FIRST = ("test_real_curves.py", "test_fit.py", "test_cli.py", "test_notebooks.py",
                  "test_montecarlo.py", "test_kalman.py", "test_estimator_stats.py",
                  "test_tune.py", "test_simulate.py", "test_allan.py", "test_logs.py",
                  "test_noise.py", "test_clock.py")
_SLOWEST_FIRST_OF_SLOW = ("test_batch.py", "test_notebooks.py", "test_fit_markov.py",
                          "test_cli.py", "test_table3.py",
                          "test_estimator_stats.py", "test_montecarlo.py", "test_kalman.py",
                          "test_tune.py", "test_allan.py")


def pytest_collection_modifyitems(config, items):
    order = (_SLOWEST_FIRST_OF_SLOW if config.getoption("markexpr") == "slow"
             else _SLOWEST_FIRST)
    rank = {name: i for i, name in enumerate(order)}
    # stable: the order within a file (which its module-scoped fixtures may rely on) is kept
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
