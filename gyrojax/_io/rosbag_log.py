"""ROS 1 bags (`.bag`) and ROS 2 bags (a folder with `metadata.yaml` and its `.db3` or `.mcap`
files, or one of those files), through `rosbags`: no ROS install, no replaying the bag live.
The `sensor_msgs/msg/Imu` messages of one topic (`--topic`; without it the bag's only Imu
topic) become the columns `timestamp` [ns], `gyro_x..z` (angular_velocity) [rad/s] and
`accel_x..z` (linear_acceleration) [m/s^2]. The times are the messages' `header.stamp`, the
sensor driver's time of the sample, never the time the recorder received the message: that
one carries the transport's delays and batching, which read as jitter and gaps the sensor
never had. The messages are read in the bag's order; stamps that go backwards are reported
(or sorted on request) by the command that uses them, never dropped."""

import atexit
import os
from pathlib import Path

import numpy as np

from .imu import ACCEL, GYRO, TIME, imu_units, optional

IMU_TYPE = "sensor_msgs/msg/Imu"
NAMES = [TIME, *GYRO, *ACCEL]
_cache: dict = {}  # (path, topic, mtime) -> (data, stamps) of the last bag read
_PROGRESS_EVERY = 1 << 16  # messages between progress reports


def _bag_path(path: str) -> Path:
    """What rosbags opens: a ROS 1 .bag file, or a ROS 2 bag's folder."""
    p = Path(path)
    if p.suffix.lower() in (".db3", ".mcap"):
        if not (p.parent / "metadata.yaml").exists():
            raise ValueError(f"{path}: a ROS 2 bag is read from its folder, with its "
                             "metadata.yaml; that file is not beside it")
        return p.parent
    return p


def matches(path: str) -> bool:
    p = Path(path)
    return (p.suffix.lower() in (".bag", ".db3", ".mcap")
            or (p.is_dir() and (p / "metadata.yaml").exists()))


def _reader(path: str):
    highlevel = optional("rosbags.highlevel", "ROS bags")
    typesys = optional("rosbags.typesys", "ROS bags")
    store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)  # ROS 2 bags without msgdefs
    try:
        reader = highlevel.AnyReader([_bag_path(path)], default_typestore=store)
        reader.open()  # here, not in `with`: its errors are the file's
    except ValueError:
        raise
    except Exception as e:  # rosbags' ReaderError and the storage's own
        raise ValueError(f"{path}: not a readable ROS bag ({type(e).__name__}: {e})") from None
    return reader


# Opening a ROS 1 bag reads its whole index (7-10 s for 4.7 M messages), so one bag is held
# open from the topic check (`names`) to the read, and the topic it resolved to is kept.
_held: dict = {}  # (path, mtime) -> an open AnyReader
_resolved: dict = {}  # (path, topic, mtime) -> the Imu topic read


def _key(path: str, *rest):
    """A cache key that changes when the bag does (a ROS 2 folder's files included)."""
    p = Path(path)
    files = [p, *p.iterdir()] if p.is_dir() else [p]
    return (path, *rest, max(os.path.getmtime(f) for f in files))


def _held_reader(path: str):
    key = _key(path)
    if key not in _held:
        close_held()
        _held[key] = _reader(path)
    return _held[key]


def close_held() -> None:
    """Close the bag held open (after its read, and at exit)."""
    while _held:
        _held.popitem()[1].close()


atexit.register(close_held)


def _resolve(path: str, topic: str | None):
    """The Imu topic read (`_topic_connections`) and its connections, the bag held open."""
    name, connections = _topic_connections(path, _held_reader(path), topic)
    _resolved[_key(path, topic)] = name
    return name, connections


def _topic_connections(path: str, reader, topic: str | None):
    """The connections of the Imu topic `topic`, or of the bag's only Imu topic."""
    by_topic: dict = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    count = lambda t: sum(c.msgcount for c in by_topic[t])  # noqa: E731
    imu = [t for t in by_topic if all(c.msgtype == IMU_TYPE for c in by_topic[t])]
    listing = lambda ts: ", ".join(f"{t} ({count(t):,})" for t in ts)  # noqa: E731
    if topic is None:
        if len(imu) == 1:
            topic = imu[0]
        elif not imu:
            raise ValueError(f"{path}: no {IMU_TYPE} topic; the bag's topics: " + (", ".join(
                f"{t} ({by_topic[t][0].msgtype})" for t in sorted(by_topic)) or "none"))
        else:
            raise ValueError(f"{path}: {len(imu)} {IMU_TYPE} topics, give one with --topic: "
                             f"{listing(sorted(imu))} (messages)")
    if topic not in by_topic:
        raise ValueError(f"{path}: no topic {topic!r} in the bag; its Imu topics (messages): "
                         f"{listing(sorted(imu)) or 'none'}")
    if topic not in imu:
        raise ValueError(f"{path}: topic {topic!r} holds {by_topic[topic][0].msgtype}, not "
                         f"{IMU_TYPE}")
    if count(topic) == 0:
        raise ValueError(f"{path}: topic {topic!r} has no messages")
    return topic, by_topic[topic]


