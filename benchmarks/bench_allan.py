"""Overlapping Allan variance of a paper-length log (2.4e7 samples): gyrojax vs the peers.

Runs in one process on the same data and the same taus:
- gyrojax `allan_variance` (warm: compiled once outside the timing; the cold first call is
  reported too),
- allantools `oadev` on allantools' octave grid (24 taus),
- allan-variance `compute_avar` on its default log grid (93 taus),
- numpy `sum` over the log: one read of the data, the bandwidth floor of a pass per tau;
- a two-axis log: gyrojax in one call against allantools axis by axis, and gyrojax out of core
  (the same log as a .npy read in chunks) against in memory.

Prints a table with ratios; `--record` appends it to benchmarks/RESULTS.md.
Usage: python benchmarks/bench_allan.py [--samples N] [--repeats R] [--record]
"""

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_PEAK_SCRIPT = """
import numpy as np, gyrojax as gj
x = np.random.default_rng(0).standard_normal({n})
gj.allan_variance(x[:4096], 1000.0, "octave")  # compile outside
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) * 1024
base = hwm()
gj.allan_variance(x, 1000.0, "octave")
print(hwm() - base)
"""


def peak_memory_growth(n: int) -> int:
    """Peak resident memory added by one call, measured in a fresh process."""
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT.format(n=n)], capture_output=True,
                         text=True, check=True)
    return int(out.stdout.split()[-1])


def best(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=24_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()

    import jax

    import gyrojax as gj

    fs, n = 1000.0, args.samples
    p = gj.NoiseParams(N=1.3e-4, K=2.2e-7)  # AM-GYRO V02 X axis scale, deg/s
    x = np.asarray(gj.simulate(jax.random.key(0), p, fs, n)) + 0.35
    rows = []

    # numpy one-pass floor
    t_sum, _ = best(lambda: x.sum(), args.repeats)

    # gyrojax first (peak memory measured before the peers allocate anything)
    octave_m = 2 ** np.arange(int(np.log2((n - 1) // 2)) + 1)
    octave_tau = octave_m / fs
    t0 = time.perf_counter()
    gj.allan_variance(x, fs, octave_tau)
    t_cold = time.perf_counter() - t0
    peak = peak_memory_growth(n)
    t_ours_oct, ours_oct = best(lambda: gj.allan_variance(x, fs, octave_tau), args.repeats)

    import allan_variance
    import allantools

    t_at, (at_tau, at_adev, _, _) = best(
        lambda: allantools.oadev(x, rate=fs, data_type="freq", taus=octave_tau), 1)
    assert np.allclose(at_tau, octave_tau)
    err_at = float(np.max(np.abs(np.asarray(ours_oct.adev) / at_adev - 1)))

    t_av, (av_tau, av_avar) = best(lambda: allan_variance.compute_avar(x, 1 / fs), 1)
    t_ours_log, ours_log = best(lambda: gj.allan_variance(x, fs, av_tau), args.repeats)
    # allan-variance sums T - 2m terms (no theta_0 = 0) and keeps the mean: a relative
    # difference of order m / T is expected, not rounding.
    err_av = float(np.median(np.abs(np.asarray(ours_log.avar) / av_avar - 1)))

    n_oct, n_log = len(octave_tau), len(av_tau)
    rows.append(("allantools oadev", n_oct, t_at, t_ours_oct))
    rows.append(("allan-variance compute_avar", n_log, t_av, t_ours_log))

    # A two-axis log: gyrojax in one call (the kernel reads the phase channel-major), the peer
    # axis by axis (best of the repeats: the first call compiles); then the same log read out
    # of core from a .npy.
    x2 = np.column_stack([x, np.asarray(gj.simulate(jax.random.key(1), p, fs, n)) - 0.2])
    t_two, two = best(lambda: gj.allan_variance(x2, fs, octave_tau), args.repeats)
    t_at2, at2 = best(lambda: [allantools.oadev(x2[:, c], rate=fs, data_type="freq",
                                                taus=octave_tau)[1] for c in range(2)], 1)
    err_two = float(np.max(np.abs(np.asarray(two.adev) / np.column_stack(at2) - 1)))
    rows.append(("allantools oadev, 2 axes (one call per axis)", n_oct, t_at2, t_two))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "log2.npy")
        np.save(path, x2)
        t_ooc, ooc = best(lambda: gj.allan_variance(path, fs, octave_tau, chunk_size=1 << 20),
                          max(1, args.repeats // 2))
    err_ooc = float(np.max(np.abs(np.asarray(ooc.avar) / np.asarray(two.avar) - 1)))

    machine = f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"
    lines = [
        f"### bench_allan.py: {n:,} samples, {datetime.date.today()}, {machine}, "
        f"jax {jax.__version__}",
        "",
        "| taus | peer | peer [s] | gyrojax [s] | speed-up | gyrojax ms/tau | "
        "floor: one read per tau [s] | gyrojax / floor |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, k, t_peer, t_ours in rows:
        floor = k * t_sum * (2 if "2 axes" in name else 1)
        lines.append(f"| {k} | {name} | {t_peer:.2f} | {t_ours:.3f} | {t_peer / t_ours:.1f}x | "
                     f"{1e3 * t_ours / k:.1f} | {floor:.3f} | {t_ours / floor:.2f} |")
    lines += [
        "",
        f"- numpy one pass (sum of {n:,} float64): {1e3 * t_sum:.1f} ms",
        f"- gyrojax cold first call, octave grid (includes compilation): {t_cold:.2f} s",
        f"- gyrojax peak memory added by one call (fresh process): {peak / 2**20:.0f} MiB, "
        f"for a {x.nbytes / 2**20:.0f} MiB log (the float64 phase buffer is one log's worth)",
        f"- agreement: max |ADEV/allantools - 1| = {err_at:.1e} (2 axes: {err_two:.1e}); "
        f"median |AVAR/allan-variance - 1| = {err_av:.1e} (allan-variance drops the first term)",
        f"- the 2-axis log out of core (a .npy read in chunks of 2^20 samples, octave grid): "
        f"{t_ooc:.2f} s against {t_two:.2f} s in memory ({t_ooc / t_two:.1f}x), AVAR equal to "
        f"{err_ooc:.0e}",
        f"- timings: best of {args.repeats} for gyrojax, one run for each peer",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.record:
        path = Path(__file__).with_name("RESULTS.md")
        with open(path, "a") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
