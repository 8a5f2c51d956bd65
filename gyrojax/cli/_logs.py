"""Reading a rate log for a command: the columns picked, the timestamps turned into the
sensor's sample grid (jitter, dropouts, repeated messages; `gyrojax.sample_clock`) and what
--gaps does with its missing samples, and the Allan variance of a log in memory or, above
`gyrojax._allan_stream.IN_MEMORY_BYTES` or with --chunk-size, out of core from a .npy file
(with --time, only its time column is read into memory, for the grid the channels are placed
on as they stream). The formats themselves are read by `gyrojax._io`."""

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._columns import (
    _check_plausible_rate,
    _column_roles,
    _header_units,
    _note_default_units,
    _one_instance,
    _refuse_time_column,
)
from ._progress import _note, _Percent

_JITTER_NOTE = 0.05  # rms interval jitter, as a fraction of 1/rate, that earns a note


class _Log(NamedTuple):
    """A log as the commands read it (`_load_timed`)."""

    data: np.ndarray  # (T, C) channels [rate unit]
    names: list
    truth: np.ndarray | None  # the --truth column, or None
    rate: float  # [Hz]
    clock: dict | None  # the --time record (a SampleClock as JSON, the rows used), or None
    mask: np.ndarray | None  # samples present, with --gaps fill; else None
    first_row: int  # the file's 0-based data row of data[0]
    truth_name: str | None = None  # the --truth column's name (the option may be an index)
    present: np.ndarray | None = None  # (T,) grid samples with a message (allan, fit)


def _load_timed(path, rate, columns, args, say, truth=None) -> _Log:
    """A log's channels (`columns`; never the --time or the `truth` column), their names, the
    `truth` column and the rate; only the columns used are read and checked.

    With --time the rate comes from the timestamps (checked against --rate where both are
    given), and each message is placed on the sensor's sample grid (`gyrojax.sample_clock`:
    jitter told from dropouts, repeated messages left out). Samples missing from the grid
    (dropouts) do what --gaps says: stop with an error; cut the log to its longest stretch
    without one; fill them with masked samples the filter steps through (`fuse`); or, for the
    Allan variance, place the log on its grid with `present` marking the samples it has
    (auto, skip, interpolate: `gyrojax.allan_variance`)."""
    from .._clock import TIME_UNITS
    from .._io import exact_integer_column, read_columns, row_noun
    from ..units import ardupilot_field

    timed = getattr(args, "time", None) is not None
    roles = {}

    instance = []  # ArduPilot's IMU instance column, read to check the rows are one IMU's

    def pick(names):
        roles.update(_column_roles(path, names, columns, args, truth))
        _header_units(path, names, roles, args)
        if ardupilot_field("I", names) and "I" in names:
            instance.append(names.index("I"))
        return [roles[r] for r in ("time", "truth") if r in roles] + roles["channels"] + instance

    topic = getattr(args, "topic", None)
    full, picked = read_columns(path, pick, topic,
                                _Percent(f"reading {Path(path).name}",
                                         getattr(args, "quiet", False)))
    if instance:
        _one_instance(path, full[:, -1])
        full, picked = full[:, :-1], picked[:-1]
    _note_default_units(args)
    n_aux = len(roles) - 1  # time and truth lead, in that order
    data, names = full[:, n_aux:], picked[n_aux:]
    if columns is None:
        _refuse_time_column(path, data, names)
        data, names = _without_empty_fields(path, data, names, topic, args)
    truth_values = full[:, n_aux - 1] if truth is not None else None
    truth_name = picked[n_aux - 1] if truth is not None else None
    if not timed:
        return _Log(np.ascontiguousarray(data), names, truth_values, rate, None, None, 0,
                    truth_name)
    time_name = picked[0]
    stamps = exact_integer_column(path, roles["time"], full[:, 0], topic)
    by_format = getattr(args, "time_from_format", False)
    if getattr(args, "sort_stamps", False):
        stamps, data, truth_values = _sorted_by_stamp(path, stamps, data, truth_values, args)
    rows = row_noun(path)  # "message" in a bag or ULog
    clock, record = _sample_grid(path, stamps, rate, time_name, by_format, rows, args)
    rate = clock.rate
    start_s = lambda row: float(stamps[row] - stamps[0]) * TIME_UNITS[args.time_unit]  # noqa: E731
    keep = clock.grid >= 0
    pick_rows = lambda sel: (np.ascontiguousarray(data[sel]),  # noqa: E731
                             None if truth_values is None else truth_values[sel])
    if not clock.missing:
        say(f"{path}: {clock.describe()}")
        record.update(rows_used=[0, int(keep.size)], start_s=0.0)
        values, truth_part = pick_rows(keep)
        return _Log(values, names, truth_part, rate, record, None, 0, truth_name)
    where = _first_dropout(path, clock, rows, args)
    if args.gaps == "longest":
        lo, hi = clock.longest()
        sel = keep & (np.arange(keep.size) >= lo) & (np.arange(keep.size) < hi)
        say(f"{path}: {clock.describe()} ({where}); using {rows}s {lo + 1}-{hi}, "
            f"{int(sel.sum()) / rate:.6g} s, the longest stretch without a dropout")
        record.update(rows_used=[int(lo), int(hi)], start_s=float(start_s(lo)))
        values, truth_part = pick_rows(sel)
        return _Log(values, names, truth_part, rate, record, None, int(lo), truth_name)
    if truth is not None:  # fuse's --gaps fill with --truth (never the default then)
        raise ValueError(f"{path}: --gaps fill does not go with --truth: the rate-table "
                         "scores need every sample (--gaps longest)")
    # on the sensor's grid: a row per grid sample, the missing ones masked
    present = clock.present
    placed = np.zeros((clock.grid_samples, data.shape[1]))
    placed[clock.grid[keep]] = data[keep]
    record.update(rows_used=[0, int(keep.size)], start_s=0.0)
    if args.gaps == "fill":
        say(f"{path}: {clock.describe()} ({where}); {clock.missing:,} masked sample(s) fill "
            "the dropouts")
        record["filled_samples"] = clock.missing
        mask = np.repeat(present[:, None], data.shape[1], axis=1)
        return _Log(placed, names, None, rate, record, mask, 0)
    say(f"{path}: {clock.describe()} ({where}); --gaps {args.gaps}")
    return _Log(placed, names, None, rate, record, None, 0, truth_name, present)


