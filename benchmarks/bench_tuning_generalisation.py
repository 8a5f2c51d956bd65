"""Does a tuning carry over to the next log? `fitting.tune_filter` on rate-table logs simulated
from the filter's own model, scored on independent logs.

The setup (fixed before any result was seen): 2 gyros, N 0.02 / 0.035 deg/s/sqrt(Hz), K 2e-3
/ 1e-3 deg/s^2/sqrt(Hz), q_omega 4 (deg/s)^2/s^3, 100 Hz, 10^5 samples; the table at rest for
the first 20 s (passed as `at_rest`, and the tracking loss's burn-in), then following the
model's rate random walk; biases unknown (drawn from the filter's prior). Tuning starts 10x
off: N_2 x sqrt(10), K_1 x 10, K_2 / 10, q_omega x 10. Training logs: seeds 1-4; scoring logs:
seeds 1001-1008, the same for every filter. Per training log:

- `tune_filter` as it is (validation blocks, noise from simulated logs), and with the
  blocks' noise alone and no validation (`validation_every=0, noise_logs=0`);
- the identified ratios against the truth, which parameters are reported as identified, the
  chosen candidate, and the RMSE of the tuned filter over the scoring logs against the true
  model's filter (mean of the per-log ratios).

Then the four training logs tuned as one batch, and the paper's rate-table profile (the
demo's: two AM-GYRO V02, 1 kHz, 100 s tuned, a fresh 100 s log scored) from the true noise
values, where the Allan-derived filter is already at the optimum.

Floors (issue 37): identified ratios within 15% of the truth; the mean RMSE ratio <= 1.02;
K reported as not identified; the paper profile's filter unchanged within the loss's noise.

`--noise` instead measures why the blocks alone cannot give the loss's noise: at the true
parameters, on logs 1-8, the spread of the training loss's gradient over the logs against each
log's own long-run estimate from its blocks; and at log 1's optimum, the standard errors from
the exact Hessian against the expected (Gauss-Newton) one `tune_filter` uses.

Usage: python benchmarks/bench_tuning_generalisation.py [--seeds 1,2,3,4] [--noise] [--record]
"""

import argparse
import datetime
import os
import platform
import time

import numpy as np
from _results import record

