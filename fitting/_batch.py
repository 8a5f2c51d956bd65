"""Fitting many logs: one task per file, run here one after the other or on a Dask cluster.

A production line or a fleet characterises hundreds of IMUs, one multi-hour log each. Every
file is independent, so a file is one task: read, Allan variance (out of core for a `.npy`
above 1 GiB, so a worker's memory does not grow with the log), noise-model fit. `map_files` runs the
tasks and hands each result back as it comes, in any order, and returns them in input order:

- without a client, here, one after the other;
- with a `dask.distributed.Client`, as one Dask task per file, sent as worker threads come
  free (`map_files` says why). Each worker is a process with its own JAX runtime: its first
  file pays the compiles, the later ones reuse them (and the persistent compilation cache,
  where configured, saves them across runs). A cluster of one's own should start its
  workers without Dask's default MALLOC_TRIM_THRESHOLD_ (`local_client` does; see there).
  Dask retries a task whose worker died (its `allowed-failures`, 3 by default) and then gives
  up on that file alone (`KilledWorker`); a scheduler that goes away leaves the files not
  finished as such, never as results. A worker's memory peaks at about 1.6 GiB for a
  10^7-sample, 3-axis log (`bench_scale_out.py`).

A task that raises is that file's failure: its message is the result's `error`, and the other
files go on. The results are the same bit for bit either way: the same code runs on the same
data in each worker's own process (tested against the serial run, `tests/test_batch.py`).

`dask[distributed]` comes with `pip install gyrojax[cluster]` and is imported only when a
client or `workers` is asked for.
"""

import itertools
import logging
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np


class Outcome(NamedTuple):
    """One task's end: `value` (None where it failed), `error` (None where it finished; else
    what went wrong, for the user), `finished` (False where it never ran to an end: a
    cluster that went away)."""

    value: Any
    error: str | None
    finished: bool = True


def _message(e: BaseException) -> str:
    """What went wrong, for the user: the message of an error about the input (which names
    the file, row and column), the type too for anything else."""
    from ._allan_fit import FitError

    text = str(e).strip()
    if isinstance(e, (ValueError, TypeError, OSError, FitError)) and text:
        return text
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _run_here(task, item) -> Outcome:
    try:
        return Outcome(task(item), None)
    except Exception as e:  # one file's failure, reported; the others go on
        return Outcome(None, _message(e))


def local_client(workers: int, memory_limit: str | float = "auto"):
    """A `dask.distributed` cluster of `workers` processes on this machine, one thread each
    (each process's JAX runtime uses the cores it is given), and its client."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("running on Dask workers needs dask.distributed: pip install "
                         "'gyrojax[cluster]'") from None
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"`workers` must be a positive number of processes, got {workers!r}")
    import dask

    # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, which turns off glibc's
    # dynamic mmap threshold: every large array is a fresh mmap, zeroed page by page. A
    # 10^7-sample fit took 1.4x as long (bench_scale_out.py); unset here, glibc's default.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        # the workers' own logs are silenced: a file's failure comes back as its error
        try:
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                   processes=True, memory_limit=memory_limit,
                                   dashboard_address=None, silence_logs=logging.CRITICAL,
                                   # its HTTP routes on a free port (8787 may be another's)
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        except Exception as e:  # Dask's RuntimeError, with the cause in its chain
            cause = e.__cause__ or e
            raise ValueError(f"a local Dask cluster of {int(workers)} worker(s) could not "
                             f"start ({_message(cause)[:300]})") from None
    return Client(cluster)


def connect(address: str, timeout_seconds: float = 10.0):
    """A client of the running Dask scheduler at `address` ("tcp://host:8786"); an unreachable
    one is a clear `ValueError` naming the address, within `timeout_seconds`."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise ValueError("a Dask scheduler needs dask.distributed: pip install "
                         "'gyrojax[cluster]'") from None
    try:
        return Client(address, timeout=f"{timeout_seconds}s")
    except (OSError, TimeoutError, ValueError) as e:
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"cannot reach the Dask scheduler at {address} ({why})") from None