def _sample_grid(path, stamps, rate, time_name, by_format, rows, args):
    """`sample_clock` of a log's stamps, with the notes on its rate, jitter and repeated
    messages: (the clock, its JSON record)."""
    from .._clock import sample_clock

    clock = sample_clock(stamps, rate, time_unit=args.time_unit,
                         name=f"{path}: " + (f"the timestamps ({time_name!r})" if by_format
                                             else f"--time column {time_name!r}"), rows=rows)
    if rate is None:
        _check_plausible_rate(path, time_name, clock.rate, args.time_unit,
                              args.time_unit_source,
                              bool(np.all(np.asarray(stamps) == np.round(stamps))), args)
    if clock.jitter * clock.rate > _JITTER_NOTE:
        _note(args, f"{path}: the timestamps jitter by {100 * clock.jitter * clock.rate:.0f}% "
                    "of the sample interval (rms, stamp minus the sensor's grid); if the "
                    "samples themselves are that uneven, not only their stamps, the shortest "
                    "taus of the Allan variance are not reliable")
    if clock.repeated_rows:
        _note(args, f"{path}: {len(clock.repeated_rows):,} repeated or out-of-order {rows}(s) "
                    f"left out ({rows} {clock.repeated_rows[0] + 1} the first): each repeats a "
                    "sample of the grid another one holds")
    return clock, {**clock.to_json(), "time_column": time_name}


def _first_dropout(path, clock, rows, args) -> str:
    """Where the first dropout is, in words; with --gaps error, the error that stops."""
    where = (f"the first {clock.gap_samples[0]:,} sample(s) before {rows} "
             f"{clock.gap_rows[0] + 1}")
    if args.gaps == "error":
        a, b = clock.longest()
        raise ValueError(
            f"{path}: {clock.missing:,} sample(s) of the timestamps' grid are missing, in "
            f"{len(clock.gap_rows):,} dropout(s) ({where}). --gaps chooses what they do: "
            f"{', '.join(g for g in _gap_choices(args) if g != 'error')}; --gaps longest "
            f"analyses the longest stretch without one: {rows}s {a + 1}-{b}, "
            f"{(b - a) / clock.rate:.6g} s")
    return where


