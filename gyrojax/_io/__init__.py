"""Reading rate logs and writing results without leaving half-written files.

A log format is one reader module with the same four functions: `matches(path)`, `names(path)`
(the column names from the header alone), `read(path, pick)` (the columns `pick(names)`
chooses, as float64, the first non-finite value named by row and column) and
`exact_integers(path, column, values)` (a timestamp column beyond float64's exact range read
again). `READERS` holds them in the order they are tried: `npy_log` for `.npy`, then
`csv_log`, which takes any other file. A new format is one more module in that list.
Outputs: `outputs.py` (atomic writes, a command's files all or none), `jsonfile.py`.
"""

import os

import numpy as np

from . import csv_log, npy_log
from .checks import check_orientation as check_orientation
from .jsonfile import allan_to_json as allan_to_json
from .jsonfile import json_number as json_number
from .jsonfile import write_json as write_json
from .outputs import _special as _special
from .outputs import atomic_write as atomic_write
from .outputs import outputs_together as outputs_together

READERS = (npy_log, csv_log)  # tried in this order; csv_log takes any file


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
    out = []
    for item in items:
        item = str(item).strip()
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


def load_log(path, columns=None) -> tuple[np.ndarray, list[str]]:
    """A rate log as a `(T, C)` float64 array and its column names.

    CSV files (comma, semicolon, tab or whitespace separated, with or without a header line;
    see `_csv_header` for the exports read as they come) and `.npy` files of shape (T,) or
    (T, C). Errors name the file, row and column.
    """
    path = os.fspath(path)
    return read_columns(path, lambda names: _parse_columns(columns, names, path))


def _reader(path: str):
    """The reader module of a log: the first of READERS whose `matches` takes it."""
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file")
    return next(r for r in READERS if r.matches(path))


def column_names(path) -> list[str]:
    """A log's column names from its header alone (a `.npy`'s shape, a CSV's first line):
    a batch checks its column options against every file before the first one's work."""
    path = os.fspath(path)
    return _reader(path).names(path)


def read_columns(path, pick) -> tuple[np.ndarray, list[str]]:
    """`load_log` with the columns chosen by `pick(names) -> indices` once the file's column
    names are known: only those are converted and checked for non-finite values."""
    path = os.fspath(path)
    return _reader(path).read(path, pick)


def exact_integer_column(path, column: int, values: np.ndarray) -> np.ndarray:
    """A column of integers beyond float64's exact range (epoch nanoseconds, ~1.4e18, are
    read to the nearest 256 ns) read again as int64, exactly (from a CSV's text, or a `.npy`
    of integers as stored); `values` (the float64 reading) where it needs no rereading or
    holds other than integers."""
    path = os.fspath(path)
    if not np.abs(values).max() >= 2.0**53:
        return values
    return _reader(path).exact_integers(path, column, values)
