"""Coverage and bias of the Gauss-Markov term's fit on simulated logs: white noise + a
first-order Gauss-Markov rate + a rate random walk at 100 Hz, Tc = 1, 10 and 100 s (the bump
three times the white noise's AVAR at its peak, G = 2 N / sqrt(Tc)), R logs each (fixed
seeds), fitted with the default term selection.

Per Tc: how often G is kept and Tc resolved, the term sets chosen, and for G, Tc and N the
relative bias with its standard error and the relative RMSE of the selected fit, the bias of
the ln estimate (the scale the fit and its intervals work in) for the selected fit, the model
average and the fit told the terms, and the coverage of three 95% intervals: the selected
fit's (`ci_low`/`ci_high`, widened by the selection's uncertainty; a dropped G counting as not
covered), the model-averaged one (`averaged_low`/`averaged_high`) and that of the fit told
the simulated terms N, G, K (`select=False`). A dropped G is also reported as
bench_fit_accuracy.py counts a dropped term: covered when the truth lies below its upper
bound (`AllanFit.upper`, the fit's statement about it), in the column "G by [0, upper]".
The aims (issue 32): G kept, coverage between 90% and 99%, |bias| below one standard error.

`--criterion aic` selects by AIC instead of BIC; `--longest F` fits only the taus whose cluster
size is at most F times the log's length (default 0.5: every tau the Allan variance has; the
last, m = n/2, is a single second difference).

Usage: python benchmarks/bench_fit_markov.py [--runs 50] [--tc 1,10,100] [--criterion bic]
    [--longest 0.5] [--record]
"""

import argparse
import datetime
import os
import platform
import time
from collections import Counter
from pathlib import Path

import numpy as np

FS = 100.0
N = 0.005
# Tc [s]: samples (0.7-11.7 h). K = 1e-5 crosses the bump at 25 Tc (2500 s for Tc = 100 s):
# the log reaches half a decade beyond, or a plateau B describes the bump as well
CASES = {1.0: 1 << 18, 10.0: 1 << 19, 100.0: 1 << 22}