def map_files(task: Callable, items: Sequence, *, client=None,
              on_done: Callable[[int, Outcome], None] | None = None) -> list[Outcome]:
    """`task(item)` for every item, here (`client` None) or on the client's Dask workers;
    `on_done(index, outcome)` as each ends, in the order they end. Returns the outcomes in
    input order. A task that raises fails alone; with a cluster that goes away mid-run, the
    tasks not finished come back with `finished` False."""
    items = list(items)
    done: dict[int, Outcome] = {}

    def record(i, outcome):
        done[i] = outcome
        if on_done is not None:
            on_done(i, outcome)

    if client is None:
        for i, item in enumerate(items):
            record(i, _run_here(task, item))
        return [done[i] for i in range(len(items))]

    from dask.distributed import as_completed

    # A task is sent only when a worker thread is free: Dask would queue a small batch's
    # tasks on the workers up front, and a worker that dies counts against every task it
    # holds, so a file queued behind a fatal one would be retried and could be given up.
    todo = iter(enumerate(items))
    index: dict = {}
    ended = as_completed()

    def fill() -> None:  # as many tasks in flight as the cluster has threads now
        free = max(1, sum(client.nthreads().values())) - (len(index) - len(done))
        for i, item in itertools.islice(todo, max(free, 0)):
            # pure=False: the same file twice is two tasks (the CLI refuses it; the API may)
            future = client.submit(task, item, pure=False)
            index[future.key] = i
            ended.add(future)

    while True:
        try:
            fill()
            if len(index) == len(done):
                break  # every task sent has ended, and none is left to send
            future = next(ended)
        except Exception as e:  # the connection lost while sending or waiting
            why = _message(e)
            for i in range(len(items)):
                if i not in done:
                    record(i, Outcome(None, f"not finished: the cluster went away ({why})",
                                      False))
            break
        record(index[future.key], _outcome(future))
        future.release()  # its result let go on the worker
    return [done[i] for i in range(len(items))]


def _outcome(future) -> Outcome:
    """A Dask task's end as an Outcome: its result, its error, or that it never ended."""
    if future.status == "cancelled":  # the scheduler or the connection went away
        return Outcome(None, "not finished: its task was cancelled (the scheduler or the "
                       "connection to it went away)", False)
    try:  # "lost" too: a result held by a worker that died since is computed again
        return Outcome(future.result(), None)
    except Exception as e:
        if type(e).__name__ == "KilledWorker":
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            return Outcome(None, f"its worker died while fitting it ({first[:300]})")
        if future.status == "error":  # the task's own error
            return Outcome(None, _message(e))
        return Outcome(None, f"not finished: its result could not be fetched "
                       f"({_message(e)})", False)


class FileFit(NamedTuple):
    """One log's fit by `fit_files`: `path`, its channel `names`, `fs` [Hz], `n_samples`, the
    `allan` variance and one `AllanFit` (or a failure's message) per channel in `fits`;
    where the file failed, `error` says why and the rest is None. `seconds`: its wall time
    on the process that ran it."""

    path: str
    names: list | None
    fs: float | None
    n_samples: int | None
    allan: Any
    fits: list | None
    error: str | None
    seconds: float | None

    @property
    def ok(self) -> bool:
        return self.error is None


class _FitOptions(NamedTuple):
    fs: float
    columns: Any
    topic: str | None
    terms: tuple
    select: bool
    chunk_size: int | None
    confidence: float


