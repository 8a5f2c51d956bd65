"""Reading rate logs (CSV, .npy) and writing results without leaving half-written files."""

import contextlib
import json
import math
import os
import re
import shutil
import stat
import tempfile
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np


def _parse_columns(spec, names: list[str], path: str) -> list[int]:
    """Column selection: names or 0-based indices, a list or a comma-separated string. A name
    may leave out the unit its header gives in brackets and a leading '#' or '%' ('w_x' for
    'w_x [rad s^-1]', 'timestamp' for '#timestamp [ns]', 'time' for ROS's '%time') where that
    leaves it unique."""
    from .units import split_header_unit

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


def check_orientation(path, n_rows: int, n_cols: int) -> None:
    """A log has one row per sample: more columns than rows (or none) is a transposed or empty
    array, which read as it is would give many channels of a few samples."""
    if n_cols == 0 or n_cols > n_rows:
        raise ValueError(f"{path}: {n_rows} rows of {n_cols} columns; a log has one row per "
                         "sample and one column per channel (transposed?)")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def load_log(path, columns=None) -> tuple[np.ndarray, list[str]]:
    """A rate log as a `(T, C)` float64 array and its column names.

    CSV files (comma, semicolon, tab or whitespace separated, with or without a header line;
    see `_csv_header` for the exports read as they come) and `.npy` files of shape (T,) or
    (T, C). Errors name the file, row and column.
    """
    path = os.fspath(path)
    return read_columns(path, lambda names: _parse_columns(columns, names, path))


class _CsvLayout(NamedTuple):
    names: list[str]  # col0, col1, ... without a header line
    delimiter: str | None  # None: any run of whitespace
    header_rows: int  # lines before the first data line
    data_width: int  # cells on the first data line, without those a trailing delimiter leaves


def _csv_header(path) -> _CsvLayout:
    """How a CSV is laid out, from its first lines. Spreadsheet and dataset exports are read
    as they come: a UTF-8 byte-order mark, a delimiter ending every line (one empty cell more),
    and comment lines ('#', '%' or '//') before the data, of which the last is the header where
    it names every column (EuRoC's '#timestamp [ns],w_RS_S_x [rad s^-1],...', ROS's
    '%time,field.header.frame_id,...'; else they are comments)."""
    if path.lower().endswith(".npz"):
        raise ValueError(f"{path}: .npz archives are not read; save the log with np.save "
                         "as a (T, C) .npy")
    comments, lines_read, first, second = [], 0, "", ""
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for line in f:  # blank lines are skipped, as the reader skips them
            lines_read += 1
            if not line.strip():
                continue
            if not first and _comment_mark(line):
                comments.append(line)
                comment_rows = lines_read
                if len(comments) > _MAX_COMMENT_LINES:
                    break
            elif not first:
                first, first_row = line, lines_read
            else:
                second = line  # the first data line, where `first` is a header
                break
    if not first:
        raise ValueError(f"{path}: no data rows" if comments else f"{path}: the file is empty")
    delimiter = _delimiter(first, second)
    tokens = _data_cells(first, delimiter)
    numeric = [_is_number(t) for t in tokens]
    if not any(numeric) and all(_is_number(t.replace(",", ".")) for t in tokens):
        raise ValueError(f"{path}: line {first_row} holds numbers with decimal commas "
                         f"({tokens}); write the file with decimal points")
    header = None
    if comments and any(numeric):  # '#t [s],gx' (EuRoC) or '# t gx' (the '#' a cell alone)
        last_comment = comments[-1].lstrip()
        for line in (last_comment, last_comment[len(_comment_mark(last_comment)):]):
            last = _data_cells(line, delimiter)
            if len(last) == len(tokens) and not any(_is_number(t) for t in last):
                header = last  # the data may hold a column of text (ROS's frame_id)
                break
    if header is None and any(numeric) and not all(numeric):
        raise ValueError(f"{path}: line {first_row} mixes numbers and names ({tokens}): "
                         "a header line holds only names, a data line only numbers")
    if header is None and not any(numeric):
        header, header_rows = tokens, first_row
    else:
        header_rows = comment_rows if comments else 0
    if header is not None and len(set(header)) < len(header):
        raise ValueError(f"{path}: the header names a column twice ({header})")
    names = header if header is not None else [f"col{i}" for i in range(len(tokens))]
    data_width = len(tokens)
    if header is tokens:  # the data's width, not the header's
        if not second:
            raise ValueError(f"{path}: no data rows")
        data_width = len(_data_cells(second, delimiter))
        if data_width != len(names):  # a title line above the header, likely
            raise ValueError(
                f"{path}: line {first_row} reads as the header, {len(names)} names ({names}), "
                f"but the data rows have {data_width} columns; a comment line before the "
                "header must start with '#', '%' or '//'")
    return _CsvLayout(names, delimiter, header_rows, data_width)


