"""Monte-Carlo accuracy of the Allan-variance fit against the slope method, allan-variance's
`estimate_parameters` and (scenario a) the exact maximum-likelihood estimate from the raw samples.

Four scenarios, R simulated logs each (fixed seeds), at 100 Hz:
  (a) ARW + RRW, 2^19 samples (1.5 h);
  (b) ARW + bias instability with a resolvable cutoff f0 + RRW, 2^19 samples;
  (c) quantization + ARW + BI + RRW + ramp, 2^22 samples (11.7 h);
  (d) the same five terms with the ramp at its detection limit: R 2/3 of (c)'s in half the
      log (2^21 samples, 5.8 h).
In (a)-(c) each term dominates the ADEV over at least half a decade of tau inside the log's
range and is detected in (almost) every log, so every parameter is identifiable from the curve.
(d) is the study of a term at the edge. Even the efficient estimate of the ramp from the raw
samples, the rate's mean slope (omega(T) - omega(0)) / T under the random walk, has a standard
error of K / sqrt(T) = 0.35 R; from the Allan variance it is 0.45 R, so an information
criterion drops R in a third of the logs. A dropped term counts as an error of -1, so there
the selecting fit's RMSE of R is above the peers' (who always report a number); the row told
the terms shows the fit itself.
Terms a log cannot resolve at all are dropped by the term selection (see the Table 3
reproduction in `gyrojax demo`).
For every parameter: relative bias and RMSE of each method, and the coverage of our 95%
intervals. All methods see the same logs; the peers get the same Allan variance we fit.

Usage: python benchmarks/bench_fit_accuracy.py [--runs 50] [--record]
"""

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import numpy as np

FS = 100.0
SCENARIOS = {  # (parameters in deg/s units, samples, first seed)
    "a": (dict(N=0.02, K=2e-3), 1 << 19, 1000 * ord("a")),
    "b": (dict(N=1e-3, B=2e-3, f0=0.1, K=2e-4), 1 << 19, 1000 * ord("b")),
    "c": (dict(Q=2e-4, N=1e-3, B=1e-3, K=1e-4, R=3e-6), 1 << 22, 1000 * ord("c") + 500),
    # the logs of the records before 2026-12-18, when this was scenario (c)
    "d": (dict(Q=2e-4, N=1e-3, B=1e-3, K=1e-4, R=2e-6), 1 << 21, 1000 * ord("c")),
}


