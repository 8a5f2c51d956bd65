"""EuRoC / Kalibr IMU CSVs, recognised from their header alone: EuRoC's (and TUM-VI's)
`#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_x [m s^-2],...` and Kalibr's bagcreater
`timestamp,omega_x,omega_y,omega_z,alpha_x,alpha_y,alpha_z` (nanoseconds, rad/s, m/s^2). The
columns are renamed as every IMU reader names them (`gyrojax._io.imu`); the parsing is
`csv_log`'s."""

import numpy as np

from ..units import header_unit, split_header_unit
from . import csv_log
from .imu import ACCEL, GYRO, TIME, imu_units

_EUROC = {**{f"w_RS_S_{a}": g for a, g in zip("xyz", GYRO)},
          **{f"a_RS_S_{a}": g for a, g in zip("xyz", ACCEL)}}
_KALIBR = {**{f"omega_{a}": g for a, g in zip("xyz", GYRO)},
           **{f"alpha_{a}": g for a, g in zip("xyz", ACCEL)}}


def _bare(name: str) -> str:
    return split_header_unit(name)[0]  # '#timestamp [ns]' -> 'timestamp'


def _renaming(path) -> dict | None:
    """Original header name -> IMU name, where the header is EuRoC's or Kalibr's; else None."""
    if path.lower().endswith((".npy", ".npz", ".ulg", ".bag", ".db3", ".mcap")):
        return None
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            first = f.readline(4096)
    except (OSError, IsADirectoryError):
        return None
    cells = [c.strip() for c in first.strip().split(",")]
    bare = [_bare(c) for c in cells]
    if not bare or bare[0] != TIME:
        return None
    for table in (_EUROC, _KALIBR):
        if set(GYRO) <= {table.get(b) for b in bare}:
            return {c: (TIME if b == TIME else table.get(b, c)) for c, b in zip(cells, bare)}
    return None


def matches(path: str) -> bool:
    return _renaming(path) is not None


def names(path: str) -> list[str]:
    renaming = _renaming(path)
    return [renaming.get(n, n) for n in csv_log.names(path)]


def units(path: str) -> dict:
    """The (kind, unit) of each column: as its header's brackets give it ('[rad s^-1]'), else
    as the format defines it (Kalibr's header has no brackets)."""
    renaming = _renaming(path)
    defined = imu_units(renaming.values(), "ns")
    return {renaming[n]: header_unit(n) or defined[renaming[n]]
            for n in csv_log.names(path) if renaming.get(n) in defined}


def time_column(path: str) -> str:
    return TIME


def read(path: str, pick) -> tuple[np.ndarray, list[str]]:
    renaming = _renaming(path)
    data, picked = csv_log.read(path, lambda original: pick([renaming.get(n, n)
                                                              for n in original]))
    return data, [renaming.get(n, n) for n in picked]


def exact_integers(path: str, column: int, values: np.ndarray) -> np.ndarray:
    return csv_log.exact_integers(path, column, values)


def aliases(path: str) -> dict:
    """The header's own names (whole, and without their unit) for the renamed columns, so
    that --columns w_RS_S_x and --time '#timestamp [ns]' work as they did on the raw CSV."""
    out = {}
    for original, name in _renaming(path).items():
        out[original] = name
        out[_bare(original)] = name
    return {k: v for k, v in out.items() if k != v}
