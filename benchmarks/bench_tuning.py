"""Speed of learned noise tuning (`fitting.tune_filter`) against a naive JAX Kalman-filter loss.

On one simulated rate-table log of the paper's two AM-GYRO V02 (N = 2, T = 10^5 steps at
1 kHz, default): the value and gradient of the tracking loss (and of the innovation NLL) as
`tune_filter` computes them (checkpointed two-level scan, structured H rows, per-step
rematerialisation) and as a plain matrix-form filter written in a few lines of `jax.numpy`
with `jax.grad` through an ordinary `lax.scan` (the peer: what one writes first). Both are
jitted, warmed up, and timed as the best of `--repeat` calls; their values and gradients are
checked against each other first. Then `tune_filter` runs to convergence (tracking and NLL;
compile and the scores at the optimum included in their time) as one BFGS solve, without its
validation refits and simulated logs (`validation_every=0, noise_logs=0`), and BFGS
(optimistix, the same settings) with the Hessian at the optimum on the naive loss for the
tracking case: the same work both ways.

Usage: python benchmarks/bench_tuning.py [--steps 100000] [--repeat 5] [--record]
"""

import argparse
import datetime
import math
import os
import platform
import time
from pathlib import Path

import numpy as np


def _best(f, *args, repeat=5):
    import jax

    jax.block_until_ready(f(*args))  # compile / warm up
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _naive_loss(model, z, truth, burn_in):
    """The textbook filter in matrix form, no checkpointing: (tracking MSE, NLL per sample)."""
    import jax
    import jax.numpy as jnp

    f, q, h, r = model.discrete()
    eye = jnp.eye(f.shape[0])

    def step(carry, inp):
        x, p = carry
        zk, tk, k = inp
        s = h @ p @ h.T + r
        gain = jnp.linalg.solve(s, h @ p).T
        e = zk - h @ x
        x = x + gain @ e
        p = (eye - gain @ h) @ p
        err = jnp.where(k >= burn_in, x[-1] - tk, 0.0)
        nll = jnp.linalg.slogdet(s)[1] + e @ jnp.linalg.solve(s, e)
        return (f @ x, f @ p @ f.T + q), (err * err, nll)

    t_len = z.shape[0]
    _, (sq, nll) = jax.lax.scan(step, (model.x0, model.P0), (z, truth, jnp.arange(t_len)))
    return jnp.sum(sq) / (t_len - burn_in), jnp.sum(nll) / t_len


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import optimistix as optx

    import gyrojax as gj
    from fitting import tune_filter
    from fitting._tune import PRIOR_WEIGHT, _flat, _loss_parts, _with_theta
    from gyrojax import _rate_experiment as rx

    fs = 1000.0
    t_len = args.steps
    z, truth, params = rx.simulate_paper_rate_table(jax.random.key(0), duration=t_len / fs, fs=fs)
    z, truth = z[:t_len], truth[:t_len]
    burn_in = int(2 * fs)
    model = gj.GyroArrayModel.from_noise(params, fs, rx.default_q_omega(z, fs, params))
    theta = jnp.log(jnp.asarray(_flat(model)))

    # tune_filter's loss, exactly as it pads and weighs the log
    chunk = max(int(math.ceil(math.sqrt(t_len))), 1)
    pad = (-t_len) % chunk
    scored = jnp.concatenate([jnp.arange(t_len) >= burn_in, jnp.zeros(pad, bool)])
    zp = jnp.concatenate([jnp.asarray(z), jnp.zeros((pad, 2))])
    tp = jnp.concatenate([jnp.asarray(truth), jnp.zeros(pad)])
    vp = jnp.concatenate([jnp.ones(t_len, bool), jnp.zeros(pad, bool)])

    def ours(which, structured=True):
        def loss(th):
            err, nll = _loss_parts(_with_theta(model, th), zp, tp, vp, chunk, structured)
            if which == 0:
                return jnp.sum(jnp.where(scored, err * err, 0.0)) / (t_len - burn_in)
            return jnp.sum(nll) / t_len
        return jax.jit(jax.value_and_grad(loss))

    def naive(which):
        zz, tt = jnp.asarray(z), jnp.asarray(truth)
        return jax.jit(jax.value_and_grad(
            lambda th: _naive_loss(_with_theta(model, th), zz, tt, burn_in)[which]))

    lines = [f"### bench_tuning.py: T = {t_len:,} steps, N = 2, {datetime.date.today()}, "
             f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}, "
             f"{jax.devices()[0].platform}, load average {os.getloadavg()[0]:.1f} at the "
             "start", "",
             "One loss value + gradient (compiled, best of "
             f"{args.repeat}; the naive peer: a matrix-form filter and `jax.grad` through a "
             "plain `lax.scan`):", "",
             "| loss | implementation | seconds | us/step | vs naive |", "|---|---|---|---|---|"]
    for which, name in ((0, "tracking"), (1, "nll")):
        f_ours, f_naive = ours(which), naive(which)
        (v1, g1), (v2, g2) = f_ours(theta), f_naive(theta)
        rel_v = abs(float(v1) - float(v2)) / abs(float(v2))
        rel_g = float(jnp.max(jnp.abs(g1 - g2)) / jnp.max(jnp.abs(g2)))
        assert rel_v < 1e-6 and rel_g < 1e-6, (name, rel_v, rel_g)  # Joseph vs (I - KH) P
        t_ours = _best(f_ours, theta, repeat=args.repeat)
        t_white = _best(ours(which, structured=False), theta, repeat=args.repeat)
        t_naive = _best(f_naive, theta, repeat=args.repeat)
        for impl, t in (("gyrojax (tune_filter's loss)", t_ours),
                        ("gyrojax, whitened dense rows", t_white),
                        ("naive jax.grad", t_naive)):
            lines.append(f"| {name} | {impl} | {t:.3f} | {t / t_len * 1e6:.2f} | "
                         f"{t_naive / t:.1f}x |")
        lines.append(f"| {name} | (value / gradient agreement, max rel.) | {rel_v:.1e} / "
                     f"{rel_g:.1e} | | |")
        print(f"{name} value+grad done", flush=True)

    lines += ["", "Full tuning to convergence (BFGS, rtol 1e-7; compile and the scores at the "
              "optimum included):", "",
              "| run | seconds | status | steps | evaluations | s per evaluation | "
              "us/step per evaluation |", "|---|---|---|---|---|---|---|"]
    for loss in ("tracking", "nll"):
        t0 = time.perf_counter()
        res = tune_filter(model, z, truth, loss, burn_in=burn_in, validation_every=0,
                          noise_logs=0)
        wall = time.perf_counter() - t0
        n_eval = len(res.loss_history)
        lines.append(f"| tune_filter, loss={loss!r} | {wall:.1f} | {res.status[:40]} | "
                     f"{res.steps} | {n_eval} | {wall / n_eval:.2f} | "
                     f"{wall / n_eval / t_len * 1e6:.2f} |")
        if loss == "tracking":
            t_ours_full = wall
        print(f"tune_filter {loss} done", flush=True)

    # the peer for the whole run: the same BFGS and Hessian on the naive tracking loss (N_1 held)
    zz, tt = jnp.asarray(z), jnp.asarray(truth)
    mse0 = float(_naive_loss(model, zz, tt, burn_in)[0])
    count = []

    def objective(phi, _):
        th = jnp.concatenate([theta[:1], phi])
        v = _naive_loss(_with_theta(model, th), zz, tt, burn_in)[0] / mse0
        jax.debug.callback(lambda x: count.append(float(x)), v)
        return v

    def penalised(phi, args):  # tune_filter's weak prior centred on the start, as it uses
        return objective(phi, args) + PRIOR_WEIGHT * jnp.sum((phi - theta[1:]) ** 2)

    t0 = time.perf_counter()
    sol = optx.minimise(penalised, optx.BFGS(rtol=1e-7, atol=1e-9), theta[1:], max_steps=200,
                        throw=False)
    n_eval = len(count)
    jax.block_until_ready(jax.jit(jax.hessian(lambda p: objective(p, None)))(sol.value))
    wall = time.perf_counter() - t0
    status = "success" if sol.result == optx.RESULTS.successful else "not converged"
    lines.append(f"| the same BFGS + Hessian on the naive tracking loss | {wall:.1f} | {status} "
                 f"| {int(sol.stats['num_steps'])} | {n_eval} | {wall / n_eval:.2f} | "
                 f"{wall / n_eval / t_len * 1e6:.2f} |")
    lines += ["", f"Full tracking tuning: tune_filter {wall / t_ours_full:.1f}x faster than the "
              "naive loss under the same solver.", ""]
    text = "\n".join(lines)
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as fh:
            fh.write("\n" + text + "\n")


if __name__ == "__main__":
    main()
