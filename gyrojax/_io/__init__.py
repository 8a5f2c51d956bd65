"""Reading rate logs and writing results without leaving half-written files.

A log format is one reader module with the same four functions: `matches(path)`, `names(path)`
(the column names from the header alone), `read(path, pick)` (the columns `pick(names)`
chooses, as float64, the first non-finite value named by row and column) and
`exact_integers(path, column, values)` (a timestamp column beyond float64's exact range read
again). A reader of a format that defines its columns' units and times also has
`units(path)` (column -> (kind, unit), as `gyrojax.units.header_unit` gives them) and
`time_column(path)`; one of a file with several streams takes `topic` (`--topic`), and one of
a long binary log `progress` (a callback given the fraction read). `READERS` holds them in the
order they are tried: ROS bags (`rosbag_log`), PX4 ULog (`ulog_log`), `.npy` (`npy_log`),
EuRoC / Kalibr IMU CSVs (`euroc_csv`), then `csv_log`, which takes any other file. A new
format is one more module in that list; IMU formats name their columns as `imu` says.
Outputs: `outputs.py` (atomic writes, a command's files all or none), `jsonfile.py`.
"""

import inspect
import os

import numpy as np

from . import csv_log, euroc_csv, npy_log, rosbag_log, ulog_log
from .checks import check_orientation as check_orientation
from .jsonfile import allan_to_json as allan_to_json
from .jsonfile import json_number as json_number
from .jsonfile import write_json as write_json
from .outputs import _special as _special
from .outputs import atomic_write as atomic_write
from .outputs import outputs_together as outputs_together

READERS = (rosbag_log, ulog_log, npy_log, euroc_csv, csv_log)  # in this order; csv_log takes any


def _parse_columns(spec, names: list[str], path: str) -> list[int]:
    """Column selection: names or 0-based indices, a list or a comma-separated string. A name
    may leave out the unit its header gives in brackets and a leading '#' or '%' ('w_x' for
    'w_x [rad s^-1]', 'timestamp' for '#timestamp [ns]', 'time' for ROS's '%time') where that
    leaves it unique."""
    from ..units import split_header_unit

    if spec is None:
        return list(range(len(names)))
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    bare = [split_header_unit(n)[0] for n in names]
    aliases = column_aliases(path)  # a EuRoC CSV's own names for the renamed columns
    out = []
    for item in items:
        item = str(item).strip()
        item = aliases.get(item, aliases.get(item.lstrip("#%").strip(), item))
        if item in names:
            out.append(names.index(item))
        elif bare.count(item.lstrip("#%").strip()) == 1:  # '#timestamp' too
            out.append(bare.index(item.lstrip("#%").strip()))
        elif item.lstrip("-").isdigit() and -len(names) <= int(item) < len(names):
            out.append(int(item) % len(names))
        else:
            raise ValueError(
                f"{path}: column {item!r} not found; the file has columns {names} "
                f"(give names or 0-based indices)"
            )
        if out[-1] in out[:-1]:  # a gyro fused with itself, two channels of one name
            raise ValueError(f"{path}: column {names[out[-1]]!r} is selected twice "
                             f"({spec!r})")
    return out


def load_log(path, columns=None, topic=None) -> tuple[np.ndarray, list[str]]:
    """A rate log as a `(T, C)` float64 array and its column names.

    CSV files (comma, semicolon, tab or whitespace separated, with or without a header line;
    see `_csv_header` for the exports read as they come) and `.npy` files of shape (T,) or
    (T, C); ROS 1/2 bags, PX4 ULogs and EuRoC CSVs with their IMU columns (`topic` picks a
    bag's or ULog's stream). Errors name the file, row (or message) and column.
    """
    path = os.fspath(path)
    return read_columns(path, lambda names: _parse_columns(columns, names, path), topic)


def _reader(path: str):
    """The reader module of a log: the first of READERS whose `matches` takes it."""
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file")
    return next(r for r in READERS if r.matches(path))


def _call(path, function: str, *args, topic=None, progress=None, default=None):
    """`function` of the log's reader, given `topic` (an error where the format has none) and
    `progress` where it takes them; `default` where the reader has no such function."""
    reader = _reader(path)
    f = getattr(reader, function, None)
    if f is None:
        return default
    accepts = inspect.signature(f).parameters
    if topic is not None and "topic" not in accepts:
        raise ValueError(f"{path}: --topic picks a stream of a ROS bag or a PX4 ULog; this "
                         "file has none")
    extra = {k: v for k, v in (("topic", topic), ("progress", progress))
             if v is not None and k in accepts}
    return f(path, *args, **extra)


def column_names(path, topic=None) -> list[str]:
    """A log's column names from its header alone (a `.npy`'s shape, a CSV's first line):
    a batch checks its column options against every file before the first one's work."""
    path = os.fspath(path)
    return _call(path, "names", topic=topic)


def column_units(path, topic=None) -> dict:
    """The (kind, unit) of the columns whose format defines them (bags, ULogs, EuRoC CSVs:
    `gyrojax.units.header_unit`'s kinds), {} for the others."""
    path = os.fspath(path)
    return _call(path, "units", topic=topic, default={})


def time_column(path, topic=None) -> str | None:
    """The timestamp column a format defines (bags, ULogs, EuRoC CSVs), else None."""
    path = os.fspath(path)
    return _call(path, "time_column", topic=topic)


def read_columns(path, pick, topic=None, progress=None) -> tuple[np.ndarray, list[str]]:
    """`load_log` with the columns chosen by `pick(names) -> indices` once the file's column
    names are known: only those are converted and checked for non-finite values."""
    path = os.fspath(path)
    return _call(path, "read", pick, topic=topic, progress=progress)


def exact_integer_column(path, column: int, values: np.ndarray, topic=None) -> np.ndarray:
    """A column of integers beyond float64's exact range (epoch nanoseconds, ~1.4e18, are
    read to the nearest 256 ns) read again as int64, exactly (from a CSV's text, or a `.npy`
    of integers as stored); `values` (the float64 reading) where it needs no rereading or
    holds other than integers."""
    path = os.fspath(path)
    if not np.abs(values).max() >= 2.0**53:
        return values
    return _call(path, "exact_integers", column, values, topic=topic)


def stream_name(path, topic=None) -> str | None:
    """The bag topic the log's channels come from (the one --topic names, or the bag's only
    Imu topic), for the configurations that name it; None for other formats."""
    path = os.fspath(path)
    return _call(path, "stream_name", topic=topic)


def row_noun(path) -> str:
    """What a log's rows are called in messages: "data row", or "message" in a bag or ULog."""
    path = os.fspath(path)
    return _call(path, "row_noun", default="data row")


def column_aliases(path) -> dict:
    """Other names a format's columns answer to (EuRoC's 'w_RS_S_x' for gyro_x): {alias:
    name}, {} for most formats."""
    path = os.fspath(path)
    return _call(path, "aliases", default={}) if os.path.exists(path) else {}