def _timed_out_of_core(path, rate, columns, args, say):
    """A .npy log read out of core with --time: the time column alone is read (in chunks,
    8 bytes a row) for the sample grid, which `allan_variance(grid=)` then places the
    channels on as it streams them. Returns (the channels' column indices, their names, the
    grid, the rate, the --time record)."""
    from .._allan_stream import npy_shape, read_column
    from .._clock import TIME_UNITS
    from .._io import column_names, exact_integer_column

    names = column_names(path)
    roles = _column_roles(path, names, columns, args)
    _header_units(path, names, roles, args)
    _note_default_units(args)
    if getattr(args, "sort_stamps", False):
        raise ValueError(f"{path}: --sort-stamps reorders the rows in memory, and this log is "
                         "read out of core; sort it first")
    _check_clock_memory(path, npy_shape(path)[0])
    time_name = names[roles["time"]]
    stamps = exact_integer_column(path, roles["time"], read_column(path, roles["time"]))
    clock, record = _sample_grid(path, stamps, rate, time_name, False, "data row", args)
    grid = clock.grid
    record.update(rows_used=[0, int(grid.size)], start_s=0.0)
    if clock.missing:
        where = _first_dropout(path, clock, "data row", args)
        if args.gaps == "longest":
            lo, hi = clock.longest()
            inside = (np.arange(grid.size) >= lo) & (np.arange(grid.size) < hi) & (grid >= 0)
            grid = np.where(inside, grid - grid[lo:hi][grid[lo:hi] >= 0][0], -1)
            say(f"{path}: {clock.describe()} ({where}); using data rows {lo + 1}-{hi}, "
                f"{int(inside.sum()) / clock.rate:.6g} s, the longest stretch without a "
                "dropout")
            record.update(rows_used=[int(lo), int(hi)],
                          start_s=float(stamps[lo] - stamps[0]) * TIME_UNITS[args.time_unit])
        else:
            say(f"{path}: {clock.describe()} ({where}); --gaps {args.gaps}")
    else:
        say(f"{path}: {clock.describe()}")
    channels = roles["channels"]
    return channels, [names[c] for c in channels], grid, clock.rate, record


# sample_clock's peak memory per timestamp, the stamps included (121-127 bytes above them,
# measured on 3e6-2e7 host stamps with dropouts)
_CLOCK_BYTES_PER_ROW = 140


