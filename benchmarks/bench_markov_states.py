"""Gauss-Markov bias states in the array filter, on arrays whose gyros have bias instability:
the fused output with the states against the filter without them, on the same samples.

Per sensor, six gyros drawn from the noise model fitted to its published Allan curve (as
`bench_virtual_gyro.py`: every term the fit kept, bias instability included, with a seeded
unit-to-unit spread). The array is characterised as a user would: a 1 h static log, each gyro
fitted twice, with the default terms (the filter without Gauss-Markov states takes its N and
K, dropping B as the paper does) and with ("Q", "N", "K", "G") (one Gauss-Markov term in
place of the bias instability, carried as a state). Then, on fresh logs of the same gyros:

- static (4 logs of 1 h): the fused output's Allan deviation at tau 1, 10, 100 and 1000 s,
  each filter at the static bandwidth (`static_q_omega`, `static_prior`), beside the plain
  average of the six on the same samples (the mean over the logs, and the geometric mean of
  the ratio to the average's: one hour holds only 3.6 windows of 1000 s);
- rate table (the paper's +-30 deg profile, 300 s at the sensor's rate, 2 s at rest first;
  8 logs): the RMSE against the truth with q_omega from the data (`default_q_omega`), the
  two filters on the same q_omega, and their cost per step.

Usage: python benchmarks/bench_markov_states.py [--sensors A,B] [--record]
"""

import argparse
import datetime
import os
import platform
import time

import numpy as np
from _results import record
from bench_real_curves import CURVES
from bench_virtual_gyro import N_GYROS, _array_params

TAUS = (1.0, 10.0, 100.0, 1000.0)
STATIC_HOURS = 1.0
STATIC_LOGS = 4
TABLE_SECONDS = 300.0
TABLE_LOGS = 8