FS, T, REST = 100.0, 100_000, 2000
N = np.array([0.02, 0.035])
K = np.array([2e-3, 1e-3])
Q_OMEGA = 4.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4", help="training logs' seeds")
    ap.add_argument("--noise", action="store_true", help="the loss's noise, blocks against logs")
    ap.add_argument("--record", action="store_true", help="append the tables to RESULTS.md")
    args = ap.parse_args()
    if args.noise:
        text = noise_check()
        print(text)
        if args.record:
            record("\n" + text)
        return

    import jax

    import gyrojax as gj
    from fitting import tune_filter
    from gyrojax import _rate_experiment as rx

    true, rest, log = _setup()
    start = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=N * np.array([1.0, 10 ** 0.5]), K=K * np.array([10.0, 0.1])), FS,
        10 * Q_OMEGA)

    def rmse(model, z, truth):
        est = np.asarray(gj.kalman_filter(model, z, at_rest=rest).omega)
        return float(np.sqrt(np.mean((est - truth)[REST:] ** 2)))

    scoring = [log(s) for s in range(1001, 1009)]
    base = np.array([rmse(true, *s) for s in scoring])

    def generalises(model):
        return float(np.mean([rmse(model, *s) for s in scoring] / base))

    def ratios(model):
        n1 = float(model.N[0])
        return (float(model.N[1]) ** 2 / n1 ** 2 / (N[1] ** 2 / N[0] ** 2),
                float(model.q_omega) / n1 ** 2 / (Q_OMEGA / N[0] ** 2))

    lines = [f"### bench_tuning_generalisation.py, {datetime.date.today()}, "
             f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, load "
             f"average {os.getloadavg()[0]:.1f} at the start", "",
             f"True-parameter filter's RMSE on the 8 scoring logs: {base.mean():.4g} deg/s "
             f"(mean). The start's: {generalises(start):.4f}x it.", "",
             "| training log | tuning | s | N_2^2/N_1^2 / truth | q_omega/N_1^2 / truth | "
             "K_1, K_2 / truth | identified | s.e. of ln N_2, K_1, K_2, q_omega | chosen | "
             "RMSE / true filter's (8 logs) |", "|---|---|---|---|---|---|---|---|---|---|"]
    failures = []
    seeds = [int(s) for s in args.seeds.split(",")]
    train = {s: log(s) for s in seeds}
    for seed in seeds:
        z, truth = train[seed]
        for label, kw in (("as it is", {}),
                          ("blocks' noise only", dict(validation_every=0, noise_logs=0))):
            t0 = time.perf_counter()
            res = tune_filter(start, z, truth, at_rest=rest, burn_in=REST, **kw)
            wall = time.perf_counter() - t0
            rn, rq = ratios(res.model)
            ratio = generalises(res.model)
            ident = [k for k, v in res.identifiable.items() if v]
            se = ", ".join(f"{res.stderr_log[k]:.3g}" for k in ("N_2", "K_1", "K_2", "q_omega"))
            kk = ", ".join(f"{v:.3g}" for v in np.asarray(res.model.K) / K)
            lines.append(f"| {seed} | {label} | {wall:.0f} | {rn:.4f} | {rq:.4f} | {kk} | "
                         f"{', '.join(ident)} | {se} | {res.chosen} | {ratio:.4f} |")
            print(lines[-1], flush=True)
            if label == "as it is":
                for name, r in (("N_2^2/N_1^2", rn), ("q_omega/N_1^2", rq)):
                    if abs(r - 1) > 0.15:
                        failures.append(f"seed {seed}: {name} {r:.3f} x the truth")
                if res.identifiable["K_1"] or res.identifiable["K_2"]:
                    failures.append(f"seed {seed}: a K reported as identified")
                train[seed] = (z, truth, ratio)
    mean = np.mean([train[s][2] for s in seeds])
    lines += ["", f"Mean over the training logs of the tuned filter's RMSE / the true "
              f"filter's (as it is): {mean:.4f} (floor 1.02).", ""]
    if mean > 1.02:
        failures.append(f"mean RMSE ratio {mean:.4f} > 1.02")

    t0 = time.perf_counter()
    res = tune_filter(start, [train[s][0] for s in seeds], [train[s][1] for s in seeds],
                      at_rest=[rest] * len(seeds), burn_in=REST)
    rn, rq = ratios(res.model)
    se = ", ".join(f"{k} {res.stderr_log[k]:.3g}" for k in ("N_2", "K_1", "K_2", "q_omega"))
    lines += [f"The {len(seeds)} training logs as one batch ({time.perf_counter() - t0:.0f} s): "
              f"N_2^2/N_1^2 {rn:.4f} and q_omega/N_1^2 {rq:.4f} x the truth, K "
              f"{', '.join(f'{v:.3g}' for v in np.asarray(res.model.K) / K)} x the truth, "
              f"s.e. of ln {se}; identified "
              f"{', '.join(k for k, v in res.identifiable.items() if v)}; chosen "
              f"{res.chosen!r}; RMSE {generalises(res.model):.4f}x the true filter's.", ""]
    print(lines[-2], flush=True)

    # the paper's profile: the true noise values are the filter's start (no K, B, Q in it)
    fs_p, dur = 1000.0, 100.0
    z, truth, sim = rx.simulate_paper_rate_table(jax.random.key(7), duration=dur, fs=fs_p)
    z2, truth2, _ = rx.simulate_paper_rate_table(jax.random.key(8), duration=dur, fs=fs_p)
    skip = int(2 * fs_p)
    paper = gj.GyroArrayModel.from_noise(sim, fs_p, rx.default_q_omega(z, fs_p, sim),
                                         **rx.rate_prior(True))
    flags = rx.at_rest(len(z), skip)
    t0 = time.perf_counter()
    res = tune_filter(paper, z, truth, at_rest=flags, burn_in=skip)
    wall = time.perf_counter() - t0

    def fresh(model):
        est = np.asarray(gj.kalman_filter(model, z2, at_rest=rx.at_rest(len(z2), skip)).omega)
        return float(np.sqrt(np.mean((est - np.asarray(truth2))[skip:] ** 2)))

    ratio = fresh(res.model) / fresh(paper)
    moved = {k: float(v) for k, v in zip(res.names, np.r_[res.model.N, res.model.K,
                                                          res.model.q_omega]
                                         / np.r_[paper.N, paper.K, paper.q_omega])}
    lines += [f"Paper profile (two AM-GYRO V02, {dur:g} s at {fs_p:g} Hz tuned from the true "
              f"noise values, {wall:.0f} s): chosen {res.chosen!r}; tuned / start "
              f"{', '.join(f'{k} {v:.3g}' for k, v in moved.items())}; on a fresh log the "
              f"tuned filter's RMSE is {ratio:.4f}x the start's.", ""]
    print(lines[-2], flush=True)
    if ratio > 1.01:
        failures.append(f"paper profile: tuned RMSE {ratio:.4f}x the start's on a fresh log")
    lines.append("Floors: " + ("all met." if not failures else "NOT MET: " + "; ".join(failures)))
    text = "\n".join(lines)
    print(text)
    if args.record:
        record("\n" + text)