_COMMENT_MARKS = ("#", "%", "//")


def _comment_mark(line: str) -> str:
    """The mark a comment line starts with ('#', '%' or '//'), '' for any other line."""
    stripped = line.lstrip()
    return next((m for m in _COMMENT_MARKS if stripped.startswith(m)), "")


def _delimiter(first: str, second: str) -> str | None:
    """Tab, semicolon or comma, whichever splits the first two lines alike (a semicolon file
    with decimal commas has commas too; a tab file may have one in a column's name); None:
    any run of whitespace."""
    present = [d for d in ("\t", ";", ",") if d in first]
    alike = [d for d in present if not second or first.count(d) == second.count(d)]
    return (alike or present or [None])[0]


def _data_cells(line: str, delimiter) -> list[str]:
    """A line's cells without the empty one a trailing delimiter leaves."""
    cells = _cells(line, delimiter)
    while len(cells) > 1 and cells[-1] == "" and delimiter is not None:
        cells.pop()
    return cells


_MAX_COMMENT_LINES = 1000  # '#' lines looked through for the data's start


def column_names(path) -> list[str]:
    """A log's column names from its header alone (a `.npy`'s shape, a CSV's first line):
    a batch checks its column options against every file before the first one's work."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file")
    if not path.lower().endswith(".npy"):
        return _csv_header(path)[0]
    try:
        shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: not a readable .npy file ({e})") from None
    return _npy_names(shape)


def _npy_names(shape) -> list[str]:
    """col0, col1, ...: a (T,) or (T, C) array's columns."""
    return [f"col{i}" for i in range(1 if len(shape) == 1 else int(np.prod(shape[1:])))]


