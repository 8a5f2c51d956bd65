"""Speed of the array Kalman filter against dynamax and filterpy on identical matrices and data.

For N = 2 and N = 16 gyros and T steps (default 10^6): our full filter (as it runs by
default: the covariance recursion until its gain settles in float64, then that gain; the row
says at which step it switched), the same filter with the recursion run to every step
(`converged_gain=False`), our steady-state filter, dynamax `lgssm_filter`, filterpy's
`KalmanFilter` (on the first 10^4 steps: it runs at tens of microseconds per step), and a bare
fixed-gain `lax.scan` recursion as the floor. All
JAX timings are the second call (compiled), blocked until ready. Then a vmapped batch: 1000
arrays x 10^4 steps through one compiled filter, against a Python loop over dynamax.
Before timing, on the first 20,000 steps, our full filter's rate and dynamax's are compared
with an extended-precision (long double) Joseph-form filter, `tests/helpers.py`'s reference:
how close each float64 filter gets. (dynamax's `psd_solve` adds 1e-9 to the innovation
covariance's diagonal, which is 1e-7 of R here, and its rate is off by about that.)

Usage: python benchmarks/bench_kalman.py [--steps 1000000] [--record]
"""

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import extended_precision_filter  # noqa: E402


def _time(f, *args, repeat=1):
    import jax

    jax.block_until_ready(f(*args))  # compile / warm up
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _dynamax_filter(model):
    """dynamax's `lgssm_filter` on the model's own discrete matrices, jitted: filtered means."""
    import jax
    import jax.numpy as jnp
    from dynamax.linear_gaussian_ssm import lgssm_filter
    from dynamax.linear_gaussian_ssm.inference import (
        ParamsLGSSM,
        ParamsLGSSMDynamics,
        ParamsLGSSMEmissions,
        ParamsLGSSMInitial,
    )

    f, q, h, r = model.discrete()
    n = model.n_gyros
    dyn = ParamsLGSSM(
        initial=ParamsLGSSMInitial(mean=model.x0, cov=model.P0),
        dynamics=ParamsLGSSMDynamics(weights=f, bias=jnp.zeros(n + 1),
                                     input_weights=jnp.zeros((n + 1, 0)), cov=q),
        emissions=ParamsLGSSMEmissions(weights=h, bias=jnp.zeros(n),
                                       input_weights=jnp.zeros((n, 0)), cov=r))
    return jax.jit(lambda zz: lgssm_filter(dyn, zz).filtered_means)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--batch-steps", type=int, default=10_000)
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    from filterpy.kalman import KalmanFilter

    import gyrojax as gj

    fs = 100.0
    lines = [f"### bench_kalman.py: T = {args.steps:,} steps, {datetime.date.today()}, "
             f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, "
             f"{jax.devices()[0].platform}", "",
             "| N | method | us/step | vs dynamax | vs bare recursion |", "|---|---|---|---|---|"]
    for n in (2, 16):
        params = gj.NoiseParams(N=np.linspace(0.01, 0.02, n), K=np.linspace(1e-3, 2e-3, n))
        model = gj.GyroArrayModel.from_noise(params, fs, q_omega=1e-2)
        f, q, h, r = model.discrete()
        rng = np.random.default_rng(n)
        z = jnp.asarray(rng.normal(size=(args.steps, n)) * 0.1)
        dyn_filter = _dynamax_filter(model)
        check = 20_000
        ours = np.asarray(gj.kalman_filter(model, z[:check]).omega)
        theirs = np.asarray(dyn_filter(z[:check])[:, n])
        exact = extended_precision_filter(model, np.asarray(z[:check]))[:, n]
        agree = np.max(np.abs(ours - exact)) / np.std(exact)
        agree_dyn = np.max(np.abs(theirs - exact)) / np.std(exact)
        t_full = _time(lambda zz: gj.kalman_filter(model, zz).omega, z)
        switched = int(gj.kalman_filter(model, z).converged_at)
        t_every = _time(lambda zz: gj.kalman_filter(model, zz, converged_gain=False).omega, z)
        every = np.asarray(gj.kalman_filter(model, z, converged_gain=False).omega)
        default = np.asarray(gj.kalman_filter(model, z).omega)
        agree_switch = np.max(np.abs(default - every)) / np.std(every)
        t_ss = _time(lambda zz: gj.kalman_filter(model, zz, steady_state=True).omega, z)
        t_dyn = _time(dyn_filter, z)
        gain = gj.steady_state_gain(model)
        a = jnp.eye(n + 1) - gain @ h

        @jax.jit
        def bare(zz):
            def step(x, zk):
                x = jnp.sum(a * x[None, :], 1) + jnp.sum(gain * zk[None, :], 1)
                return x, x[-1]

            return jax.lax.scan(step, model.x0, zz)[1]

        t_bare = _time(bare, z)
        kf = KalmanFilter(dim_x=n + 1, dim_z=n)
        kf.F, kf.Q, kf.H, kf.R = (np.asarray(m) for m in (f, q, h, r))
        kf.x, kf.P = np.asarray(model.x0).copy(), np.asarray(model.P0).copy()
        zn = np.asarray(z[:10_000])
        t0 = time.perf_counter()
        for zk in zn:
            kf.update(zk)
            kf.predict()
        t_fp = (time.perf_counter() - t0) / len(zn) * args.steps
        per = 1e6 / args.steps
        for name, t in ((f"gyrojax kalman_filter (full; gain reused from step {switched:,})",
                         t_full),
                        ("gyrojax kalman_filter (full, the recursion at every step)", t_every),
                        ("gyrojax kalman_filter (steady_state=True)", t_ss),
                        ("dynamax lgssm_filter", t_dyn),
                        ("filterpy KalmanFilter (10^4 steps)", t_fp),
                        ("bare fixed-gain lax.scan", t_bare)):
            lines.append(f"| {n} | {name} | {t * per:.3f} | {t_dyn / t:.1f}x | "
                         f"{t / t_bare:.2f} |")
        lines.append(f"| {n} | (full filter's rate vs an extended-precision filter, max / sd) | "
                     f"{agree:.1e} | | |")
        lines.append(f"| {n} | (dynamax's rate vs the extended-precision filter, max / sd) | "
                     f"{agree_dyn:.1e} | | |")
        lines.append(f"| {n} | (reused gain vs the recursion at every step, max / sd) | "
                     f"{agree_switch:.1e} | | |")
        print(f"N = {n} done", flush=True)

    # a vmapped batch of arrays through one compiled filter vs a Python loop over dynamax
    n, b, steps = 4, args.batch, args.batch_steps
    params = gj.NoiseParams(N=np.full(n, 0.01), K=np.full(n, 1e-3))
    model = gj.GyroArrayModel.from_noise(params, fs, q_omega=1e-2)
    zb = jnp.asarray(np.random.default_rng(0).normal(size=(b, steps, n)) * 0.1)
    batched = jax.jit(jax.vmap(lambda zz: gj.kalman_filter(model, zz).omega))
    t_batch = _time(batched, zb)
    dyn_filter = _dynamax_filter(model)
    jax.block_until_ready(dyn_filter(zb[0]))
    loop_runs = 20
    t0 = time.perf_counter()
    for i in range(loop_runs):
        jax.block_until_ready(dyn_filter(zb[i]))
    t_loop = (time.perf_counter() - t0) / loop_runs * b
    lines += ["", f"Batch: {b} arrays of N = {n} gyros x {steps:,} steps.", "",
              "| method | runs x steps per second | ratio |", "|---|---|---|",
              f"| gyrojax, vmapped kalman_filter | {b * steps / t_batch:.3g} | "
              f"{t_loop / t_batch:.1f}x |",
              f"| Python loop over dynamax lgssm_filter ({loop_runs} runs, scaled) | "
              f"{b * steps / t_loop:.3g} | 1 |", ""]
    text = "\n".join(lines)
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