def _available_memory() -> int | None:
    """The memory available to a new allocation [bytes] (Linux's MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_clock_memory(path, n_rows: int) -> None:
    """Stop before the sample grid of a log read out of core would exhaust the memory (the
    stamps are one column, but recovering their grid holds a few dozen numbers a row)."""
    need, available = n_rows * _CLOCK_BYTES_PER_ROW, _available_memory()
    if available is not None and need > available:
        raise ValueError(
            f"{path}: the sample grid of its {n_rows:,} timestamps needs about "
            f"{need / 2**30:.3g} GiB of memory ({_CLOCK_BYTES_PER_ROW} bytes a row), and "
            f"{available / 2**30:.3g} GiB are available: analyse it in parts of at most "
            f"{available // _CLOCK_BYTES_PER_ROW:,} rows, or give --rate and leave out --time")


def _gap_choices(args) -> tuple:
    """The --gaps choices of the command (`_timing_options`), less fill where --truth is
    given (fuse's scores)."""
    return tuple(c for c in args.gaps_choices
                 if c != "fill" or getattr(args, "truth", None) is None)


def _without_empty_fields(path, data, names, topic, args):
    """An IMU format's channels less those that are zero in every message: a topic that
    carries one sensor in an Imu message (RealSense publishes its gyro and accelerometer on
    separate topics, the other fields zero) has no noise to analyse in the rest."""
    from .._io import column_units

    if not column_units(path, topic):
        return data, names
    empty = [j for j in range(data.shape[1]) if not np.any(data[:, j])]
    if not empty or len(empty) == data.shape[1]:
        return data, names
    keep = [j for j in range(data.shape[1]) if j not in empty]
    _note(args, f"{path}: {', '.join(names[j] for j in empty)} are zero in every message "
                "(a topic that carries another sensor's fields empty): left out")
    return data[:, keep], [names[j] for j in keep]


def _sorted_by_stamp(path, stamps, data, truth, args):
    """--sort-stamps: the stamps, channels and truth (or None) in timestamp order (a stable
    sort), with a note counting the stamps that went backwards; repeated messages are then
    left out by `sample_clock`."""
    backwards = int(np.sum(np.diff(stamps) < 0))
    if not backwards:
        return stamps, data, truth
    order = np.argsort(stamps, kind="stable")
    _note(args, f"{path}: {backwards:,} timestamp(s) went backwards; the {order.size:,} rows "
                "are read in timestamp order (--sort-stamps)")
    return stamps[order], data[order], None if truth is None else truth[order]


def _log_allan(path, rate, columns, taus, confidence, chunk_size, say, quiet=False,
               args=None):
    """The Allan variance of a rate log file and its channel names. A .npy is read out of
    core with `chunk_size`, or when it is larger than IN_MEMORY_BYTES as float64 (with the
    fraction done shown as it goes). Also returns the --time record (`_load_timed`), or
    None."""
    from .._allan import allan_variance
    from .._allan_stream import DEFAULT_CHUNK, check_chunk_size, npy_shape, reads_out_of_core
    from .._dropouts import GAP_METHODS
    from .._io import _parse_columns, column_names

    shape = npy_shape(path)
    if chunk_size is not None and shape is None:
        raise ValueError(f"{path}: --chunk-size (out of core) needs a readable .npy file")
    if chunk_size is not None:
        check_chunk_size(chunk_size, "--chunk-size")
    out_of_core = reads_out_of_core(shape, chunk_size)
    if out_of_core:
        timed = {}
        if getattr(args, "time", None) is not None:
            cols, picked, grid, rate, record = _timed_out_of_core(path, rate, columns, args,
                                                                  say)
            timed = {"grid": grid, "gaps": args.gaps if args.gaps in GAP_METHODS else "auto"}
        else:
            _note_default_units(args)
            names = column_names(path)
            cols = _parse_columns(columns, names, str(path))
            picked, record = [names[c] for c in cols], None
        noun = "rows" if timed else "samples"
        say(f"{Path(path).name}: {shape[0]:,} {noun} x {len(cols)} channel(s), read out of "
            f"core in chunks of {chunk_size or DEFAULT_CHUNK:,} samples")
        allan = allan_variance(str(path), rate, taus, confidence=confidence,
                               chunk_size=chunk_size,
                               columns=None if columns is None and not timed else cols,
                               progress=_Percent("Allan variance, out of core", quiet), **timed)
        _note_interpolated(path, allan, args)
        return allan, picked, record
    log = _load_timed(path, rate, columns, args, say)
    say(f"{Path(path).name}: {log.data.shape[0]:,} samples x {log.data.shape[1]} channel(s) "
        f"{log.names}")
    allan = allan_variance(log.data, log.rate, taus, confidence=confidence,
                           present=log.present,
                           **({} if log.present is None else {"gaps": args.gaps}))
    _note_interpolated(path, allan, args)
    return allan, log.names, log.clock


def _note_interpolated(path, allan, args):
    """With --gaps auto, a note on the taus from which the dropouts are interpolated."""
    filled = np.zeros(0, bool) if allan.filled is None else np.asarray(allan.filled)
    if args is not None and args.gaps == "auto" and filled.any() and not filled.all():
        first = float(np.asarray(allan.tau)[np.argmax(filled)])
        _note(args, f"{path}: from tau {first:g} s on, the Allan variance interpolates the "
                    f"{allan.n_missing:,} missing sample(s) (fewer than half of the windows "
                    "there are free of them); below, it skips the windows that hold one")


def _constant_channels(allan) -> list[int]:
    """The channels whose Allan variance is 0 at every tau: constant columns."""
    avar = np.asarray(allan.avar).reshape(len(allan.tau), -1)
    return np.flatnonzero(np.all(avar == 0, axis=0)).tolist()


_MIN_FILTER_SAMPLES = 10  # below this the data say nothing of q_omega, nor of the filter


def _enough_samples(path, data):
    if data.shape[0] < _MIN_FILTER_SAMPLES:
        raise ValueError(f"{path}: {data.shape[0]} sample(s); the filter needs at least "
                         f"{_MIN_FILTER_SAMPLES}")


def _read_gyro_log(path, columns, truth, args, say) -> _Log:
    """The gyro columns of a log (`_load_timed`), with `truth` (a column) that column, which
    is never taken as a gyro; at least _MIN_FILTER_SAMPLES of them."""
    log = _load_timed(path, args.rate, columns, args, say, truth)
    _enough_samples(path, log.data)
    return log

