"""Speed of the Monte-Carlo over array sizes: runs x steps per second of the filter that
`fitting.monte_carlo` runs for its identical gyros (`common_mode_rates`: exactly the two-state
filter of the array mean, the covariance recursion once per size), of its filter for gyros
that differ (`shared_gain_rates`, a tuned model's: every bias in the state, the covariance
recursion once per size, shared by the runs), and of the same padded filter vmapped over runs
(each run its own covariance), against a Python loop over the same filter
(`gyrojax.kalman_filter`, one call per run and size, each size compiled once) and against
dynamax `lgssm_filter` under `vmap` (over runs; one call per size, as dynamax has no mask). All
on the same simulated logs; the rates are checked to agree first. Then one end-to-end
`monte_carlo` call (simulation, filtering, Allan fits) for scale.

Usage: python benchmarks/bench_montecarlo.py [--runs 256] [--steps 10000] [--record]
"""

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def _best(f, repeat=2):
    import jax

    jax.block_until_ready(f())  # compile / warm up
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--sizes", default="1,2,4,8")
    ap.add_argument("--loop-runs", type=int, default=8, help="runs timed in the Python loop")
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    import fitting
    import gyrojax as gj
    from fitting._montecarlo import (
        _padded_model,
        _stack,
        common_mode_exact,
        common_mode_rates,
        padded_filter,
        shared_gain_rates,
    )

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_kalman import _dynamax_filter

    fs, arw, rrw = 100.0, 0.01, 1e-3
    sizes = [int(s) for s in args.sizes.split(",")]
    n_max, runs, steps = max(sizes), args.runs, args.steps
    lane_steps = runs * len(sizes) * steps
    models = [_padded_model(n, np.full(n, arw), np.full(n, rrw), n_max, fs, 1.0, 0.0)
              for n in sizes]
    stacked = _stack(models)
    masks = jnp.asarray(np.arange(n_max)[None, :] < np.asarray(sizes)[:, None])
    p = gj.NoiseParams(N=np.full(n_max, arw), K=np.full(n_max, rrw))
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    z = jax.vmap(lambda k: gj.simulate(k, p, fs, steps))(keys)  # (runs, T, n_max)

    # time-major, runs last, as monte_carlo simulates them
    z_time = jax.block_until_ready(jnp.transpose(z, (1, 2, 0)))
    assert all(common_mode_exact(m, n) for m, n in zip(models, sizes))
    common = jax.jit(lambda zz: common_mode_rates(stacked, zz, sizes))
    t_common = _best(lambda: common(z_time), repeat=5)
    out_common = np.asarray(common(z_time)).transpose(2, 1, 0)  # (runs, sizes, T)
    shared = jax.jit(lambda zz: shared_gain_rates(stacked, zz, sizes, True))
    t_shared = _best(lambda: shared(z_time), repeat=5)
    out_shared = np.asarray(shared(z_time)).transpose(2, 1, 0)
    ours = jax.jit(jax.vmap(lambda zz: jax.vmap(
        lambda m, mr: padded_filter(m, zz, mr, True))(stacked, masks)))
    t_ours = _best(lambda: ours(z))
    out = np.asarray(ours(z))  # (runs, sizes, T)

    small = [gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, arw), K=np.full(n, rrw)),
                                          fs, 1.0) for n in sizes]
    zn = np.asarray(z)
    for m, n in zip(small, sizes):  # compile each size once, outside the timing
        jax.block_until_ready(gj.kalman_filter(m, zn[0, :, :n]).omega)
    loop_runs = min(args.loop_runs, runs)
    t0 = time.perf_counter()
    for r in range(loop_runs):
        for m, n in zip(small, sizes):
            jax.block_until_ready(gj.kalman_filter(m, zn[r, :, :n]).omega)
    t_loop = (time.perf_counter() - t0) / loop_runs * runs
    loop_out = np.stack([np.asarray(gj.kalman_filter(m, zn[0, :, :n]).omega)
                         for m, n in zip(small, sizes)])

    dyn = [jax.jit(jax.vmap(_dynamax_filter(m))) for m in small]
    t_dyn = sum(_best(lambda d=d, n=n: d(z[:, :, :n])) for d, n in zip(dyn, sizes))
    dyn_out = np.stack([np.asarray(d(z[:1, :, :n]))[0, :, n] for d, n in zip(dyn, sizes)])
    spread = np.std(loop_out)
    agree_loop = np.max(np.abs(out[0] - loop_out)) / spread
    agree_dyn = np.max(np.abs(out[0] - dyn_out)) / spread
    agree_shared = np.max(np.abs(out_shared - out)) / spread
    agree_common = np.max(np.abs(out_common - out)) / spread

    mc_runs = 32
    t0 = time.perf_counter()
    res = fitting.monte_carlo(gj.NoiseParams(N=arw, K=rrw), fs, sizes=sizes, runs=mc_runs,
                              static_seconds=600.0, rate_seconds=30.0)
    t_mc = time.perf_counter() - t0
    mc_steps = mc_runs * len(res.sizes) * (60_000 + 3_000)

    lines = [f"### bench_montecarlo.py: {runs} runs x sizes {sizes} x {steps:,} steps, "
             f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores, "
             f"jax {jax.__version__}, {jax.devices()[0].platform} x {len(jax.devices())}", "",
             "| method | runs x steps per second | ratio to the Python loop |",
             "|---|---|---|",
             f"| gyrojax `monte_carlo`'s filter for identical gyros: the two-state filter of "
             f"the array mean, exact (all runs and sizes) | {lane_steps / t_common:.3g} | "
             f"{t_loop / t_common:.1f}x |",
             f"| gyrojax `monte_carlo`'s filter for gyros that differ: mask-padded, the gains "
             f"shared by the runs | {lane_steps / t_shared:.3g} | {t_loop / t_shared:.1f}x |",
             f"| gyrojax: the mask-padded filter vmapped over runs (each its own covariance) | "
             f"{lane_steps / t_ours:.3g} | {t_loop / t_ours:.1f}x |",
             f"| dynamax `lgssm_filter` under vmap (over runs, one call per size) | "
             f"{lane_steps / t_dyn:.3g} | {t_loop / t_dyn:.1f}x |",
             f"| Python loop over `gyrojax.kalman_filter` ({loop_runs} runs timed, scaled) | "
             f"{lane_steps / t_loop:.3g} | 1 |", "",
             f"- rates agree: padded vs loop {agree_loop:.1e}, two-state vs padded "
             f"{agree_common:.1e}, shared gains vs padded {agree_shared:.1e}, padded vs "
             f"dynamax {agree_dyn:.1e} (max / sd)",
             f"- end to end, `monte_carlo` of {mc_runs} runs x sizes {list(res.sizes)} "
             f"(600 s static + 30 s rate table at {fs:g} Hz each; simulation, filters, Allan "
             f"fits, first-call compilation): {t_mc:.1f} s, {mc_steps / t_mc:.3g} filter "
             "steps per second", ""]
    text = "\n".join(lines)
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as fh:
            fh.write("\n" + text + "\n")


if __name__ == "__main__":
    main()