def log_bias(estimates, truth):
    """Mean of ln(estimate / truth) with its standard error, over the finite positive ones."""
    r = np.asarray(estimates, float) / truth
    r = np.log(r[np.isfinite(r) & (r > 0)])
    if len(r) < 2:
        return "n/a"
    return f"{r.mean():+.3f} ({r.std(ddof=1) / np.sqrt(len(r)):.3f})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--batch", type=int, default=10, help="logs fitted together")
    ap.add_argument("--tc", default=",".join(f"{t:g}" for t in CASES),
                    help="correlation times [s] to run, of %(default)s")
    ap.add_argument("--criterion", default="bic", choices=["bic", "aic"])
    ap.add_argument("--longest", type=float, default=0.5,
                    help="fit the taus with m <= this fraction of the log's samples")
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()
    if not 0 < args.longest <= 0.5:
        ap.error(f"--longest must be in (0, 0.5], got {args.longest:g}")

    wanted = {float(t) for t in args.tc.split(",")}
    if not wanted <= set(CASES):
        ap.error(f"--tc: each of {sorted(wanted)} must be one of {sorted(CASES)}")

    import jax

    import fitting
    import gyrojax as gj

    options = "".join(
        ([f"selection by {args.criterion.upper()}, "] if args.criterion != "bic" else [])
        + ([f"taus with m <= {args.longest:g} n, "] if args.longest < 0.5 else []))
    lines = [f"### bench_fit_markov.py: {args.runs} logs per Tc at {FS:g} Hz, {options}"
             f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores", "",
             "| Tc [s] | G kept | Tc resolved | parameter | rel. bias (s.e.) | rel. RMSE | "
             "bias of ln (s.e.): selected / model-averaged / terms given | "
             "95% coverage: selected / model-averaged / terms given | G by [0, upper] |",
             "|---|---|---|---|---|---|---|---|---|"]
    chosen = []
    t0 = time.perf_counter()
    for tc, n_samples in CASES.items():
        if tc not in wanted:
            continue
        truth = gj.NoiseParams(N=N, G=2 * N / np.sqrt(tc), Tc=tc, K=1e-5)
        est = {t: [] for t in ("G", "Tc", "N")}
        est_avg, est_given = ({t: [] for t in est} for _ in range(2))
        cover = {(kind, t): [] for kind in ("sel", "avg", "given") for t in est}
        kept = resolved = 0
        by_upper = []  # G inside its interval, or below its upper bound where dropped
        sets = Counter()

        def covered(low, high, t):
            return float(getattr(low, t)) <= float(getattr(truth, t)) <= float(getattr(high, t))

        for b0 in range(0, args.runs, args.batch):
            seeds = range(10_000 * int(tc) + b0, 10_000 * int(tc) + min(b0 + args.batch,
                                                                         args.runs))
            logs = np.stack([np.asarray(gj.simulate(jax.random.key(s), truth, FS, n_samples))
                             for s in seeds], 1)
            allan = gj.allan_variance(logs, FS)
            kept_taus = int(np.sum(np.asarray(allan.m) <= args.longest * n_samples))
            if kept_taus < len(allan.tau):
                allan = allan._with(per_tau=lambda a: a[:kept_taus],
                                    per_point=lambda a: a[:kept_taus])
            selected = fitting.fit_allan(allan, criterion=args.criterion, throw=False)
            given = fitting.fit_allan(allan, terms=("N", "G", "K"), select=False,
                                      criterion=args.criterion, throw=False)
            for fit, told in zip(selected, given):
                for t in est:
                    cover["given", t].append(not isinstance(told, str) and covered(
                        told.ci_low, told.ci_high, t))
                    est_given[t].append(np.nan if isinstance(told, str)
                                        else float(getattr(told.params, t)))
                if isinstance(fit, str):
                    sets[fit] += 1
                    by_upper.append(False)
                    for t in est:
                        est[t].append(np.nan)
                        est_avg[t].append(np.nan)
                        cover["sel", t].append(False)
                        cover["avg", t].append(False)
                    continue
                sets["+".join(fit.terms)] += 1
                kept += "G" in fit.terms
                by_upper.append(covered(fit.ci_low, fit.ci_high, "G") if "G" in fit.terms
                                else float(truth.G) <= float(fit.upper.G))
                resolved += fit.tc_resolved
                for t in est:
                    est[t].append(float(getattr(fit.params, t)) if "G" in fit.terms or t == "N"
                                  else np.nan)
                    cover["sel", t].append(covered(fit.ci_low, fit.ci_high, t))
                    cover["avg", t].append(covered(fit.averaged_low, fit.averaged_high, t))
                    est_avg[t].append(float(getattr(fit.averaged, t)))
        chosen.append(f"Tc = {tc:g} s: " + ", ".join(f"{k} x{v}" for k, v in sets.most_common()))
        for t in est:
            rel = np.asarray(est[t]) / float(getattr(truth, t)) - 1
            ok = rel[np.isfinite(rel)]
            se = ok.std(ddof=1) / np.sqrt(len(ok)) if len(ok) > 1 else np.nan
            cov = " / ".join(f"{100 * np.mean(cover[k, t]):.0f}%" for k in ("sel", "avg", "given"))
            ln_bias = " / ".join(log_bias(e, float(getattr(truth, t)))
                                 for e in (est[t], est_avg[t], est_given[t]))
            lines.append(f"| {tc:g} | {kept}/{args.runs} | {resolved}/{args.runs} | {t} | "
                         f"{ok.mean():+.3f} ({se:.3f}) | {np.sqrt(np.mean(ok**2)):.3f} | "
                         f"{ln_bias} | {cov} | "
                         f"{f'{100 * np.mean(by_upper):.0f}%' if t == 'G' else ''} |")
    lines += ["", "Terms kept: " + "; ".join(chosen) + "."]
    lines += ["", f"{time.perf_counter() - t0:.0f} s in all."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.record:
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
