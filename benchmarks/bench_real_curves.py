"""The noise-model fit on the measured Allan curves of five real IMUs, against the slope method
and allan-variance's `estimate_parameters` (plain NNLS, all its effects), on the same curves.

Per gyro axis: the median and largest |ln(model / measured AVAR)| of each method over the taus
our fit uses (the sensor's filtered short taus excluded, `filtered_prefix`; the peer's and the
slope method's models evaluated there too), the terms we keep, whether the model was rejected
as the curve's (then the discrepancy fit), and our white-noise density N against the published
values: each sensor's imu_utils fit (`gyr_n`, mean over axes), and for the ADIS16448 EuRoC's
Kalibr calibration (1.6968e-4 rad/s/sqrt(Hz)) and the datasheet's 0.66 deg/sqrt(h). Fit and
peer times per sensor (warm: every sensor's fit is run twice, the second timed).

Curves: tests/data (imu_utils, MIT; notice there). Log lengths are not published: the shortest
log consistent with each curve (2 m_max + 1 samples) sets the EDFs, the most conservative.

Usage: python benchmarks/bench_real_curves.py [--record]
"""

import argparse
import datetime
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
CURVES = {
    "ADIS16448": DATA / "adis16448_gyro_adev.csv",
    "3DM-GX4": DATA / "imu_utils" / "3dm_gx4_gyro_adev.csv",
    "DJI A3": DATA / "imu_utils" / "dji_a3_gyro_adev.csv",
    "DJI N3": DATA / "imu_utils" / "dji_n3_gyro_adev.csv",
    "BMI160": DATA / "imu_utils" / "bmi160_gyro_adev.csv",
}
PUBLISHED_N = {"ADIS16448": 1.858e-4, "DJI A3": 1.092e-4, "DJI N3": 1.073e-4,  # imu_utils gyr_n
               # its BMI160 1.214e-3 is a discrete sigma (density * sqrt(fs); see tests)
               "BMI160": 1.214e-3 / math.sqrt(1 / 0.005091714049)}  # [rad/s/sqrt(Hz)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", action="store_true", help="append the tables to RESULTS.md")
    args = ap.parse_args()

    from allan_variance import estimate_parameters

    import fitting
    import gyrojax as gj

    lines = [f"### bench_real_curves.py: {datetime.date.today()}, {platform.machine()}, "
             f"{os.cpu_count()} cores", "",
             "| sensor | axis | ours: median / max | allan-variance | slope method | terms kept "
             "| misspecified (discrepancy) | N [rad/s/sqrt(Hz)] |", "|---" * 8 + "|"]
    timing = []
    floors_met, better = 0, 0
    n_axes = 0
    for sensor, path in CURVES.items():
        d = np.loadtxt(path, delimiter=",", skiprows=1)
        fs = 1.0 / d[0, 0]
        m = np.rint(d[:, 0] * fs)
        av = gj.AllanVariance.from_adev(m / fs, d[:, 1:] / 3600.0, fs, 2 * int(m[-1]) + 1)
        skip = fitting.filtered_prefix(av)
        fitting.fit_allan(av, throw=False)  # warm-up: compile outside the timing
        t0 = time.perf_counter()
        fits = fitting.fit_allan(av, throw=False)
        t_fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        peers = [estimate_parameters(np.asarray(av.tau), np.asarray(av.avar)[:, c])[1]
                 for c in range(3)]
        t_peer = time.perf_counter() - t0
        timing.append((sensor, t_fit, t_peer))
        sm = fitting.slope_method(av)
        tau = np.asarray(av.tau)[skip:]
        ns = []
        for c, fit in enumerate(fits):
            a = np.asarray(av.avar)[skip:, c]

            def miss(model, a=a):
                e = np.abs(np.log(np.asarray(model) / a))
                return float(np.median(e)), float(e.max())

            ours = miss(gj.avar_model(fit.params, tau, fs=fs))
            peer = miss(peers[c][skip:])
            slope = miss(gj.avar_model(sm.select(c), tau))
            n_si = fit.to_kalibr("deg/s")["gyroscope_noise_density"]
            ns.append(n_si)
            n_axes += 1
            floors_met += ours[0] <= peer[0] + 0.01 and (peer[0] > 0.10 or ours[0] <= 0.10)
            better += ours[0] < peer[0]
            lines.append(
                f"| {sensor} | {'xyz'[c]} | {ours[0]:.3f} / {ours[1]:.2f} | {peer[0]:.3f} / "
                f"{peer[1]:.2f} | {slope[0]:.3f} / {slope[1]:.2f} | {'+'.join(fit.terms)} | "
                f"{'yes' if fit.misspecified else 'no'} ({fit.discrepancy:.3f}) | {n_si:.4g} |")
        pub = PUBLISHED_N.get(sensor)
        if pub is not None:
            lines.append(f"| {sensor} | mean | | | | | | {np.mean(ns):.4g} (imu_utils {pub:.4g}, "
                         f"ratio {np.mean(ns) / pub:.2f}) |")
        if sensor == "ADIS16448":
            ds = np.mean(ns) * 180 / math.pi * 60
            lines.append(f"| {sensor} | EuRoC, datasheet | | | | | | ratio to EuRoC 1.6968e-4: "
                         f"{np.mean(ns) / 1.6968e-4:.2f}; {ds:.3f} deg/sqrt(h) against the "
                         f"datasheet's 0.66 |")
    lines += ["", f"Floors met on {floors_met} of {n_axes} axes (median |ln| <= peer's + 0.01, "
              f"and <= 0.10 where the peer's is); ours below the peer's on {better} of {n_axes}.",
              "", "| sensor | our fit, 3 axes, warm [s] | allan-variance [s] | ratio |",
              "|---|---|---|---|"]
    lines += [f"| {s} | {a:.1f} | {b:.3f} | {a / b:.0f}x |" for s, a, b in timing]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
