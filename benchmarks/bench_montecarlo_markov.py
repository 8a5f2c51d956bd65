"""The Monte-Carlo over array sizes for gyros with a Gauss-Markov bias term: the filters with
the term as a state of every gyro against the filters without it, on the same simulated logs.

Per sensor, one gyro type: the noise model fitted to its published Allan curve with the terms
("Q", "N", "K", "G") (one Gauss-Markov term where the curve has bias instability). Then
`fitting.monte_carlo` over sizes 1, 2, 4, 8 (the same seed, so the same logs, both ways):
every run simulates the term, and the filters carry it as states (`markov_states=True`) or
leave it out (the paper's N, K filter). Reported per size: the rate-table RMSE (the paper's
profile after 2 s at rest; mean over the runs, and the mean of the paired ratio with /
without), the fitted ARW of the static output against `fused_noise`, and the wall time of
each whole call.

Usage: python benchmarks/bench_montecarlo_markov.py [--sensors A,B] [--runs 16] [--record]
"""

import argparse
import datetime
import os
import platform
import time

import numpy as np
from _results import record
from bench_real_curves import CURVES

SIZES = (1, 2, 4, 8)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensors", help=f"comma-separated, of {', '.join(CURVES)}")
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--static", type=float, default=120.0, help="static log per run [s]")
    ap.add_argument("--rate-table", type=float, default=60.0, help="rate-table log [s]")
    ap.add_argument("--record", action="store_true", help="append the table to RESULTS.md")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    import fitting
    import gyrojax as gj

    sensors = args.sensors.split(",") if args.sensors else list(CURVES)
    lines = [f"### bench_montecarlo_markov.py: {datetime.date.today()}, {platform.machine()}, "
             f"{os.cpu_count()} cores; {args.runs} runs, static {args.static:g} s, rate table "
             f"{args.rate_table:g} s (`python benchmarks/bench_montecarlo_markov.py`)", "",
             "| sensor | G [deg/h], Tc [s] | N | RMSE without states [deg/s] | with | with / "
             "without (paired mean) | fused ARW fit / predicted, without / with | time "
             "without / with [s] |", "|---" * 8 + "|"]
    for sensor in sensors:
        d = np.loadtxt(CURVES[sensor], delimiter=",", skiprows=1)
        fs = 1.0 / d[0, 0]
        m = np.rint(d[:, 0] * fs)
        curve = gj.AllanVariance.from_adev(m / fs, d[:, 1] / 3600.0, fs, 2 * int(m[-1]) + 1)
        fit = fitting.fit_allan(curve, terms=("Q", "N", "K", "G"))
        p = fit.params
        if not float(p.G) > 0:
            print(f"{sensor}: the fit kept no Gauss-Markov term; skipped")
            continue
        params = gj.NoiseParams(Q=float(p.Q), N=float(p.N), K=float(p.K), G=float(p.G),
                                Tc=float(p.Tc))
        out, seconds = {}, {}
        for states in (False, True):
            t0 = time.perf_counter()
            out[states] = fitting.monte_carlo(params, fs, sizes=SIZES, runs=args.runs,
                                              static_seconds=args.static,
                                              rate_seconds=args.rate_table,
                                              markov_states=states, unit="deg/s")
            seconds[states] = time.perf_counter() - t0
        without, with_ = out[False], out[True]
        for j, n in enumerate(SIZES):
            ratio = with_.rmse_allan[:, j] / without.rmse_allan[:, j]
            arw = [np.nanmedian(r.arw[:, j]) / r.arw_pred[j] for r in (without, with_)]
            lines.append(
                f"| {sensor} | {float(p.G) * 3600:.3g}, {float(p.Tc):.3g} | {n} | "
                f"{without.rmse_allan[:, j].mean():.4g} | {with_.rmse_allan[:, j].mean():.4g} "
                f"| {ratio.mean():.4f} | {arw[0]:.3f} / {arw[1]:.3f} | {seconds[False]:.0f} / "
                f"{seconds[True]:.0f} |")
        print("\n".join(lines[-len(SIZES):]), flush=True)
    print("\n".join(lines))
    if args.record:
        record("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