def _load(path: str, topic: str | None, progress=None):
    """The topic's columns as float64 (T, 7) data (`NAMES`) and int64 stamps [ns]."""
    key = _key(path, topic)
    if key in _cache:
        return _cache[key]
    try:
        name, connections = _resolve(path, topic)
        reader = _held_reader(path)
        total = sum(c.msgcount for c in connections)
        stamps = np.empty(total, np.int64)
        data = np.empty((total, len(NAMES)))
        k, block, start = -1, [], 0
        try:
            for k, (connection, _, raw) in enumerate(reader.messages(connections=connections)):
                block.append(raw)
                if len(block) == _PROGRESS_EVERY:
                    _parse_block(path, name, reader, connection, block, stamps, data, start)
                    start, block = start + len(block), []
                    if progress is not None:
                        progress(start / total)
            if block:
                _parse_block(path, name, reader, connection, block, stamps, data, start)
        except ValueError:
            raise
        except Exception as e:  # the bag's own reading: after message k + 1
            raise ValueError(f"{path}: topic {name!r}, message {k + 2:,} of {total:,} cannot "
                             f"be read ({type(e).__name__}: {e}); the bag is truncated or "
                             "corrupt") from None
    finally:
        close_held()
    if k + 1 != total:
        raise ValueError(f"{path}: topic {name!r} holds {k + 1:,} messages where the bag's "
                         f"index counts {total:,}; the bag is truncated or corrupt")
    if progress is not None:
        progress(1.0)
    data[:, 0] = stamps
    _cache.clear()
    _cache[key] = data, stamps
    return _cache[key]


def _parse_block(path, topic, reader, connection, raws, stamps, data, start) -> None:
    """Messages `raws` into rows start.. of `stamps` and `data`. Imu messages of one length
    have their fields at fixed offsets: read as one array of bytes (23 us a message less than
    deserialising each: 4.7 M messages in seconds instead of minutes), the offsets checked
    against rosbags' own reading of the block's first and last messages; otherwise one
    message at a time by rosbags."""
    rows = slice(start, start + len(raws))
    layout = None
    if all(len(r) == len(raws[0]) for r in raws):
        layout = _layout(reader, connection, raws[0], raws[-1])
    if layout is not None:  # the checks above read the first and last messages already
        buf = np.frombuffer(b"".join(raws), np.uint8).reshape(len(raws), -1)
        stamps[rows], values = _at(buf, layout)
        data[rows, 1:] = values
        return
    for k, raw in enumerate(raws, start=start):
        try:
            stamps[k], data[k, 1:] = _deserialized(reader, connection, raw)
        except Exception as e:
            raise ValueError(f"{path}: topic {topic!r}, message {k + 1:,} cannot be read "
                             f"({type(e).__name__}: {e}); the bag is corrupt") from None


def _deserialized(reader, connection, raw) -> tuple[int, tuple]:
    m = reader.deserialize(raw, connection.msgtype)
    s, w, a = m.header.stamp, m.angular_velocity, m.linear_acceleration
    return s.sec * 1_000_000_000 + s.nanosec, (w.x, w.y, w.z, a.x, a.y, a.z)


def _at(buf, layout):
    """Stamps [ns] and (n, 6) values of messages (rows of `buf`) laid out as `layout`."""
    stamp, sec_type, vectors = layout
    sec = buf[:, stamp:stamp + 4].copy().view(sec_type)[:, 0]
    nsec = buf[:, stamp + 4:stamp + 8].copy().view("<u4")[:, 0]
    values = np.concatenate([buf[:, at:at + 24].copy().view("<f8") for at in vectors], axis=1)
    return sec.astype(np.int64) * 1_000_000_000 + nsec, values


def _layout(reader, connection, first: bytes, last: bytes):
    """(offset of header.stamp, the type of its seconds, (offset of angular_velocity, of
    linear_acceleration)) of a serialised Imu message, where one of the layouts below reads
    `first` and `last` exactly as rosbags does; None otherwise. ROS 1: [seq,] stamp of uint32s,
    frame_id, then packed float64s (a ROS 1 Header has seq; bags written from ROS 2 types have
    none). CDR (little-endian): a 4-byte encapsulation header, stamp with int32 seconds,
    frame_id, float64s aligned to 8 from the body's start. After the frame_id: orientation (4
    float64) and its covariance (9), angular_velocity (3) and its covariance (9), then
    linear_acceleration."""
    if connection.msgtype != IMU_TYPE:
        return None
    candidates = []
    for stamp in (4, 0):  # ROS 1 with seq, without
        body = stamp + 12 + int.from_bytes(first[stamp + 8:stamp + 12], "little")
        candidates.append((stamp, "<u4", (body + 104, body + 200)))
    if first[:2] == b"\x00\x01":  # CDR_LE
        body = -(-(12 + int.from_bytes(first[12:16], "little")) // 8) * 8
        candidates.append((4, "<i4", (4 + body + 104, 4 + body + 200)))
    want = [_deserialized(reader, connection, raw) for raw in (first, last)]
    buf = np.frombuffer(b"".join((first, last)), np.uint8).reshape(2, -1)
    for layout in candidates:
        if layout[2][1] + 24 > buf.shape[1]:
            continue
        got_stamps, got = _at(buf, layout)
        if all(got_stamps[i] == want[i][0] and tuple(got[i]) == want[i][1] for i in (0, 1)):
            return layout
    return None


def names(path: str, topic: str | None = None) -> list[str]:
    _resolve(path, topic)  # the topic is checked before any work
    return list(NAMES)


def units(path: str, topic: str | None = None) -> dict:
    return imu_units(NAMES, "ns")


def time_column(path: str, topic: str | None = None) -> str:
    return TIME


def read(path: str, pick, topic: str | None = None, progress=None):
    from .checks import _finite_columns

    cols = list(pick(list(NAMES)))
    data, _ = _load(path, topic, progress)
    out = _finite_columns(path, data, cols, NAMES, 0, rows="message")
    return (out.copy() if out is data else out), [NAMES[c] for c in cols]  # never the cache


def exact_integers(path: str, column: int, values: np.ndarray, topic: str | None = None):
    return _load(path, topic)[1] if NAMES[column] == TIME else values


def stream_name(path: str, topic: str | None = None) -> str:
    key = _key(path, topic)
    return _resolved[key] if key in _resolved else _resolve(path, topic)[0]


def row_noun(path: str) -> str:
    return "message"
