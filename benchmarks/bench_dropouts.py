"""Host-stamped logs with dropouts: the sample grid under the stamps and the Allan variance
over the samples that are there.

A simulated static gyro (1 kHz; N 0.01 deg/s/sqrt(Hz), B 2e-3 deg/s with f0 0.05 Hz, K 2e-4
deg/s/sqrt(s)) is stamped as a host stamps it: 2% white jitter on every stamp, 5% of the stamps
read late by up to 0.7 period or early by up to 0.3, the sensor's clock 100 ppm fast, and
dropouts: single samples (0.3%), bursts of 2-10 samples, and one stretch where every 17th
sample is lost (periodic dropouts, 6% of it). Measured:

- `sample_clock`: its time, and whether every message gets its true grid index (the count of
  messages placed wrong, and of missing samples found against the truth).
- The Allan deviation of the log with dropouts against that of the same log with none (every
  sample kept, the reference): `skip` (windows without a missing sample), `interpolate`,
  `auto`, `--gaps longest` (the longest stretch without a dropout), and what a tool that
  ignores the stamps computes (the messages as if consecutive, the incumbents' way). Per
  method: the median and largest |ln(ADEV / reference ADEV)| over the taus, and the taus it
  keeps; the time against the plain kernel on the gap-free log.
- Out of core: the messages as a `.npy` on disk, placed on the grid chunk by chunk
  (`allan_variance(path, grid=clock.grid)`, `auto`), beside the out-of-core run of the
  gap-free log, and its largest relative difference from the in-memory `auto`.

Usage: python benchmarks/bench_dropouts.py [--samples N] [--plot PNG] [--record]
"""

