"""A ROS bag to a fitted Kalibr file: `gyrojax fit BAG --kalibr DIR` on 4.7 M Imu messages.

The peer is allan_variance_ros, the ROS node users run on bags: 727 s for 4.73 M samples
(its README's figure, `../shared/REFERENCE.md`); it needs a ROS install, so it is quoted, not
run. Here: a ROS 1 bag of a simulated static IMU (400 Hz, gyro N 1.7e-4 rad/s/sqrt(Hz), K
2e-5 rad/s^2/sqrt(Hz); accelerometer N 2e-3 m/s^2/sqrt(Hz), K 3e-4 m/s^3/sqrt(Hz)) written
with rosbags (ROS 1 Noetic message definitions, header.stamp on the sensor's grid, receive
times later), then the whole command timed in a fresh process: reading the bag, the six
Allan deviations, the six fits and the YAML. Prints the stages, the peak memory and the
ratio to the peer's 727 s; checks the Kalibr values against the truth.

Usage: python benchmarks/bench_bag.py [--messages N] [--keep DIR] [--record]
"""

import argparse
import datetime
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PEER_SECONDS = 727.0  # allan_variance_ros, 4.73 M samples (REFERENCE.md)
TRUTH = {"gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2e-5,
         "accelerometer_noise_density": 2e-3, "accelerometer_random_walk": 3e-4}


def write_bag(path: Path, n: int, fs: float = 400.0) -> None:
    """A ROS 1 bag of `n` Imu messages: one message serialised by rosbags as a template, the
    stamps and values of all of them set in its bytes by numpy (a Python loop that serialised
    each would take the benchmark's whole time)."""
    import jax
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    import gyrojax as gj

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    Imu = T["sensor_msgs/msg/Imu"]
    zeros = np.zeros(9)
    vec = T["geometry_msgs/msg/Vector3"]
    template = Imu(header=T["std_msgs/msg/Header"](
        seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="imu_link"),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=zeros, angular_velocity=vec(x=0.0, y=0.0, z=0.0),
        angular_velocity_covariance=zeros, linear_acceleration=vec(x=0.0, y=0.0, z=0.0),
        linear_acceleration_covariance=zeros)
    raw = np.frombuffer(store.serialize_ros1(template, Imu.__msgtype__), np.uint8)
    body = 16 + 8  # seq, stamp, frame_id length, then "imu_link"
    gyro = gj.NoiseParams(N=np.full(3, TRUTH["gyroscope_noise_density"]),
                          K=np.full(3, TRUTH["gyroscope_random_walk"]))
    accel = gj.NoiseParams(N=np.full(3, TRUTH["accelerometer_noise_density"]),
                           K=np.full(3, TRUTH["accelerometer_random_walk"]))
    stamps = 1_700_000_000_000_000_000 + np.round(np.arange(n) * 1e9 / fs).astype(np.int64)
    w_all = np.asarray(gj.simulate(jax.random.key(0), gyro, fs, n))
    a_all = np.asarray(gj.simulate(jax.random.key(1), accel, fs, n)) + [0, 0, 9.81]
    block = 1 << 20
    with Writer(path) as writer:
        conn = writer.add_connection("/imu0", Imu.__msgtype__, typestore=store)
        for lo in range(0, n, block):
            m = min(block, n - lo)
            msgs = np.tile(raw, (m, 1))
            msgs[:, 0:4] = np.arange(lo, lo + m, dtype="<u4").view(np.uint8).reshape(m, 4)
            sec, nsec = stamps[lo:lo + m] // 10**9, stamps[lo:lo + m] % 10**9
            msgs[:, 4:8] = sec.astype("<u4").view(np.uint8).reshape(m, 4)
            msgs[:, 8:12] = nsec.astype("<u4").view(np.uint8).reshape(m, 4)
            w, a = w_all[lo:lo + m], a_all[lo:lo + m]
            msgs[:, body + 104:body + 128] = w.astype("<f8").view(np.uint8).reshape(m, 24)
            msgs[:, body + 200:body + 224] = a.astype("<f8").view(np.uint8).reshape(m, 24)
            for k in range(m):
                writer.write(conn, int(stamps[lo + k]) + 2_000_000, msgs[k].tobytes())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=4_730_000)
    ap.add_argument("--keep", help="folder to keep the bag and outputs in")
    ap.add_argument("--record", action="store_true", help="append to benchmarks/RESULTS.md")
    args = ap.parse_args()
    work = Path(args.keep or tempfile.mkdtemp(prefix="bench_bag_"))
    work.mkdir(parents=True, exist_ok=True)
    bag = work / "static.bag"
    if not bag.exists():
        t0 = time.perf_counter()
        write_bag(bag, args.messages)
        print(f"wrote {bag} ({bag.stat().st_size / 2**20:.0f} MiB, {args.messages:,} messages) "
              f"in {time.perf_counter() - t0:.0f} s", flush=True)
    cmd = [sys.executable, "-m", "gyrojax", "fit", str(bag), "--json", str(work / "fit.json"),
           "--kalibr", str(work / "kalibr")]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**10  # MiB (Linux: KiB)
    if done.returncode != 0:
        print(done.stderr)
        return 1
    stages = [line for line in done.stderr.splitlines() if line.startswith("[")]
    text = (work / "kalibr" / "static.imu.yaml").read_text()
    values = {line.split(":")[0]: float(line.split(":")[1].split("#")[0])
              for line in text.splitlines() if line.split(":")[0] in TRUTH}
    rows = [f"| {k} | {TRUTH[k]:.3g} | {v:.4g} | {v / TRUTH[k]:.3f} |" for k, v in values.items()]
    report = "\n".join([
        f"bench_bag ({datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores): "
        f"`gyrojax fit` on a ROS 1 bag of {args.messages:,} Imu messages",
        "", "| | gyrojax | allan_variance_ros (quoted) | ratio |", "|---|---|---|---|",
        f"| bag -> fitted YAML, 6 channels | {wall:.1f} s | {PEER_SECONDS:.0f} s | "
        f"{PEER_SECONDS / wall:.1f}x faster |",
        f"| peak memory of the command | {peak:.0f} MiB | | |",
        "", "| Kalibr field | truth | fitted (largest of 3 axes) | ratio |",
        "|---|---|---|---|", *rows, "", "stages:", *[f"    {s[-150:]}" for s in stages]])
    print(report)
    off = {k: v / TRUTH[k] for k, v in values.items() if not 0.8 < v / TRUTH[k] < 1.25}
    if len(values) != len(TRUTH) or off:  # 3.3 h of 400 Hz: each within a few percent
        print(f"FAILED: Kalibr values missing or off the truth: {off}")
        return 1
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write("\n" + report + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