def mle_arw_rrw(x, fs, start):
    """Exact Gaussian ML of (N, K) for white noise plus a random walk, from the raw samples.

    Kalman filter likelihood of x_k = b_k + v_k, b_k = b_{k-1} + w_k, var v = N^2 fs,
    var w = K^2 / fs, the initial bias diffuse (its first observation fixes it), maximised by
    BFGS in log parameters.
    """
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    x = jnp.asarray(x)

    def nll(log_nk, _):
        r = jnp.exp(2 * log_nk[0]) * fs
        q = jnp.exp(2 * log_nk[1]) / fs

        def step(carry, z):
            b, p = carry
            p = p + q
            s = p + r
            e = z - b
            k = p / s
            return (b + k * e, (1 - k) * p), jnp.log(s) + e * e / s

        (_, _), terms = jax.lax.scan(step, (x[0], r), x[1:])
        return 0.5 * jnp.sum(terms)

    sol = optx.minimise(nll, optx.BFGS(rtol=1e-9, atol=1e-9), jnp.log(jnp.asarray(start)),
                        max_steps=200, throw=False)
    return np.exp(np.asarray(sol.value))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--batch", type=int, default=10, help="logs fitted together (vmapped)")
    ap.add_argument("--criterion", default="bic", choices=["bic", "aic"])
    ap.add_argument("--scenarios", default="abcd", help="which scenarios to run, e.g. 'b'")
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()
    if not 1 <= args.runs <= 500:  # (c)'s seeds start 500 after (d)'s
        ap.error(f"--runs must be 1-500, got {args.runs}")
    if not args.scenarios or set(args.scenarios) - set(SCENARIOS):
        ap.error(f"--scenarios must be letters from {''.join(SCENARIOS)}, got {args.scenarios!r}")

    import jax
    from allan_variance import estimate_parameters

    import fitting
    import gyrojax as gj

    lines = [f"### bench_fit_accuracy.py: {args.runs} logs per scenario at "
             f"{FS:g} Hz, term selection by {args.criterion.upper()}, "
             f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores",
             ""]
    t_start = time.perf_counter()
    for name, (truth, n_samples, seed0) in SCENARIOS.items():
        if name not in args.scenarios:
            continue
        params = gj.NoiseParams(**truth)
        est = {"gyrojax fit": [], "gyrojax fit, model-averaged": [],
               "gyrojax fit, the scenario's terms given": [], "slope method": [],
               "allan-variance": [], "MLE": []}
        covered, covered_avg, covered_given = [], [], []
        given = tuple(t for t in truth if t != "f0")
        kept = []
        for b0 in range(0, args.runs, args.batch):
            keys = [jax.random.key(seed0 + i) for i in range(b0, min(b0 + args.batch, args.runs))]
            logs = np.stack([np.asarray(gj.simulate(k, params, FS, n_samples)) for k in keys], 1)
            av = gj.allan_variance(logs, FS)
            fits = fitting.fit_allan(av, throw=False, criterion=args.criterion)
            # the same fit told the terms (no selection): its accuracy without the selection's
            for fit in fitting.fit_allan(av, terms=given, select=False, throw=False):
                ok = isinstance(fit, fitting.AllanFit)
                est["gyrojax fit, the scenario's terms given"].append(
                    {t: float(getattr(fit.params, t)) if ok else np.nan for t in truth})
                covered_given.append({t: ok and float(getattr(fit.ci_low, t)) <= v <= float(
                    getattr(fit.ci_high, t)) for t, v in truth.items()})
            for c, fit in enumerate(fits):
                if isinstance(fit, str):
                    est["gyrojax fit"].append({t: np.nan for t in truth})
                    covered.append({t: False for t in truth})
                    covered_avg.append({t: False for t in truth if t != "f0"})
                    continue
                kept.append(fit.terms)
                est["gyrojax fit"].append({t: float(getattr(fit.params, t)) for t in truth})
                # a dropped term's interval is [0, its upper bound]
                covered.append({t: float(getattr(fit.ci_low, t)) <= v <= float(
                    getattr(fit.ci_high if t in fit.terms or t == "f0" else fit.upper, t))
                    for t, v in truth.items()})
                est["gyrojax fit, model-averaged"].append(
                    {t: float(getattr(fit.averaged, t)) for t in truth if t != "f0"})
                covered_avg.append({t: float(getattr(fit.averaged_low, t)) <= v <= float(
                    getattr(fit.averaged_high, t)) for t, v in truth.items() if t != "f0"})
                sm = fitting.slope_method(av, c)
                est["slope method"].append({t: float(getattr(sm, t)) for t in truth if t != "f0"})
                pe, _ = estimate_parameters(np.asarray(av.tau), np.asarray(av.avar[:, c]))
                names = {"Q": "quantization", "N": "white", "B": "flicker", "K": "walk",
                         "R": "ramp"}
                est["allan-variance"].append({t: float(pe[names[t]]) for t in truth if t != "f0"})
                if name == "a":
                    n_k = mle_arw_rrw(logs[:, c], FS, [truth["N"], truth["K"]])
                    est["MLE"].append({"N": n_k[0], "K": n_k[1]})
        lines += [f"**Scenario ({name})**: " + ", ".join(f"{k} = {v:g}" for k, v in truth.items())
                  + f" (deg/s units), {n_samples:,} samples. Terms kept by the fit: "
                  + ", ".join(f"{'+'.join(t)} x{kept.count(t)}" for t in sorted(set(kept))), "",
                  "| parameter | method | rel. bias | rel. RMSE | 95% coverage |",
                  "|---|---|---|---|---|"]
        for t, v in truth.items():
            for method, rows in est.items():
                vals = np.array([r[t] for r in rows if t in r], dtype=float)
                if vals.size == 0:
                    continue
                rel = np.where(np.isfinite(vals), vals / v - 1, np.nan)
                bias, rmse = np.nanmean(rel), np.sqrt(np.nanmean(rel**2))
                cov = {"gyrojax fit": covered, "gyrojax fit, model-averaged": covered_avg,
                       "gyrojax fit, the scenario's terms given": covered_given}.get(method)
                cov = f"{100 * np.mean([c[t] for c in cov]):.0f}%" if cov else ""
                lines.append(f"| {t} | {method} | {bias:+.3f} | {rmse:.3f} | {cov} |")
        lines.append("")
        print(f"scenario ({name}) done after {time.perf_counter() - t_start:.0f} s", flush=True)
    lines.append(f"Total time {time.perf_counter() - t_start:.0f} s. Relative errors are "
                 "estimate / truth - 1; a term the fit dropped counts as 0 (error -1), and as "
                 "covered when the truth lies below its upper bound (`AllanFit.upper`). f0 is "
                 "counted as covered when the interval (or the lower bound of an unresolved "
                 "cutoff) contains it. The model-averaged estimate (`AllanFit.averaged`) "
                 "weights every candidate term set by exp(-BIC / 2); its interval is "
                 "Buckland's unconditional one. \"The scenario's terms given\" is "
                 "`fit_allan(terms=<the simulated terms>, select=False)`: no term selection "
                 "(the bias instability still as a plateau or with a fitted f0, whichever fits "
                 "better), what a user who knows the terms would run.")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    _ = np
    main()