import argparse
import datetime
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def stamps_with_dropouts(n, fs, rng):
    """(stamps [s] of the messages, their true grid indices): the module docstring's log."""
    present = np.ones(n, bool)
    present[rng.choice(np.arange(10, n - 10), int(0.003 * n), replace=False)] = False
    for start in rng.choice(np.arange(10, n - 20), max(n // 100_000, 1), replace=False):
        present[start:start + rng.integers(2, 11)] = False
    lo = n // 3
    present[lo:lo + n // 20:17] = False  # every 17th sample over 5% of the log
    grid = np.flatnonzero(present)
    e = rng.normal(0.0, 0.02, grid.size)
    odd = rng.random(grid.size) < 0.05
    e[odd] += rng.uniform(-0.3, 0.7, odd.sum())
    return (grid + e) / (fs * (1.0 + 100e-6)), grid


def median_max_log(adev, ref):
    r = np.abs(np.log(adev / ref))
    return float(np.median(r)), float(r.max())


def plot(path, t, clock, fs, ref, curves):
    """Two panels: the stamp intervals around the first dropouts (jitter beside dropouts), and
    each method's ADEV over the gap-free log's, per tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 7), constrained_layout=True)
    row = clock.gap_rows[min(3, len(clock.gap_rows) - 1)]
    lo, hi = max(row - 150, 1), row + 150
    dt = np.diff(t[lo - 1:hi]) * clock.measured_rate
    rows = np.arange(lo, hi)
    a.plot(rows, dt, ".", ms=3, color="0.4", label="stamp interval")
    gaps = [r for r in clock.gap_rows if lo <= r < hi]
    a.plot(gaps, dt[np.asarray(gaps, dtype=np.int64) - lo], "o", mfc="none", color="C3",
           label="dropout on the recovered grid")
    a.set(xlabel="message", ylabel="interval [periods]", ylim=(0.0, max(dt.max(), 2.0) + 0.6),
          title="Host stamps: late and early stamps (jitter) beside dropouts")
    a.legend(loc="upper left", ncol=2)
    tau_ref, adev_ref = np.asarray(ref.tau), np.asarray(ref.adev)
    for (name, r), style in zip(curves.items(), ("o-", "s-", "^-", "v--", "x:")):
        m = np.isin(np.asarray(ref.m), np.asarray(r.m))
        keep = np.isin(np.asarray(r.m), np.asarray(ref.m))
        b.semilogx(tau_ref[m], np.asarray(r.adev)[keep] / adev_ref[m], style, ms=4,
                   label=name)
    b.axhline(1.0, color="k", lw=0.8)
    b.set(xlabel="tau [s]", ylabel="ADEV / ADEV of the gap-free log", ylim=(0.8, 1.2),
          title=f"{clock.missing:,} of {clock.grid_samples:,} samples missing "
                f"({100 * clock.missing / clock.grid_samples:.2f}%)")
    b.legend(loc="lower left", ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    import jax

    import gyrojax as gj

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--plot", help="the figure: stamp intervals, and each method's ADEV against "
                    "the gap-free log's")
    ap.add_argument("--record", action="store_true", help="append to benchmarks/RESULTS.md")
    args = ap.parse_args()
    fs, n = 1000.0, args.samples
    rng = np.random.default_rng(35)
    truth = gj.NoiseParams(N=0.01, B=2e-3, f0=0.05, K=2e-4)
    x = np.asarray(gj.simulate(jax.random.key(35), truth, fs, n))
    t, grid = stamps_with_dropouts(n, fs, rng)
    gj.sample_clock(t[:10_000], fs)  # warm-up (numpy's first calls)
    t0 = time.perf_counter()
    clock = gj.sample_clock(t, fs)
    t_clock = time.perf_counter() - t0
    wrong = int(np.sum(clock.grid != grid - grid[0]))
    lines = [f"messages {t.size:,} of {n:,} grid samples ({n - t.size:,} missing, "
             f"{100 * (n - t.size) / n:.2f}%)",
             f"sample_clock: {t_clock:.2f} s; messages placed wrong {wrong}; missing found "
             f"{clock.missing:,} (truth {n - t.size:,}); drift {clock.drift_ppm:.1f} ppm "
             f"(truth 100); jitter {clock.jitter * fs:.3f} periods rms"]
    present = clock.present
    values = x[grid]
    placed = np.zeros(n)
    placed[clock.grid] = values

    def timed(fn):
        fn()  # compiles
        t0 = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t0

    ref, t_plain = timed(lambda: gj.allan_variance(x, fs))
    ref_adev = np.asarray(ref.adev)
    taus = np.asarray(ref.tau)

    def upto(rates):  # the reference's taus that a log of `rates` can take
        return taus[np.asarray(ref.m) <= len(rates) // 2]

    longest = values[slice(*clock.longest())]
    rows, curves = [], {}
    for name, fn in (
            ("skip", lambda: gj.allan_variance(placed, fs, taus, present=present,
                                               gaps="skip")),
            ("interpolate", lambda: gj.allan_variance(placed, fs, taus, present=present,
                                                      gaps="interpolate")),
            ("auto", lambda: gj.allan_variance(placed, fs, taus, present=present)),
            ("longest stretch", lambda: gj.allan_variance(longest, fs, upto(longest))),
            ("stamps ignored", lambda: gj.allan_variance(values, fs, upto(values)))):
        r, secs = timed(fn)
        curves[name] = r
        m = np.asarray(r.m)
        at = np.isin(np.asarray(ref.m), m)
        med, worst = median_max_log(np.asarray(r.adev)[np.isin(m, np.asarray(ref.m))],
                                    ref_adev[at])
        rows.append(f"| {name} | {len(m)} of {len(ref_adev)} | {float(r.tau[-1]):.4g} | "
                    f"{med:.4f} | {worst:.4f} | {secs:.2f} | {secs / t_plain:.2f} |")
    with tempfile.TemporaryDirectory() as tmp:
        np.save(f"{tmp}/messages.npy", values)
        np.save(f"{tmp}/gap_free.npy", x)
        streamed, secs = timed(lambda: gj.allan_variance(f"{tmp}/messages.npy", fs, taus,
                                                         grid=clock.grid))
        _, secs_free = timed(lambda: gj.allan_variance(f"{tmp}/gap_free.npy", fs, taus))
    in_memory = curves["auto"]
    differ = float(np.max(np.abs(np.asarray(streamed.avar) / np.asarray(in_memory.avar) - 1)))
    med, worst = median_max_log(np.asarray(streamed.adev), ref_adev)
    rows += [f"| auto, out of core (grid=) | {len(streamed.m)} of {len(ref_adev)} | "
             f"{float(streamed.tau[-1]):.4g} | {med:.4f} | {worst:.4f} | {secs:.2f} | "
             f"{secs / t_plain:.2f} |",
             f"| gap-free log, out of core | {len(ref_adev)} of {len(ref_adev)} | "
             f"{taus[-1]:.4g} | 0 | 0 | {secs_free:.2f} | {secs_free / t_plain:.2f} |"]
    lines.append(f"out of core against in memory (auto): largest relative AVAR difference "
                 f"{differ:.1e}")
    table = ["| method | taus | longest tau [s] | median abs ln(ADEV/ref) | largest | time [s] | "
             "/ plain |", "|---|---|---|---|---|---|---|", *rows]
    lines += [f"plain kernel on the gap-free log: {t_plain:.2f} s", *table]
    print("\n".join(lines))
    if args.plot:
        plot(args.plot, t, clock, fs, ref, curves)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(f"\n### Dropouts and the sample grid ({datetime.date.today()}, "
                    f"{platform.machine()}, `python benchmarks/bench_dropouts.py`)\n\n"
                    + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