def read_columns(path, pick) -> tuple[np.ndarray, list[str]]:
    """`load_log` with the columns chosen by `pick(names) -> indices` once the file's column
    names are known: only those are converted and checked for non-finite values."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file")
    if path.lower().endswith(".npy"):
        try:  # mapped: the selected columns are copied out once, a block at a time
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as e:
            raise ValueError(f"{path}: not a readable .npy file ({e})") from None
        if data.ndim not in (1, 2) or data.dtype.kind not in "fiu":
            raise ValueError(f"{path}: expected a numeric (T,) or (T, C) array, got "
                             f"shape {data.shape} dtype {data.dtype}")
        if data.size == 0:
            raise ValueError(f"{path}: no data (shape {data.shape})")
        data = data.reshape(data.shape[0], -1)
        names = _npy_names(data.shape)
        header_rows = 0
    else:  # only the picked columns are parsed: a text column elsewhere (ROS's frame_id) is fine
        layout = _csv_header(path)
        names, header_rows = layout.names, layout.header_rows
        if layout.data_width != len(names):
            raise ValueError(f"{path}: the header has {len(names)} columns but rows have "
                             f"{layout.data_width}")
        cols = list(pick(names))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "input contained no data": checked below
                data = _read_csv(path, layout, cols, np.float64, ndmin=2)
        except ValueError:
            raise ValueError(_bad_csv_line(path, layout, cols)) from None
        if data.shape[0] == 0:
            raise ValueError(f"{path}: no data rows")
        check_orientation(path, data.shape[0], len(names))
        picked = [names[c] for c in cols]
        return (_finite_columns(path, data, list(range(len(cols))), picked, header_rows),
                picked)
    check_orientation(path, *data.shape)
    cols = list(pick(names))
    return _finite_columns(path, data, cols, names, header_rows), [names[c] for c in cols]


def _read_csv(path, layout: _CsvLayout, usecols, dtype, ndmin: int) -> np.ndarray:
    """The `usecols` columns of a CSV laid out as `layout` says (BOM, quotes, header lines)."""
    return np.loadtxt(path, delimiter=layout.delimiter, skiprows=layout.header_rows,
                      usecols=usecols, dtype=dtype, ndmin=ndmin, encoding="utf-8-sig",
                      quotechar='"')


def exact_integer_column(path, column: int, values: np.ndarray) -> np.ndarray:
    """A column of integers beyond float64's exact range (epoch nanoseconds, ~1.4e18, are
    read to the nearest 256 ns) read again as int64, exactly (from a CSV's text, or a `.npy`
    of integers as stored); `values` (the float64 reading) where it needs no rereading or
    holds other than integers."""
    path = os.fspath(path)
    if not np.abs(values).max() >= 2.0**53:
        return values
    if path.lower().endswith(".npy"):  # an integer array's own column, as stored
        data = np.load(path, mmap_mode="r", allow_pickle=False)
        if data.dtype.kind not in "iu":
            return values
        column_values = data.reshape(data.shape[0], -1)[:, column]
        return np.asarray(column_values, dtype=np.int64 if data.dtype.kind == "i" or
                          column_values.max() < 2**63 else np.uint64)
    try:
        exact = _read_csv(path, _csv_header(path), column, np.int64, ndmin=1)
    except (ValueError, OverflowError):  # decimals or exponents: the floats are what there is
        return values
    return exact if exact.shape == values.shape else values


_BLOCK_ROWS = 1 << 18  # rows selected and checked at a time


def _finite_columns(path, data, cols, names, header_rows) -> np.ndarray:
    """`data[:, cols]` as a C-ordered float64 array, the first non-finite value named by its
    row and column. Blocks of rows: no full-size temporary (a 2.4e7 x 2 log took 6 s to read
    with two whole-array copies and a mask, on a machine where touching new memory is slow);
    an array that already is the result (a CSV's, all columns) is checked, not copied."""
    whole = cols == list(range(data.shape[1]))
    same = (whole and not isinstance(data, np.memmap) and data.dtype == np.float64
            and data.flags.c_contiguous)
    out = data if same else np.empty((data.shape[0], len(cols)))
    for lo in range(0, data.shape[0], _BLOCK_ROWS):
        block = out[lo:lo + _BLOCK_ROWS]
        if not same:
            block[...] = data[lo:lo + _BLOCK_ROWS] if whole else data[lo:lo + _BLOCK_ROWS][:, cols]
        bad = ~np.isfinite(block)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            row += lo
            raise ValueError(
                f"{path}: non-finite value {block[row - lo, col]} at data row {row + 1} "
                f"(file line {row + 1 + header_rows}), column {names[cols[col]]!r}"
            )
    return out


# Inside `outputs_together`: the (temporary, target) pairs written so far and the folders
# created for them; None outside.
_held: dict | None = None


@contextlib.contextmanager
def outputs_together():
    """Hold back every `atomic_write` inside the block as a temporary sibling and rename them
    all into place when it ends: a command that fails half-way (a bad second file, a plot that
    cannot be written) leaves none of its outputs, and no folder it created for them."""
    global _held
    outer, _held = _held, {"files": [], "dirs": []}
    held = _held
    try:
        yield held
    except BaseException:
        for tmp, _ in held["files"]:
            if os.path.exists(tmp):
                os.unlink(tmp)
        for d in reversed(held["dirs"]):
            try:
                d.rmdir()  # only if empty: never what was there before
            except OSError:
                pass
        raise
    finally:
        _held = outer
    for tmp, target in held["files"]:
        _put_in_place(tmp, target)


def _special(path: Path) -> bool:
    """A FIFO or a device (`--json /dev/stdout`): written into, never replaced."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _put_in_place(tmp, target: Path) -> None:
    if _special(target):
        with open(tmp, "rb") as src, open(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
        os.unlink(tmp)
    else:
        os.replace(tmp, target)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# a whitespace-separated cell, with the bracketed unit that may follow it ('gx [deg/s]')
_SPACED_CELL = re.compile(r"\S+(?:\s+\[[^\]]*\])?")


def _cells(line: str, delimiter) -> list[str]:
    """The stripped cells of one CSV line (`delimiter` None: any run of whitespace, a
    bracketed unit kept with its name: EuRoC's header written with spaces)."""
    cells = [c.strip() for c in (line.split(delimiter) if delimiter
                                 else _SPACED_CELL.findall(line))]
    return [c[1:-1].strip() if len(c) > 1 and c[0] == c[-1] == '"' else c for c in cells]


def _bad_csv_line(path, layout: _CsvLayout, cols) -> str:
    """Where a CSV stops being a table of numbers: file line and column of the first cell that
    is not a number, or of the first row of another width (numpy's own message counts rows in
    two different ways). A NaN or inf cell before it is named too: fixing one line at a time,
    a user should not meet the earlier one only on the next run."""
    names = layout.names
    first_data, earlier = None, ""
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if (line_no <= layout.header_rows or not line.strip()
                    or line.lstrip().startswith("#")):
                continue
            first_data = first_data or line_no
            cells = _data_cells(line, layout.delimiter)
            if len(cells) != len(names):
                return (f"{path}: line {line_no} has {len(cells)} column(s), the file "
                        f"{len(names)} ({names}){earlier}")
            for j in cols:
                cell = cells[j]
                if not earlier and _is_number(cell) and not math.isfinite(float(cell)):
                    earlier = f"; line {line_no}, column {names[j]!r} before it holds {cell!r}"
                if not _is_number(cell):
                    hint = (" (a decimal comma? write the file with decimal points)"
                            if layout.delimiter == ";" and _is_number(cell.replace(",", "."))
                            else "")
                    if not hint and line_no == first_data:  # a column of text, likely
                        hint = " (columns of text are read only when selected: leave it out)"
                    return (f"{path}: line {line_no}, column {names[j]!r}: {cell!r} is not a "
                            f"number{hint}{earlier}")
    return f"{path}: not a table of numbers"


def atomic_write(path, write) -> None:
    """Write a file through a temporary sibling and rename it into place (at the end of an
    enclosing `outputs_together`, if any).

    `write(tmp_path)` produces the content; on any error the target is untouched. A symbolic
    link's target is what gets replaced (the link stays); a FIFO or a device is written into
    at the end, from a temporary in the system's temporary folder.
    """
    shown = path
    special = _special(Path(path))  # stat follows links: /dev/stdout -> a pipe or terminal
    path = Path(path) if special else Path(os.path.realpath(path))
    if _held is not None and not special:  # the folders this write creates, outermost first
        _held["dirs"] += reversed([d for d in [path.parent, *path.parent.parents]
                                   if not d.exists()])
    try:
        if not special:
            path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=None if special else path.parent,
                                   prefix=f".{path.name}.", suffix=path.suffix)
    except OSError as e:
        raise OSError(f"{shown}: cannot write there ({e.strerror or e})") from None
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would survive the rename
        if path.is_dir():
            raise IsADirectoryError(f"{path}: is a folder, cannot write a file there")
        if _held is not None:
            _held["files"].append((tmp, path))
        else:
            _put_in_place(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def json_number(x):
    """A JSON number, or null for inf/NaN (standard JSON has neither)."""
    x = float(x)
    return x if math.isfinite(x) else None


def write_json(path, obj) -> None:
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, allow_nan=False)
            f.write("\n")

    atomic_write(path, write)


def allan_to_json(allan, names: list[str], unit: str) -> dict:
    """The JSON form of an `AllanVariance`: one list per channel for every per-tau field."""
    per_channel = lambda a: np.asarray(a).reshape(len(allan.tau), -1).T.tolist()  # noqa: E731
    return {
        "unit": {"tau": "s", "adev": unit, "avar": f"({unit})^2"},
        "fs": allan.fs,
        "n_samples": allan.n_samples,
        "confidence": allan.confidence,
        "channels": names,
        "tau": np.asarray(allan.tau).tolist(),
        "m": np.asarray(allan.m).tolist(),
        "adev": per_channel(allan.adev),
        "adev_low": per_channel(allan.adev_low),
        "adev_high": per_channel(allan.adev_high),
        "avar": per_channel(allan.avar),
        "edf": per_channel(allan.edf),
        "noise_alpha": per_channel(allan.alpha),
    }