def _setup():
    import jax

    jax.config.update("jax_enable_x64", True)
    import gyrojax as gj

    true = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=N, K=K), FS, Q_OMEGA)
    rest = np.arange(T) < REST

    def log(seed):
        z, states = true.simulate(seed, T)
        omega = states[:, -1]
        table = np.where(rest, 0.0, omega - omega[REST])
        return z - omega[:, None] + table[:, None], table

    return true, rest, log


def noise_check() -> str:
    """The training loss's score spread over independent logs against the blocks' estimate,
    and the exact against the expected Hessian at an optimum that fitted its log."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import gyrojax as gj
    from fitting import _tune as tu

    true, rest, log = _setup()
    names = ("N_2", "K_1", "K_2", "q_omega")

    def problem(model, z, truth):
        logs = tu._prepare(model, z, truth, REST, needs_truth=True, what="tracking",
                           at_rest=rest)
        blocks = tu._cut_blocks(logs, REST, int(30 * FS), 3)
        pr = tu._Problem(model, logs, blocks, jnp.float64(1.0), jnp.float64(1.0), "tracking",
                         True, (False, True, True, True, True))
        w = jnp.asarray(~blocks.validation, jnp.float64)
        sq, _ = tu._sums_jit(pr, pr.phi0())
        scale = jnp.sum(w * sq) / jnp.sum(w * blocks.sq_count)
        return eqx.tree_at(lambda p: p.scale, pr, scale), w, blocks

    totals, within = [], []
    for seed in range(1, 9):
        pr, w, blocks = problem(true, *log(seed))
        g, _ = tu._scores(pr, pr.phi0(), w)
        g = np.asarray(g)[~blocks.validation]
        totals.append(g.sum(axis=0))
        within.append(np.sqrt(np.diagonal(tu._long_run_cov(g, blocks.log_of[~blocks.validation]))))
    across = np.std(totals, axis=0, ddof=1)
    within = np.asarray(within)
    lines = [f"### bench_tuning_generalisation.py --noise, {datetime.date.today()}, "
             f"{platform.machine()}, {os.cpu_count()} cores", "",
             "The training loss's gradient at the true parameters (logs 1-8, 30 s blocks, every "
             "third held out): its spread over the 8 logs, and each log's estimate of it from "
             "its own blocks (long-run, Bartlett).", "",
             "| parameter | s.d. over the logs | blocks' estimate: median (range) over the logs | "
             "median / over the logs |", "|---|---|---|---|"]
    for j, name in enumerate(names):
        med = float(np.median(within[:, j]))
        lines.append(f"| {name} | {across[j]:.3g} | {med:.3g} ({within[:, j].min():.3g} - "
                     f"{within[:, j].max():.3g}) | {med / across[j]:.2f} |")
    start = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=N * np.array([1.0, 10 ** 0.5]), K=K * np.array([10.0, 0.1])), FS,
        10 * Q_OMEGA)
    z, truth = log(1)
    pr, w, blocks = problem(start, z, truth)
    # the training loss's optimum under the weak prior (the candidate "tuned"), directly
    sol = tu._tuner._solve(pr, pr.phi0(), jnp.full(4, tu.PRIOR_WEIGHT), w, w, None,
                           max_steps=200, rtol=1e-7, atol=1e-9)
    phi = sol.value
    k_tuned = np.exp(np.asarray(phi)[1:3])
    g, gauss_newton = tu._scores(pr, phi, w)
    exact = jax.hessian(lambda p: jnp.sum(w * pr.parts(pr.sums(p), w)))(phi)
    rows = np.asarray(g)[~blocks.validation]
    se = {label: tu._noise._sandwich(rows, np.asarray(h), blocks.log_of[~blocks.validation])[1]
          for label, h in (("exact", exact), ("Gauss-Newton", gauss_newton))}
    lines += ["", "At log 1's optimum (K / truth "
              f"{', '.join(f'{v:.3g}' for v in k_tuned / K)}), the blocks' "
              "sandwich standard error of each ln parameter with the exact Hessian and with "
              "the expected (Gauss-Newton) one:", "",
              "| parameter | exact | Gauss-Newton |", "|---|---|---|"]
    lines += [f"| {name} | {se['exact'][j]:.3g} | {se['Gauss-Newton'][j]:.3g} |"
              for j, name in enumerate(names)]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
