"""PX4 ULog files (`.ulg`), through `pyulog`. `--topic` picks the message: `sensor_combined`
by default (`gyro_rad[0..2]` as gyro_x..z [rad/s], `accelerometer_m_s2[0..2]` as
accel_x..z [m/s^2]), `sensor_gyro` (x, y, z as gyro_x..z) and `sensor_accel` (as accel_x..z),
and any other message with its own field names; `name:k` picks instance k of a multi-instance
message (`sensor_gyro:1`). Times are the message's `timestamp_sample` where it has one (the
sensor's own sampling time), else `timestamp`, both in microseconds since boot.

sensor_combined's accelerometer is sampled `accelerometer_timestamp_relative` us from the
gyro: both are read on the gyro's times, which moves the accelerometer's samples by that
offset, a constant of a few us that no Allan variance sees. A log cut short (the vehicle lost
power) is read as far as it goes, as pyulog reads it: its samples are whole, only fewer; one
with corrupt data inside is an error."""

import os

import numpy as np

from .imu import ACCEL, GYRO, TIME, imu_units, optional

DEFAULT_TOPIC = "sensor_combined"
_RENAME = {
    "sensor_combined": {**{f"gyro_rad[{i}]": g for i, g in enumerate(GYRO)},
                        **{f"accelerometer_m_s2[{i}]": a for i, a in enumerate(ACCEL)}},
    "sensor_gyro": dict(zip("xyz", GYRO)),
    "sensor_accel": dict(zip("xyz", ACCEL)),
}
_cache: dict = {}  # (path, topic, mtime) -> (names, data, stamps) of the last file read


def matches(path: str) -> bool:
    return path.lower().endswith(".ulg")


def _split_topic(topic: str | None) -> tuple[str, int]:
    name, _, instance = (topic or DEFAULT_TOPIC).partition(":")
    if instance and not instance.isdigit():
        raise ValueError(f"--topic {topic!r}: a multi-instance suffix is a number "
                         "(sensor_gyro:1)")
    return name, int(instance or 0)


def _load(path: str, topic: str | None):
    """The topic's columns as (names, float64 (T, C) data, int64 stamps [us])."""
    key = (path, topic, os.path.getmtime(path))
    if key in _cache:
        return _cache[key]
    pyulog = optional("pyulog", ".ulg files")
    name, instance = _split_topic(topic)
    found = _topics(pyulog, path, [name])
    if (name, instance) not in found:
        found = _topics(pyulog, path, None)  # every topic, to list them
        listed = ", ".join(f"{n}{':' + str(i) if i else ''} ({len(d.data['timestamp']):,})"
                           for (n, i), d in sorted(found.items()))
        raise ValueError(f"{path}: no topic {name}{':' + str(instance) if instance else ''}"
                         f" in the log; its topics (messages): {listed or 'none'}")
    fields = found[(name, instance)].data
    stamp_field = "timestamp_sample" if "timestamp_sample" in fields else "timestamp"
    stamps = np.asarray(fields[stamp_field], dtype=np.int64)
    if stamps.size == 0:
        raise ValueError(f"{path}: topic {topic or DEFAULT_TOPIC} has no messages")
    rename = _RENAME.get(name, {})
    kept = [f for f in fields if f not in ("timestamp", "timestamp_sample")
            and np.asarray(fields[f]).dtype.kind in "fiu"]
    if name in _RENAME:  # the IMU fields only, in IMU order
        kept = [f for f in rename if f in fields]
    names = [TIME] + [rename.get(f, f) for f in kept]
    data = np.empty((stamps.size, len(names)))
    data[:, 0] = stamps
    for j, f in enumerate(kept, start=1):
        data[:, j] = fields[f]
    _cache.clear()
    _cache[key] = names, data, stamps
    return _cache[key]


def _topics(pyulog, path: str, which) -> dict:
    """The log's messages `which` (None: all) by (name, instance)."""
    try:
        with open(path, "rb") as f:  # ours to close: pyulog leaves a file it opened open
            log = pyulog.ULog(f, which)
    except OSError:
        raise
    except Exception as e:  # pyulog raises its own and struct's errors on a corrupt file
        raise ValueError(f"{path}: not a readable ULog file ({e})") from None
    if getattr(log, "file_corruption", False):  # pyulog skipped bytes it could not parse
        raise ValueError(f"{path}: the ULog is corrupt (pyulog found data it could not parse "
                         "and skipped it); samples may be missing without a gap in the stamps")
    return {(d.name, d.multi_id): d for d in log.data_list}


def names(path: str, topic: str | None = None) -> list[str]:
    return _load(path, topic)[0]


def units(path: str, topic: str | None = None) -> dict:
    return imu_units(names(path, topic), "us")


def time_column(path: str, topic: str | None = None) -> str:
    return TIME


def read(path: str, pick, topic: str | None = None) -> tuple[np.ndarray, list[str]]:
    from .checks import _finite_columns

    columns, data, _ = _load(path, topic)
    cols = list(pick(columns))
    out = _finite_columns(path, data, cols, columns, 0, rows="message")
    return (out.copy() if out is data else out), [columns[c] for c in cols]  # never the cache


def exact_integers(path: str, column: int, values: np.ndarray, topic: str | None = None):
    columns, _, stamps = _load(path, topic)
    return stamps if columns[column] == TIME else values


def row_noun(path: str) -> str:
    return "message"
