"""The virtual gyro on arrays of real sensors: static logs of six gyros of one real IMU model,
fused as `gyrojax fuse --static` does (`static_q_omega`, `fitting.virtual_gyro`), against the
plain average of the same six on the same samples.

Each gyro is drawn from the noise model fitted to a real IMU's published Allan curve (x axis,
`tests/data`): every term the fit kept (quantization, white noise, bias instability with its
cutoff, random walks, Gauss-Markov), most of which the filter does not carry, with a unit-to-
unit spread: each coefficient scaled by a seeded log-uniform factor in [1/sqrt(2), sqrt(2)].
The filter is given each gyro's N and K (K at the fit's upper bound where the curve has none),
as `gyrojax fit` of each log would give them.

Per sensor: one gyro's N (the median of the six), the predicted white floor N_f and the fused
output's fitted N with its 95% interval; the Allan minimum (the bias-instability floor) of the
median gyro, of the fused output and of the average; the fused white noise against the
average's at the first tau; the time of the datasheet (filter, 7 Allan curves, 7 fits).

Usage: python benchmarks/bench_virtual_gyro.py [--hours H] [--figure PNG] [--record]
"""

import argparse
import datetime
import os
import platform
import time

import numpy as np
from _results import record
from bench_real_curves import CURVES  # the five real curves, by sensor

N_GYROS = 6
FIGURE_SENSOR = "BMI160"


def _array_params(fit, rng):
    """Six gyros of the fitted model, each coefficient scaled by its own spread factor."""
    import jax.numpy as jnp

    from gyrojax import NoiseParams

    fields = {}
    for f in ("Q", "N", "B", "K", "R", "G"):
        v = float(getattr(fit.params, f))
        fields[f] = jnp.asarray(v * 2.0 ** rng.uniform(-0.5, 0.5, N_GYROS))
    for f in ("f0", "Tc"):  # shapes of the spectrum, shared by one part number
        fields[f] = jnp.full(N_GYROS, float(getattr(fit.params, f)))
    return NoiseParams(**fields)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="static log length [h]")
    ap.add_argument("--figure", help=f"save the {FIGURE_SENSOR} array's datasheet plot here")
    ap.add_argument("--record", action="store_true", help="append the table to RESULTS.md")
    args = ap.parse_args()

    import jax

    import fitting
    import gyrojax as gj

    lines = [f"### bench_virtual_gyro.py: {datetime.date.today()}, {platform.machine()}, "
             f"{os.cpu_count()} cores; {N_GYROS} gyros, {args.hours:g} h static logs", "",
             "| sensor (fs) | terms drawn | N one gyro [deg/sqrt(h)] | N_f predicted | fused N "
             "[95%] | fused / N_f | ADEV min: one gyro / fused / average [deg/h] "
             "| first tau: fused / average | datasheet [s] |", "|---" * 9 + "|"]
    for k, (sensor, path) in enumerate(CURVES.items()):
        d = np.loadtxt(path, delimiter=",", skiprows=1)
        fs = 1.0 / d[0, 0]
        m = np.rint(d[:, 0] * fs)
        curve = gj.AllanVariance.from_adev(m / fs, d[:, 1] / 3600.0, fs, 2 * int(m[-1]) + 1)
        fit = fitting.fit_allan(curve)  # [deg/s]
        params = _array_params(fit, np.random.default_rng(100 + k))
        n_samples = int(args.hours * 3600 * fs)
        z = np.asarray(gj.simulate(jax.random.key(k), params, fs, n_samples))
        k_filter = params.K if "K" in fit.terms else np.full(N_GYROS, float(fit.upper.K))
        filter_noise = gj.NoiseParams(N=params.N, K=k_filter)
        model = gj.GyroArrayModel.from_noise(filter_noise, fs, gj.static_q_omega(filter_noise, fs),
                                             P0=gj.static_prior(N_GYROS))
        t0 = time.perf_counter()
        vg = fitting.virtual_gyro(model, z, names=[f"{sensor} #{i + 1}" for i in range(N_GYROS)])
        t_sheet = time.perf_counter() - t0
        avg = gj.allan_variance(z[vg.skip:].mean(axis=1), fs)
        ds = gj.units.to_datasheet
        n_one = float(np.median(np.asarray(ds(gj.NoiseParams(N=params.N), "deg/s").N)))
        n_f = float(ds(gj.NoiseParams(N=vg.predicted.N), "deg/s").N)
        fused = vg.fused_fit
        sheet = fused.to_datasheet("deg/s")["N"]
        adev = np.asarray(vg.allan.adev) * 3600.0
        one = np.median(adev[:, :-1].min(axis=0))
        first = float(vg.allan.adev[0, -1] / avg.adev[0])
        lines.append(
            f"| {sensor} ({fs:.0f} Hz) | {'+'.join(fit.terms)} | {n_one:.4g} | {n_f:.4g} | "
            f"{sheet[0]:.4g} [{sheet[1]:.4g}, {sheet[2]:.4g}] | {sheet[0] / n_f:.3f} | "
            f"{one:.3g} / {adev[:, -1].min():.3g} / {np.asarray(avg.adev).min() * 3600:.3g} | "
            f"{first:.3f} | {t_sheet:.0f} |")
        print(lines[-1], flush=True)
        if args.figure and sensor == FIGURE_SENSOR:
            fig = fitting.plot_virtual_gyro(
                vg, "deg/s", "deg/h",
                title=f"{N_GYROS} gyros drawn from the {sensor}'s fitted curve, "
                      f"{args.hours:g} h at rest: the virtual gyro")
            fig.savefig(args.figure, dpi=110)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.record:
        record(text)


if __name__ == "__main__":
    main()
