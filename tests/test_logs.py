"""IMU logs in the formats people record them in (ROS 1 and 2 bags, PX4 ULog, EuRoC / Kalibr
CSV), accelerometers beside gyros, and the estimator configurations written from their fits."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import brute_force_avar, brute_force_avar_with_dropouts

from gyrojax.cli import main

ULOG = "tests/data/px4_sample.ulg"


# ---- PX4 ULog (a real flight log) ----------------------------------------------------------

def _ulog_reference():
    """sensor_combined read by pyulog itself: the independent reading the reader must match."""
    import pyulog

    with open(ULOG, "rb") as f:  # pyulog leaves a file it opens itself open
        d = pyulog.ULog(f, ["sensor_combined"]).data_list[0].data
    return d["timestamp"].astype(np.int64), np.column_stack(
        [d[f"gyro_rad[{i}]"] for i in range(3)] + [d[f"accelerometer_m_s2[{i}]"]
                                                  for i in range(3)]).astype(np.float64)


def test_a_real_px4_ulog_is_read_with_its_channels_rate_and_dropouts(tmp_path, capsys):
    """sensor_combined by default: six IMU channels named gyro_x..accel_z, the rate from the
    microsecond timestamps, each message placed on the sensor's grid. The log's dropouts (its
    intervals of 3 to 16 periods, 51 samples in 8 dropouts) are found at the rows where the
    intervals say so, and its 4.8 ms intervals among the 4.0 ms ones (sensor_combined sums 5 or
    6 samples of the IMU's 1250 Hz) are jitter, not dropouts. --gaps error stops naming the
    longest stretch; by default (auto) the short taus skip the windows that hold a missing
    sample and equal eq. (4) over the other windows on the grid (rtol 1e-9: float64 rounding of
    sums over 10^4 samples); --gaps longest gives the ADEV of that stretch, brute force too."""
    out = tmp_path / "u.json"
    assert main(["allan", ULOG, "--gaps", "error", "--json", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "51 sample(s) of the timestamps' grid are missing, in 8 dropout(s)" in err
    assert "--gaps longest" in err and not out.exists()
    stamps, ref = _ulog_reference()
    dt = np.diff(stamps)
    gap_rows = (np.flatnonzero(dt > 1.5 * np.median(dt)) + 1).tolist()
    assert main(["allan", ULOG, "--taus", "0.008,0.08,0.8,8", "--json", str(out),
                 "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["channels"] == ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]
    assert doc["channel_units"] == ["rad/s"] * 3 + ["m/s^2"] * 3
    assert doc["fs"] == pytest.approx(250.0, rel=0.01)
    clock = doc["clock"]
    assert clock["n_samples"] == stamps.size == 17_070
    assert [g["row"] for g in clock["gaps"]] == gap_rows and len(gap_rows) == 8
    assert clock["missing_samples"] == 51 and doc["missing_samples"] == 51
    assert doc["n_samples"] == clock["grid_samples"] == 17_070 + 51
    assert clock["rows_used"] == [0, 17_070]
    # the grid from the gaps' sample counts: each row after a dropout moves on by its samples
    shift = np.zeros(17_070, np.int64)
    shift[[g["row"] for g in clock["gaps"]]] = [g["samples"] for g in clock["gaps"]]
    grid = np.arange(17_070) + np.cumsum(shift)
    present = np.zeros(grid[-1] + 1, bool)
    present[grid] = True
    placed = np.zeros((grid[-1] + 1, 6))
    placed[grid] = ref
    for j in range(6):
        for k, m in enumerate(doc["m"]):
            if doc["interpolated"][k]:
                continue
            want, _ = brute_force_avar_with_dropouts(placed[:, j], present, doc["fs"], m)
            assert doc["avar"][j][k] == pytest.approx(want, rel=1e-9)
    assert not doc["interpolated"][0] and doc["interpolated"][-1]
    assert main(["allan", ULOG, "--gaps", "longest", "--taus", "0.008,0.08,0.8,8",
                 "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    lo, hi = doc["clock"]["rows_used"]
    assert doc["n_samples"] == hi - lo and hi - lo > 10_000
    for j in range(6):
        for k, m in enumerate(doc["m"]):
            want = brute_force_avar(ref[lo:hi, j], doc["fs"], m)
            assert doc["avar"][j][k] == pytest.approx(want, rel=1e-9)


def test_ulog_topics_and_bad_ulogs_are_named(tmp_path, capsys):
    """--topic picks another message (its own field names); an absent topic lists the log's
    topics with their message counts; a file that is not a ULog, one with corrupt data inside
    and one cut before its data are errors naming the file, with nothing written."""
    from gyrojax._io import load_log

    data, names = load_log(ULOG, topic="vehicle_rates_setpoint")
    assert names[0] == "timestamp" and "roll" in names and data.shape[0] == 6448
    out = tmp_path / "u.json"
    assert main(["allan", ULOG, "--topic", "sensor_gyro", "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no topic sensor_gyro in the log" in err and "sensor_combined (17,070)" in err
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"not a ulog at all")
    assert main(["allan", str(bad), "--json", str(out)]) == 2
    assert "bad.ulg: not a readable ULog file" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.ulg"  # 400 bytes overwritten halfway through
    raw = bytearray(Path(ULOG).read_bytes())
    raw[2_000_000:2_000_400] = b"\xab" * 400
    corrupt.write_bytes(bytes(raw))
    assert main(["allan", str(corrupt), "--json", str(out)]) == 2
    assert "corrupt.ulg: the ULog is corrupt" in capsys.readouterr().err
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(Path(ULOG).read_bytes()[:100])  # the header, no data
    assert main(["allan", str(cut), "--json", str(out)]) == 2
    assert "no topic sensor_combined" in capsys.readouterr().err and not out.exists()


# ---- ROS bags -----------------------------------------------------------------------------

def _imu_messages(n, seed=0, fs=200.0):
    rng = np.random.default_rng(seed)
    t = 1_700_000_000_000_000_000 + np.round(np.arange(n) * 1e9 / fs).astype(np.int64)
    return t, rng.standard_normal((n, 6)) * [1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2] + [
        0, 0, 0, 0, 0, 9.81]


def _write_bag(path, version, topics, other_topics=(), storage="sqlite3", frame_ids=("imu",)):
    """A ROS `version` (1 or 2) bag at `path` with Imu messages {topic: (stamps [ns], (n, 6)
    gyro and accelerometer values)}, written by rosbags; `other_topics` adds a Vector3 topic;
    `storage`: a ROS 2 bag's "sqlite3" (.db3) or "mcap"; `frame_ids` taken in turn."""
    from rosbags.typesys import Stores, get_typestore

    # each ROS's own message definitions: a ROS 1 Header has a seq field, a ROS 2 one none
    store = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    if version == 1:
        from rosbags.rosbag1 import Writer
        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        writer = Writer(path, version=8, storage_plugin=StoragePlugin[storage.upper()])
        serialize = store.serialize_cdr
    writer.open()
    try:
        _write_messages(writer, serialize, store, topics, other_topics, version, frame_ids)
    finally:
        writer.close()


def _write_messages(writer, serialize, store, topics, other_topics, version, frame_ids):
    """`_write_bag`'s messages, through an open `writer`."""
    T = store.types
    Imu, Header, Time = (T["sensor_msgs/msg/Imu"], T["std_msgs/msg/Header"],
                         T["builtin_interfaces/msg/Time"])
    Vec, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    zeros = np.zeros(9)
    for topic, (stamps, values) in topics.items():
        period = np.median(np.diff(stamps)) if len(stamps) > 1 else 0.0
        conn = writer.add_connection(topic, Imu.__msgtype__, typestore=store)
        for k, (ns, v) in enumerate(zip(stamps, values)):
            stamp = Time(sec=int(ns // 10**9), nanosec=int(ns % 10**9))
            frame = frame_ids[k % len(frame_ids)]
            header = (Header(seq=k, stamp=stamp, frame_id=frame) if version == 1
                      else Header(stamp=stamp, frame_id=frame))
            msg = Imu(header=header,
                      orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=zeros,
                      angular_velocity=Vec(x=v[0], y=v[1], z=v[2]),
                      angular_velocity_covariance=zeros,
                      linear_acceleration=Vec(x=v[3], y=v[4], z=v[5]),
                      linear_acceleration_covariance=zeros)
            # received in message order, later and jittered: the reader must not use it
            receive = int(stamps[0]) + round(k * period) + 3_000_000 + 100_000 * (k % 7)
            writer.write(conn, receive, serialize(msg, Imu.__msgtype__))
    for topic in other_topics:
        conn = writer.add_connection(topic, Vec.__msgtype__, typestore=store)
        writer.write(conn, 1_700_000_000_000_000_000,
                     serialize(Vec(x=1.0, y=2.0, z=3.0), Vec.__msgtype__))


@pytest.mark.parametrize(("version", "storage", "n", "frame_ids"), [
    (1, None, 70_000, ("imu",)),  # more messages than one parsing block (65,536)
    (1, None, 3000, ("imu", "imu_link")),  # messages of two lengths: read one by one
    (2, "sqlite3", 3000, ("imu",)), (2, "mcap", 3000, ("imu",))])
def test_a_ros_bag_is_read_back_sample_by_sample(tmp_path, version, storage, n, frame_ids):
    """Bags written with rosbags' own writers (ROS 1 .bag, ROS 2 .db3 and .mcap folders) from
    known values: every header stamp and every value read back exactly, the receive times
    ignored."""
    from gyrojax._io import exact_integer_column, load_log

    stamps, values = _imu_messages(n)
    bag = tmp_path / ("imu.bag" if version == 1 else "imu_bag")
    _write_bag(bag, version, {"/imu0": (stamps, values)}, other_topics=["/other"],
               storage=storage, frame_ids=frame_ids)
    data, names = load_log(bag)
    assert names == ["timestamp", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y",
                     "accel_z"]
    np.testing.assert_array_equal(data[:, 1:], values)
    np.testing.assert_array_equal(exact_integer_column(bag, 0, data[:, 0]), stamps)
    if version == 2:  # the storage file names the bag too
        stored = next(bag.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
        np.testing.assert_array_equal(load_log(stored)[0][:, 1:], values)


@pytest.mark.parametrize("frame_id", ["", "i", "imu", "imu_lnk", "imu_link", "camera_imu_optical"])
def test_the_fixed_offset_imu_layout_matches_rosbags_deserialisation(frame_id):
    """The byte layouts the fast path reads (ROS 1 with a Header seq, ROS 1 from ROS 2 types
    without one, little-endian CDR with its alignment after frame_ids of every length mod 8)
    are found for each, and read every field exactly as rosbags' deserialisers do."""
    from types import SimpleNamespace

    from rosbags.typesys import Stores, get_typestore

    from gyrojax._io.rosbag_log import _at, _layout

    values = [(0.1, -0.2, 0.3, 9.7, -1.5, 0.25), (-1e-3, 2e-3, 7e-4, 0.1, 0.2, 9.81)]
    stamps = [(1_700_000_000, 5), (1_700_000_001, 999_999_999)]
    for store_name, kind in ((Stores.ROS1_NOETIC, "ros1"), (Stores.ROS2_HUMBLE, "ros1"),
                             (Stores.ROS2_HUMBLE, "cdr")):
        store = get_typestore(store_name)
        T = store.types
        Imu, Vec = T["sensor_msgs/msg/Imu"], T["geometry_msgs/msg/Vector3"]
        has_seq = "seq" in T["std_msgs/msg/Header"].__dataclass_fields__
        raws = []
        for (sec, nsec), v in zip(stamps, values):
            stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
            header = T["std_msgs/msg/Header"](
                **({"seq": 7} if has_seq else {}), stamp=stamp, frame_id=frame_id)
            msg = Imu(header=header, orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.full(9, 0.5),
                angular_velocity=Vec(x=v[0], y=v[1], z=v[2]),
                angular_velocity_covariance=np.full(9, 0.5),
                linear_acceleration=Vec(x=v[3], y=v[4], z=v[5]),
                linear_acceleration_covariance=np.full(9, 0.5))
            raws.append(store.serialize_ros1(msg, Imu.__msgtype__) if kind == "ros1"
                        else store.serialize_cdr(msg, Imu.__msgtype__))
        reader = SimpleNamespace(deserialize=store.deserialize_ros1 if kind == "ros1"
                                 else store.deserialize_cdr)
        layout = _layout(reader, SimpleNamespace(msgtype=Imu.__msgtype__), *raws)
        assert layout is not None, (store_name, kind)
        got_stamps, got = _at(np.frombuffer(b"".join(raws), np.uint8).reshape(2, -1), layout)
        assert got_stamps.tolist() == [s * 10**9 + ns for s, ns in stamps]
        assert got.tolist() == [list(v) for v in values]


def test_bag_fit_writes_every_estimator_configuration(tmp_path, capsys):
    """A RealSense-like bag, its gyro (200 Hz) and accelerometer (100 Hz) as Imu messages on
    topics of their own, the other fields zero: `gyrojax fit BAG --topic G,A --kalibr DIR
    --format ... --inflate 10` fits both streams in one run. The Kalibr file holds the four
    fields (10x the largest per-axis value of the JSON, which stays measured, and says so) and
    update_rate (the gyro's; each axis' rate beside it) as plain `key: value` lines, rostopic a
    placeholder naming the topics read; the other formats the same values in their projects'
    names and conventions (VINS-Fusion per sample: x sqrt(rate)); other commands take one
    topic."""
    import jax

    import gyrojax as gj
    from fitting._configs import estimator_config

    n, fs = 40_000, 200.0
    t_gyro, _ = _imu_messages(n, fs=fs)
    t_accel, _ = _imu_messages(n // 2, fs=fs / 2)
    gyro = np.asarray(gj.simulate(jax.random.key(5), gj.NoiseParams(N=np.full(3, 1e-3)), fs, n))
    accel = np.asarray(gj.simulate(jax.random.key(6), gj.NoiseParams(N=np.full(3, 2e-2)),
                                   fs / 2, n // 2)) + [0, 0, 9.81]
    bag = tmp_path / "d435i.bag"
    _write_bag(bag, 1, {"/camera/gyro/sample": (t_gyro, np.column_stack([gyro, 0 * gyro])),
                        "/camera/accel/sample": (t_accel, np.column_stack([0 * accel, accel]))})
    js, cfg = tmp_path / "f.json", tmp_path / "cfg"
    topics = "/camera/gyro/sample,/camera/accel/sample"
    assert main(["fit", str(bag), "--topic", topics, "--json", str(js), "--kalibr", str(cfg),
                 "--format", "kalibr,openvins,vins,orbslam3", "--inflate", "10", "--terms",
                 "N,K", "--quiet"]) == 0
    doc = json.loads(js.read_text())  # the measured values, per axis, never inflated
    assert [(c["topic"], c["name"], c["kind"], c["fs"]) for c in doc["channels"]] == (
        [("/camera/gyro/sample", f"gyro_{a}", "rate", pytest.approx(fs)) for a in "xyz"]
        + [("/camera/accel/sample", f"accel_{a}", "acceleration", pytest.approx(fs / 2))
           for a in "xyz"])
    assert doc["channels"][3]["params"]["N"]["unit"] == "m/s^2/sqrt(Hz)"
    assert doc["channels"][3]["datasheet"]["N"]["unit"] == "m/s/sqrt(h)"
    text = (cfg / "d435i.imu.yaml").read_text()
    kalibr = _key_values(text)
    assert set(kalibr) == {"gyroscope_noise_density", "gyroscope_random_walk",
                           "accelerometer_noise_density", "accelerometer_random_walk",
                           "rostopic", "update_rate"}
    assert float(kalibr["update_rate"]) == fs and kalibr["rostopic"] == "/imu0"
    assert "read from /camera/gyro/sample and /camera/accel/sample" in text
    assert "/camera/accel/sample accel_x: accelerometer_noise_density" in text
    assert "[sampled at 100 Hz]" in text and "[sampled at 200 Hz]" in text
    assert "INFLATED x10 (--inflate)" in text and "K not resolved by this log" in text
    for sensor, axes, n_true in (("gyroscope", doc["channels"][:3], 1e-3),
                                 ("accelerometer", doc["channels"][3:], 2e-2)):
        for field in ("noise_density", "random_walk"):
            each = [c["kalibr"][f"{sensor}_{field}"] for c in axes]
            assert float(kalibr[f"{sensor}_{field}"]) == pytest.approx(10 * max(each), rel=1e-6)
        # the s.e. of one axis' N is 1-1.4% at 20,000-40,000 samples
        assert max(c["kalibr"][f"{sensor}_noise_density"] for c in axes) == pytest.approx(
            n_true, rel=0.05)
        assert all(c["kalibr"]["note"].startswith("K not resolved") for c in axes)  # no K
    chain = (cfg / "d435i.kalibr_imu_chain.yaml").read_text()
    assert chain.startswith("%YAML:1.0\n") and "imu0:" in chain and "T_i_b:" in chain
    assert "  rostopic: /imu0" in chain and "  model: calibrated" in chain
    vins = _key_values((cfg / "d435i.vins_imu.yaml").read_text())
    orb = _key_values((cfg / "d435i.orbslam3_imu.yaml").read_text())
    for short, sensor, orb_n, orb_w in (("gyr", "gyroscope", "IMU.NoiseGyro", "IMU.GyroWalk"),
                                        ("acc", "accelerometer", "IMU.NoiseAcc", "IMU.AccWalk")):
        n_si, w_si = (float(kalibr[f"{sensor}_{k}"]) for k in ("noise_density", "random_walk"))
        assert float(vins[f"{short}_n"]) == pytest.approx(n_si * np.sqrt(fs), rel=1e-6)
        assert float(vins[f"{short}_w"]) == pytest.approx(w_si * np.sqrt(fs), rel=1e-6)
        assert float(orb[orb_n]) == pytest.approx(n_si, rel=1e-6)
        assert float(orb[orb_w]) == pytest.approx(w_si, rel=1e-6)
    assert float(orb["IMU.Frequency"]) == fs
    # one bag topic: its name in the files that take one
    one = {"gyro_x": doc["channels"][0]["kalibr"]}
    assert "\nrostopic: /imu/data\n" in estimator_config("kalibr", "b", one, fs,
                                                          topic="/imu/data")[1]
    assert "\n  rostopic: /imu/data\n" in estimator_config("openvins", "b", one, fs,
                                                            topic="/imu/data")[1]
    for extra, message in ((["--format", "vins"], "give --kalibr DIR"),
                           (["--kalibr", str(cfg), "--inflate", "0"], "--inflate is a factor"),
                           (["--topic", "a,a"], "topics separated by commas, each once")):
        assert main(["fit", str(bag), "--json", str(tmp_path / "g.json"), *extra]) == 2
        assert message in capsys.readouterr().err
    assert main(["allan", str(bag), "--topic", topics, "--json", str(js)]) == 2
    assert "--topic names one topic here" in capsys.readouterr().err


def _key_values(text: str) -> dict:
    """The plain `key: value` lines of a YAML file (comments and nesting aside)."""
    out = {}
    for line in text.splitlines():
        body = line.split("#")[0].strip()
        if ":" in body and not body.startswith(("%", "-")):
            key, _, value = body.partition(":")
            if value.strip():
                out[key.strip()] = value.strip().strip('"')
    return out


def test_bad_bags_are_named_and_nothing_is_written(tmp_path, capsys):
    """Out-of-order stamps stop with the message's index (or, with --sort-stamps, are sorted
    with a count); a wrong topic, a topic that is not Imu, two Imu topics without --topic, an
    empty bag and a truncated one are errors naming the file and topic; --topic on a CSV is
    refused."""
    stamps, values = _imu_messages(2000)
    swapped = stamps.copy()
    swapped[[700, 701]] = swapped[[701, 700]]
    bag = tmp_path / "ooo.bag"
    _write_bag(bag, 1, {"/imu": (swapped, values)}, other_topics=["/vec"])
    out = tmp_path / "a.json"
    assert main(["allan", str(bag), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert "message 702 has" in err and "--sort-stamps" in err and not out.exists()
    assert main(["allan", str(bag), "--sort-stamps", "--json", str(out), "--quiet"]) == 0
    assert "1 timestamp(s) went backwards" in capsys.readouterr().err
    assert json.loads(out.read_text())["clock"]["gaps"] == []
    out.unlink()  # the errors below write nothing
    cases = [
        (["--topic", "/nope"], "no topic '/nope' in the bag; its Imu topics (messages): "
                               "/imu (2,000)"),
        (["--topic", "/vec"], "topic '/vec' holds geometry_msgs/msg/Vector3, not "
                              "sensor_msgs/msg/Imu"),
    ]
    for extra, message in cases:
        assert main(["allan", str(bag), *extra, "--json", str(out)]) == 2
        assert message in capsys.readouterr().err
    empty = tmp_path / "empty.bag"
    _write_bag(empty, 1, {"/imu": (stamps[:0], values[:0])})
    assert main(["allan", str(empty), "--json", str(out)]) == 2
    assert "topic '/imu' has no messages" in capsys.readouterr().err
    two = tmp_path / "two.bag"
    _write_bag(two, 1, {"/imu_a": (stamps, values), "/imu_b": (stamps[:10], values[:10])})
    assert main(["allan", str(two), "--json", str(out)]) == 2
    assert ("2 sensor_msgs/msg/Imu topics, give one with --topic: /imu_a (2,000), /imu_b (10)"
            in capsys.readouterr().err)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    assert main(["allan", str(cut), "--json", str(out)]) == 2
    assert "cut.bag: not a readable ROS bag" in capsys.readouterr().err
    gyro_only = tmp_path / "gyro.bag"  # RealSense's gyro topic: linear_acceleration zero
    _write_bag(gyro_only, 1, {"/camera/gyro/sample": (stamps, values * [1, 1, 1, 0, 0, 0])})
    assert main(["allan", str(gyro_only), "--json", str(out), "--quiet"]) == 0
    assert ("accel_x, accel_y, accel_z are zero in every message" in capsys.readouterr().err
            and json.loads(out.read_text())["channels"] == ["gyro_x", "gyro_y", "gyro_z"])
    out.unlink()
    csv = tmp_path / "g.csv"
    np.savetxt(csv, values[:, :3], delimiter=",", header="gx,gy,gz", comments="")
    assert main(["allan", str(csv), "--rate", "200", "--topic", "/imu", "--json",
                 str(out)]) == 2
    assert "--topic picks a stream of a ROS bag or a PX4 ULog" in capsys.readouterr().err
    assert not out.exists()


def test_a_missing_reader_package_names_the_extra(monkeypatch, tmp_path, capsys):
    """Without pyulog or rosbags installed, reading a ULog or a bag says which extra installs
    the package it needs."""
    import sys

    from gyrojax._io import ulog_log

    other = tmp_path / "x.ulg"
    shutil.copy(ULOG, other)
    bag = tmp_path / "x.bag"
    _write_bag(bag, 1, {"/imu": _imu_messages(10)})
    ulog_log._cache.clear()
    for module, path in (("pyulog", other), ("rosbags.highlevel", bag)):
        with monkeypatch.context() as m:
            m.setitem(sys.modules, module, None)  # `import module` raises ImportError
            assert main(["allan", str(path), "--json", str(tmp_path / "a.json")]) == 2
        assert (f"needs the {module!r} package: pip install 'gyrojax[logs]'"
                in capsys.readouterr().err)


# ---- EuRoC CSV: accelerometer and gyro noise recovered --------------------------------------

def test_a_euroc_csv_gives_the_four_kalibr_values_of_its_simulated_imu(tmp_path):
    """A 6-axis EuRoC CSV (recognised from its header: no --time, --rate or --columns) of
    simulated white noise and random walk with known values, fitted with those candidate
    terms (--terms N,K: the selection among all six is `test_fit`'s, and five times slower).
    The noise densities in the Kalibr file within 3% of the truth (their standard error at
    2^18 samples is about 0.2%); each
    axis' random walk within 3 of its own 68% interval's half-widths in ln (99.7% each, so
    that six axes pass together 98% of seeds), or, where the log does not resolve it, the
    truth below the upper bound written in its place."""
    import jax

    import gyrojax as gj

    n, fs = 1 << 18, 200.0
    truth = {"rate": (1.7e-4, 2e-5), "acceleration": (2e-3, 3e-4)}  # (N, K) [SI]
    gyro = gj.simulate(jax.random.key(11), gj.NoiseParams(N=np.full(3, 1.7e-4),
                                                          K=np.full(3, 2e-5)), fs, n)
    accel = gj.simulate(jax.random.key(12), gj.NoiseParams(N=np.full(3, 2e-3),
                                                           K=np.full(3, 3e-4)), fs, n)
    t = 1403636579758555392 + 5_000_000 * np.arange(n, dtype=np.int64)
    log = tmp_path / "imu0.csv"
    header = ("#timestamp [ns]," + ",".join(f"w_RS_S_{a} [rad s^-1]" for a in "xyz") + ","
              + ",".join(f"a_RS_S_{a} [m s^-2]" for a in "xyz"))
    with open(log, "w") as f:
        f.write(header + "\n")
        values = np.column_stack([np.asarray(gyro), np.asarray(accel) + [0.1, -0.2, 9.81]])
        np.savetxt(f, np.column_stack([t.astype(object), values]), delimiter=",",
                   fmt=["%d"] + ["%.10g"] * 6)
    js, cfg = tmp_path / "f.json", tmp_path / "cfg"
    assert main(["fit", str(log), "--json", str(js), "--kalibr", str(cfg), "--terms", "N,K",
                 "--quiet"]) == 0
    text = (cfg / "imu0.imu.yaml").read_text()
    kalibr = _key_values(text)
    assert float(kalibr["update_rate"]) == fs and "Not inflated" in text
    assert kalibr["rostopic"] == "/imu0" and "the log is not a bag" in text
    assert float(kalibr["gyroscope_noise_density"]) == pytest.approx(1.7e-4, rel=0.03)
    assert float(kalibr["accelerometer_noise_density"]) == pytest.approx(2e-3, rel=0.03)
    for c in json.loads(js.read_text())["channels"]:
        k_true = truth[c["kind"]][1]
        k = c["params"]["K"]
        if k["kept"]:
            half = 0.5 * np.log(k["high"] / k["low"])
            assert abs(np.log(k["value"] / k_true)) < 3 * half, (c["name"], k)
        else:
            walk = next(v for key, v in c["kalibr"].items() if key.endswith("random_walk"))
            assert k_true < walk, (c["name"], walk)


def test_accelerometer_datasheet_and_kalibr_units_are_closed_forms():
    """m/s^2 data: N [m/s/sqrt(s)] x 60 = m/s/sqrt(h); B [m/s^2] / 9.80665e-6 = ug; K
    [m/s^2/sqrt(s)] x 216000 = m/s/h/sqrt(h); the inverse restores them; Kalibr's accelerometer
    fields are the SI values; mg data scale by 9.80665e-3; mixing kinds is an error."""
    from gyrojax import NoiseParams, units

    p = NoiseParams(N=2e-3, B=5e-4, K=3e-4, f0=0.1)
    ds = units.to_datasheet(p, "m/s^2")
    assert float(ds.N) == pytest.approx(0.12) and float(ds.K) == pytest.approx(64.8)
    assert float(ds.B) == pytest.approx(5e-4 / 9.80665e-6)
    back = units.from_datasheet(ds, "m/s^2")
    assert float(back.B) == pytest.approx(5e-4) and float(back.K) == pytest.approx(3e-4)
    assert units.datasheet_units("m/s^2")["B"] == "ug"
    k = units.to_kalibr(units.convert_params(p, "m/s^2", "mg"), "mg")
    assert float(k["accelerometer_noise_density"]) == pytest.approx(2e-3)
    assert float(k["accelerometer_random_walk"]) == pytest.approx(3e-4)
    assert float(units.convert_rate(1.0, "mg", "m/s^2")) == pytest.approx(9.80665e-3)
    with pytest.raises(ValueError, match="cannot convert m/s\\^2 \\(acceleration\\) to deg/s"):
        units.convert_params(p, "m/s^2", "deg/s")

