"""CSV logs: comma, semicolon, tab or whitespace separated, a header line or none, comment
lines, BOMs and quoted cells (see `_csv_header` for the exports read as they come); only the
picked columns are parsed, so a text column elsewhere (ROS's frame_id) does not stop a read.
The reader of any file no other reader takes."""

import math
import re
import warnings
from typing import NamedTuple

import numpy as np

from .checks import _finite_columns, check_orientation


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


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


def _read_csv(path, layout: _CsvLayout, usecols, dtype, ndmin: int) -> np.ndarray:
    """The `usecols` columns of a CSV laid out as `layout` says (BOM, quotes, header lines)."""
    return np.loadtxt(path, delimiter=layout.delimiter, skiprows=layout.header_rows,
                      usecols=usecols, dtype=dtype, ndmin=ndmin, encoding="utf-8-sig",
                      quotechar='"')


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


def matches(path: str) -> bool:
    return True


def names(path: str) -> list[str]:
    return _csv_header(path)[0]


def read(path: str, pick) -> tuple[np.ndarray, list[str]]:
    layout = _csv_header(path)
    columns, header_rows = layout.names, layout.header_rows
    if layout.data_width != len(columns):
        raise ValueError(f"{path}: the header has {len(columns)} columns but rows have "
                         f"{layout.data_width}")
    cols = list(pick(columns))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": checked below
            data = _read_csv(path, layout, cols, np.float64, ndmin=2)
    except ValueError:
        raise ValueError(_bad_csv_line(path, layout, cols)) from None
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no data rows")
    check_orientation(path, data.shape[0], len(columns))
    picked = [columns[c] for c in cols]
    return _finite_columns(path, data, list(range(len(cols))), picked, header_rows), picked


def exact_integers(path: str, column: int, values: np.ndarray) -> np.ndarray:
    """The column read again from its text as int64."""
    try:
        exact = _read_csv(path, _csv_header(path), column, np.int64, ndmin=1)
    except (ValueError, OverflowError):  # decimals or exponents: the floats are what there is
        return values
    return exact if exact.shape == values.shape else values
