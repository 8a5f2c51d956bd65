"""`.npy` logs: a numeric (T,) or (T, C) array, columns named col0, col1, ...; read memory-mapped
(the picked columns copied out a block at a time)."""

import numpy as np

from .checks import _finite_columns, check_orientation


def _npy_names(shape) -> list[str]:
    """col0, col1, ...: a (T,) or (T, C) array's columns."""
    return [f"col{i}" for i in range(1 if len(shape) == 1 else int(np.prod(shape[1:])))]


def matches(path: str) -> bool:
    return path.lower().endswith(".npy")


def _mapped(path):
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: not a readable .npy file ({e})") from None


def names(path: str) -> list[str]:
    return _npy_names(_mapped(path).shape)


def read(path: str, pick) -> tuple[np.ndarray, list[str]]:
    data = _mapped(path)
    if data.ndim not in (1, 2) or data.dtype.kind not in "fiu":
        raise ValueError(f"{path}: expected a numeric (T,) or (T, C) array, got "
                         f"shape {data.shape} dtype {data.dtype}")
    if data.size == 0:
        raise ValueError(f"{path}: no data (shape {data.shape})")
    data = data.reshape(data.shape[0], -1)
    columns = _npy_names(data.shape)
    check_orientation(path, *data.shape)
    cols = list(pick(columns))
    return _finite_columns(path, data, cols, columns, 0), [columns[c] for c in cols]


def exact_integers(path: str, column: int, values: np.ndarray) -> np.ndarray:
    """An integer array's own column, as stored."""
    data = _mapped(path)
    if data.dtype.kind not in "iu":
        return values
    column_values = data.reshape(data.shape[0], -1)[:, column]
    return np.asarray(column_values, dtype=np.int64 if data.dtype.kind == "i" or
                      column_values.max() < 2**63 else np.uint64)