def _fits(gj, fitting, z, fs, terms):
    allan = gj.allan_variance(z, fs)
    return fitting.fit_allan(allan, terms=terms)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensors", help=f"comma-separated, of {', '.join(CURVES)}")
    ap.add_argument("--record", action="store_true", help="append the tables to RESULTS.md")
    args = ap.parse_args()

    import jax

    import fitting
    import gyrojax as gj
    from gyrojax import _rate_experiment as rx

    sensors = args.sensors.split(",") if args.sensors else list(CURVES)
    head = [f"### bench_markov_states.py: {datetime.date.today()}, {platform.machine()}, "
            f"{os.cpu_count()} cores; {N_GYROS} gyros per sensor", ""]
    static = ["| sensor | output (Gauss-Markov states) | " + " | ".join(
        f"ADEV {t:g} s (/ average)" for t in TAUS) + " |", "|---" * (len(TAUS) + 2) + "|"]
    table = ["| sensor | Gauss-Markov states | RMSE without [deg/s] | RMSE with | with / "
             "without (mean of 8, range) | cost per step without / with [us] |",
             "|---" * 6 + "|"]
    for k, sensor in enumerate(sensors):
        d = np.loadtxt(CURVES[sensor], delimiter=",", skiprows=1)
        fs = 1.0 / d[0, 0]
        m = np.rint(d[:, 0] * fs)
        curve = gj.AllanVariance.from_adev(m / fs, d[:, 1] / 3600.0, fs, 2 * int(m[-1]) + 1)
        params = _array_params(fitting.fit_allan(curve), np.random.default_rng(100 + k))
        n_static = int(STATIC_HOURS * 3600 * fs)
        z_char = np.asarray(gj.simulate(jax.random.key(1000 + k), params, fs, n_static))
        plain_fits = _fits(gj, fitting, z_char, fs, ("Q", "N", "B", "K", "R", "G"))
        markov_fits = _fits(gj, fitting, z_char, fs, ("Q", "N", "K", "G"))

        def model(fits, q_omega, static_log, with_markov):
            m0 = gj.GyroArrayModel.from_noise(fits, fs, q_omega, markov_states=with_markov)
            if not static_log:
                return m0
            p0 = gj.static_prior(N_GYROS, markov_sd=np.asarray(m0.G)[list(m0.markov)])
            return gj.GyroArrayModel.from_noise(fits, fs, q_omega, P0=p0,
                                                markov_states=with_markov)

        # static: the two filters and the average on fresh hours, the ADEV averaged over them
        q_s = gj.static_q_omega(plain_fits, fs)
        models = {"without Gauss-Markov states": model(plain_fits, q_s, True, False),
                  "with Gauss-Markov states": model(markov_fits, q_s, True, True)}
        adev = {label: [] for label in (*models, "plain average")}
        skip = n_static // 10
        for s in range(STATIC_LOGS):
            z = np.asarray(gj.simulate(jax.random.key(2000 + 10 * k + s), params, fs, n_static))
            outputs = {label: np.asarray(gj.kalman_filter(mod, z).omega)
                       for label, mod in models.items()}
            outputs["plain average"] = z.mean(axis=1)
            for label, y in outputs.items():
                av = gj.allan_variance(y[skip:], fs, taus=np.array(TAUS))
                adev[label].append(np.asarray(av.adev) * 3600.0)
        for label, values in adev.items():
            mean = np.mean(values, axis=0)
            ratio = np.exp(np.mean(np.log(np.array(values) / np.array(adev["plain average"])),
                                   axis=0))
            n_states = len(models[label].markov) if label in models else 0
            name = f"{label} ({n_states})" if label.startswith("with ") else label
            cells = " | ".join(f"{a:.3g}" + (f" ({r:.2f})" if label != "plain average" else "")
                               for a, r in zip(mean, ratio))
            static.append(f"| {sensor} | {name} | {cells} |")
            print(static[-1], flush=True)
        # rate table: 8 logs
        n_rest = int(2 * fs)
        truth = np.concatenate([np.zeros(n_rest), np.asarray(
            gj.rate_table("paper", fs, TABLE_SECONDS - 2.0).rate)])
        flags = np.arange(truth.size) < n_rest
        ratios, rmse = [], {False: [], True: []}
        cost = {}
        for s in range(TABLE_LOGS):
            zt = truth[:, None] + np.asarray(gj.simulate(jax.random.key(3000 + 10 * k + s),
                                                         params, fs, truth.size))
            q_t = rx.default_q_omega(zt, fs, plain_fits)
            for mk, fits in ((False, plain_fits), (True, markov_fits)):
                mod = model(fits, q_t, False, mk)
                res = gj.kalman_filter(mod, zt, at_rest=flags)
                res.omega.block_until_ready()
                if s == 0:
                    t0 = time.perf_counter()
                    gj.kalman_filter(mod, zt, at_rest=flags).omega.block_until_ready()
                    cost[mk] = (time.perf_counter() - t0) / truth.size * 1e6
                e = np.asarray(res.omega)[n_rest:] - truth[n_rest:]
                rmse[mk].append(float(np.sqrt(np.mean(e * e))))
            ratios.append(rmse[True][-1] / rmse[False][-1])
        n_markov = len(model(markov_fits, 1.0, False, True).markov)
        table.append(f"| {sensor} | {n_markov} | {np.mean(rmse[False]):.4g} | "
                     f"{np.mean(rmse[True]):.4g} | {np.mean(ratios):.3f} ({min(ratios):.3f}-"
                     f"{max(ratios):.3f}) | {cost[False]:.2f} / {cost[True]:.2f} |")
        print(table[-1], flush=True)
    text = "\n".join(head + [f"Static, {STATIC_HOURS:g} h, mean of {STATIC_LOGS} logs [deg/h] "
                             "(and the geometric mean of the ratio to the average):", ""]
                     + static
                     + ["", f"Rate table, {TABLE_SECONDS:g} s, {TABLE_LOGS} logs:", ""]
                     + table) + "\n"
    print(text)
    if args.record:
        record(text)


if __name__ == "__main__":
    main()