def _fit_one(path: str, options: _FitOptions):
    """The task: one log read, its Allan variance and fit (returns the fields of a FileFit)."""
    import gyrojax  # noqa: F401  (float64 mode, on a worker too)
    from gyrojax import allan_variance
    from gyrojax._allan_stream import npy_shape, reads_out_of_core
    from gyrojax._io import _parse_columns, column_names, load_log

    from ._allan_fit import fit_allan

    start = time.perf_counter()
    if reads_out_of_core(npy_shape(path), options.chunk_size):
        names = column_names(path)
        cols = _parse_columns(options.columns, names, path)
        allan = allan_variance(path, options.fs, confidence=options.confidence,
                               chunk_size=options.chunk_size, columns=cols)
        names = [names[c] for c in cols]
    else:
        data, names = load_log(path, options.columns, options.topic)
        allan = allan_variance(data, options.fs, confidence=options.confidence)
    fits = fit_allan(allan, terms=options.terms, select=options.select, throw=False)
    fits = fits if isinstance(fits, list) else [fits]
    return names, allan, fits, time.perf_counter() - start


def fit_files(paths, fs: float, *, columns=None, topic: str | None = None,
              terms=("Q", "N", "B", "K", "R", "G"), select: bool = True,
              chunk_size: int | None = None, confidence: float = 0.683, client=None,
              workers: int | None = None, progress: Callable | None = None) -> list[FileFit]:
    """The Allan variance and noise-model fit (`fit_allan`) of every log in `paths`, one task
    per file (see the module docstring), returned in input order.

    **Arguments:**

    - `paths`: log files (CSV, `.npy`, ROS bag, PX4 ULog, EuRoC CSV: `gyrojax._io`), each
      one or more channels in one rate unit u; `fs` [Hz]: their sample rate.
    - `columns`, `topic`: which columns (names or 0-based indices) and which stream of a bag
      or ULog; the same for every file.
    - `terms`, `select`: as `fit_allan`'s.
    - `chunk_size`: read `.npy` logs out of core in chunks of this many samples (automatic
      above 1 GiB as float64); `confidence`: the Allan intervals' level.
    - `client`: a `dask.distributed.Client` to run the files on its workers;
      `workers`: or a local cluster of this many processes, started and closed here. Neither:
      here, one after the other.
    - `progress`: called as `progress(done, total, path)` as each file ends.

    **Returns:**

    One `FileFit` per path; a file that failed has its `error` and no fits (the others are
    unaffected).
    """
    from gyrojax._allan import _check_confidence
    from gyrojax._allan_stream import check_chunk_size
    from gyrojax._args import check_fs

    from ._allan_fit.fit import check_terms

    paths = [os.fspath(p) for p in ([paths] if isinstance(paths, (str, os.PathLike))
                                    else paths)]
    if not paths:
        raise ValueError("`paths` is empty: give at least one log file")
    if client is not None and workers is not None:
        raise ValueError("give `client` (a running cluster) or `workers` (a local one), not "
                         "both")
    if chunk_size is not None:
        check_chunk_size(chunk_size)
    terms = check_terms(terms)  # once, not as every file's failure
    _check_confidence(confidence)
    options = _FitOptions(check_fs(fs), columns, topic, tuple(terms), bool(select), chunk_size,
                          float(confidence))
    count = [0]

    def on_done(i, outcome):
        count[0] += 1
        if progress is not None:
            progress(count[0], len(paths), paths[i])

    own = local_client(workers) if workers is not None else None
    try:
        outcomes = map_files(_Task(_fit_one, options), paths,
                             client=client if client is not None else own, on_done=on_done)
    finally:
        if own is not None:
            own.close()
            own.cluster.close()
    out = []
    for path, o in zip(paths, outcomes):
        if o.error is not None:
            out.append(FileFit(path, None, None, None, None, None, o.error, None))
            continue
        names, allan, fits, seconds = o.value
        out.append(FileFit(path, names, float(allan.fs), int(allan.n_samples), allan, fits,
                           None, seconds))
    return out


class _Task(NamedTuple):
    """A picklable `function(item, options)` (a Dask task is sent to its worker pickled)."""

    function: Callable
    options: Any

    def __call__(self, item):
        return self.function(item, self.options)

