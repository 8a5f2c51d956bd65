"""Fault detection and exclusion in the array filter: false alarms, detection delay, the fused
rate after exclusion, and the cost per step.

Logs are drawn from the filter's own model (`GyroArrayModel.simulate`): 8 gyros at 100 Hz,
N 0.02 u/sqrt(Hz), K 2e-3 u/s/sqrt(Hz), q_omega 4 u^2/s^3 (u: deg/s, say). Measured:

- False alarms: on logs without a fault, the exclusions that start per gyro-sample at which
  the gyro was healthy, against `p_false_alarm` (1e-3, 1e-4, 1e-6), with their Poisson
  standard error, and by test.
- Detection delay: a bias step or a ramp on gyro 3 from sample 5000, 24 logs per size
  (vmapped), p 1e-6: the mean and median delay of the first exclusion of gyro 3, and the
  logs where it was missed, beside the tests' theory. The theory runs the filter on the fault
  alone (it is linear: the mean of the innovations under the fault), which gives the mean
  shift d_t of gyro 3's parity residual in standard deviations; the upper CUSUM and the
  outlier test, driven by the same samples u_t ~ N(d_t, 1), are then one Markov chain on a
  grid of CUSUM values (Brook and Evans 1972), started from its law without a fault, whose
  first passage gives the probability of an alarm within the log and the mean delay. (The
  lower CUSUM and the variance statistic are left out of it: they rarely fire first here.)
- The fused rate after a fault (step, ramp, stuck, noise burst x100 in variance, NaN run) on
  a moving rate with a rest first: its RMSE over the samples after the fault against the
  filter given only the 7 healthy gyros (the floor: within 10%), and the filter without
  detection.
- Cost per step on a log of 10^6 samples without a fault: the filter with detection against
  the filter without, which reuses its converged gain (detection: while no gyro is
  excluded), at p 1e-6 (its false alarms' exclusions included: the gain follows each changed
  mask until it has settled again) and at p 1e-9 (none expected); what one exclusion costs,
  from the difference; and the full recursion that a mask, or `converged_gain=False`, takes,
  without and with detection.

Usage: python benchmarks/bench_faults.py [--plot PNG] [--record] [--quick] [--cost]
"""

import argparse
import datetime
import math
import platform
import time
from pathlib import Path
from statistics import NormalDist

import numpy as np

FS, N_WHITE, K_RRW, Q_OMEGA, GYROS = 100.0, 0.02, 2e-3, 4.0, 8
FAULTY, ONSET = 3, 5000


def model(n=GYROS):
    import gyrojax as gj

    return gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, N_WHITE),
                                                       K=np.full(n, K_RRW)),
                                        FS, Q_OMEGA, bias_sd=0.5, omega_sd=1.0)


def false_alarms(plan):
    """Per p: (starts per healthy gyro-sample, its standard error, starts by kind)."""
    import gyrojax as gj
    from gyrojax._faults import KINDS

    rows = []
    for p, t_len in plan:
        z, _ = model().simulate(int(-math.log10(p)), t_len)
        r = gj.kalman_filter(model(), z, fault_detection=True, p_false_alarm=p)
        excluded = np.asarray(r.excluded)
        started = np.asarray(r.fault_started)
        healthy = np.sum(~np.vstack([np.zeros((1, GYROS), bool), excluded[:-1]]))
        count = int(np.sum(started > 0))
        by_kind = {k: int(np.sum(started == i + 1)) for i, k in enumerate(KINDS[:4])}
        rows.append((p, t_len, count, healthy, by_kind))
    return rows


def residual_shift(fault):
    """d_t: the mean of the faulty gyro's parity residual in its standard deviations, from
    the filter run on the fault alone (T,) [u] (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    import gyrojax as gj
    from gyrojax._faults import innovation_cov, parity

    m = model()
    t_len = fault.size
    z = np.zeros((t_len, GYROS))
    z[:, FAULTY] = fault
    r = gj.kalman_filter(m, z, full=True)
    f, q, _, rr = (np.asarray(a) for a in m.discrete())
    fd = np.diagonal(f)
    x_prior = np.vstack([np.asarray(m.x0)[None], fd * np.asarray(r.mean)[:-1]])
    p_prior = np.concatenate([np.asarray(m.P0)[None],
                              np.outer(fd, fd) * np.asarray(r.cov)[:-1] + q])
    e = z - x_prior[:, :GYROS] - x_prior[:, GYROS:]
    cov = jax.vmap(innovation_cov, in_axes=(0, None))(jnp.asarray(p_prior), jnp.asarray(rr))
    u, _ = jax.vmap(parity, in_axes=(0, 0, None))(jnp.asarray(e), cov,
                                                  jnp.ones(GYROS, bool))
    return np.asarray(u)[:, FAULTY]


def theory_delay(shift, p, bins: int = 300):
    """The first alarm's law for the mean shift `shift` [sd] (from the onset on): the upper
    CUSUM and the outlier test as one Markov chain on a grid of `bins` CUSUM values (Brook
    and Evans), started from its law without a fault. Returns (P(alarm within the shift's
    samples), the mean delay [samples] of the alarms within them)."""
    from gyrojax._faults import CUSUM_SHIFT, FaultTests

    tests = FaultTests.for_rate(p)
    c, h, k = tests.outlier, tests.cusum, CUSUM_SHIFT
    w = h / (bins - 0.5)  # bin i holds the CUSUM values around i w; the last ends at h
    centres = np.arange(bins) * w
    offsets = np.arange(-(bins - 1), bins)  # j - i
    phi = np.vectorize(NormalDist().cdf)

    def step_matrix(d):
        """T[i, j]: from bin i to bin j without an alarm, for one sample of mean d."""
        lo = np.clip((offsets - 0.5) * w + k, -c, c)
        hi = np.clip((offsets + 0.5) * w + k, -c, c)
        band = phi(hi - d) - phi(lo - d)  # u in [lo, hi): the CUSUM moves by j - i bins
        t = band[offsets.size // 2 + (np.arange(bins)[None, :] - np.arange(bins)[:, None])]
        top0 = np.clip(0.5 * w - centres + k, -c, c)  # into bin 0, the max(0, .) included
        t[:, 0] = phi(top0 - d) - phi(-c - d)
        return t

    law = np.zeros(bins)
    law[0] = 1.0
    quiet = step_matrix(0.0)
    for _ in range(2000):  # the law before the fault, given no alarm
        law = law @ quiet
        law /= law.sum()
    alarm_at = np.empty(shift.size)
    alive = 1.0
    cache = {}
    for t, d in enumerate(np.abs(shift)):
        key = round(float(d), 3)
        if key not in cache:
            cache[key] = step_matrix(key)
        law = law @ cache[key]
        now = law.sum()
        alarm_at[t] = alive - now
        alive = now
    found = 1.0 - alive
    mean = float(np.sum(np.arange(shift.size) * alarm_at) / found) if found > 0 else np.nan
    return found, mean


def delays(kind, sizes, runs, p):
    """Per size: (the measured delays [samples], missed, the theory's delay, t_c)."""
    import jax

    import gyrojax as gj

    t_len = ONSET + 10_000
    m = model()
    out = []
    for size in sizes:
        tail = np.arange(t_len - ONSET, dtype=np.float64)
        fault = np.zeros(t_len)
        fault[ONSET:] = size if kind == "step" else size * tail / FS
        zs = np.stack([m.simulate(1000 + i, t_len)[0] for i in range(runs)]) + fault[None, :,
                                                                                     None] * (
            np.arange(GYROS) == FAULTY)[None, None, :]
        started = jax.jit(jax.vmap(lambda z: gj.kalman_filter(
            m, z, fault_detection=True, p_false_alarm=p).fault_started))(zs)
        started = np.asarray(started)[:, ONSET:, FAULTY]
        hit = started.any(axis=1)
        first = np.argmax(started > 0, axis=1).astype(float)
        found, theory = theory_delay(residual_shift(fault)[ONSET:], p)
        out.append((size, first[hit], int((~hit).sum()), theory, found))
    return out


# the faults of the RMSE table: (kind, size, samples; None to the end)
FAULTS = {"step 0.3": ("step", 0.3, None), "ramp 0.02/s": ("ramp", 0.02, None),
          "stuck": ("stuck", 0.0, None), "noise x100": ("noise", 10 * N_WHITE * np.sqrt(FS), 3000),
          "NaN x500": ("nan", 0.0, 500)}


def after_exclusion(runs):
    """Per fault kind: RMSE ratios (detection / healthy-only, no detection / healthy-only)
    over the runs, and an example run for the figure."""
    import gyrojax as gj

    t_len = ONSET + 10_000
    rest = np.arange(t_len) < 1000
    omega = np.where(rest, 0.0, 20 * np.sin(2 * np.pi * np.arange(t_len) / FS / 8))
    healthy = [j for j in range(GYROS) if j != FAULTY]
    out = {}
    for kind, (name, size, length) in FAULTS.items():
        ratios, plain_ratios = [], []
        for i in range(runs):
            z, _ = model().simulate(2000 + i, t_len, omega=omega)
            bad = gj.inject_fault(z, FAULTY, ONSET, name, size, length=length, fs=FS, seed=i)
            det = gj.kalman_filter(model(), bad, fault_detection=True, at_rest=rest)
            ref = gj.kalman_filter(model(GYROS - 1), z[:, healthy], at_rest=rest)
            plain = gj.kalman_filter(model(), np.nan_to_num(bad), mask=np.isfinite(bad),
                                     at_rest=rest)

            def err(w):
                return float(np.sqrt(np.mean((np.asarray(w)[ONSET:] - omega[ONSET:]) ** 2)))

            ratios.append(err(det.omega) / err(ref.omega))
            plain_ratios.append(err(plain.omega) / err(ref.omega))
            if i == 0:
                example = (omega, det, plain, ref)
        out[kind] = (np.array(ratios), np.array(plain_ratios), example)
    return out


def cost(t_len=1_000_000, t_full=200_000):
    """us/step per array size, best of 3: the converged-gain filter without detection, and
    with detection at p 1e-6 and at p 1e-9 (no false alarm expected in the log: its
    exclusions are counted) on a log of `t_len` samples; the full recursion (a mask, or
    `converged_gain=False`) without and with detection on its first `t_full` samples."""
    import gyrojax as gj

    def best_of_3(z, **kw):
        result = gj.kalman_filter(m, z, **kw)
        result.omega.block_until_ready()
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            gj.kalman_filter(m, z, **kw).omega.block_until_ready()
            best = min(best, time.perf_counter() - t0)
        return best / z.shape[0] * 1e6, result

    rows = []
    for n in (4, 8, 16):
        m = model(n)
        z, _ = m.simulate(5, t_len)
        row = {"plain": best_of_3(z)[0],
               "plain, full": best_of_3(z[:t_full], converged_gain=False)[0],
               "detection, full": best_of_3(z[:t_full], fault_detection=True,
                                            converged_gain=False)[0]}
        for p in (1e-6, 1e-9):
            row[p], result = best_of_3(z, fault_detection=True, p_false_alarm=p)
            row[p, "exclusions"] = sum(ev["kind"] != "nonfinite" for ev in result.faults())
        rows.append((n, row))
    return rows


def plot(path, examples, delay_rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 7), constrained_layout=True)
    omega, det, plain, ref = examples["step 0.3"][2]
    t = np.arange(omega.size) / FS
    window = slice(ONSET - 1500, ONSET + 4000)
    second = np.ones(int(FS)) / FS  # the errors' 1 s running means: the bias a fault leaves

    def smooth(w):
        return np.convolve(np.asarray(w) - omega, second, mode="same")[window]

    a.plot(t[window], smooth(plain.omega), color="C3", lw=1.0, label="without detection")
    a.plot(t[window], smooth(det.omega), color="C0", lw=1.0, label="with detection")
    a.plot(t[window], smooth(ref.omega), color="0.5", lw=1.0, ls="--",
           label="the 7 healthy gyros only")
    out = np.asarray(det.excluded)[:, FAULTY]
    a.fill_between(t[window], 0, 1, where=out[window], color="C1", alpha=0.15,
                   transform=a.get_xaxis_transform(), label=f"gyro {FAULTY} excluded")
    a.axvline(ONSET / FS, color="k", lw=0.8, ls=":")
    a.set(xlabel="time [s]", ylabel="fused rate error, 1 s mean [u]",
          title=f"A bias step of 0.3 u on gyro {FAULTY} of {GYROS} at t = {ONSET / FS:g} s")
    a.legend(loc="upper left", ncol=2, fontsize=8)
    for kind, marker in (("step", "o"), ("ramp", "s")):
        rows = delay_rows[kind]
        sizes = [r[0] for r in rows]
        b.loglog(sizes, [max(np.mean(r[1]), 0.5) if r[1].size else np.nan for r in rows],
                 marker, color="C0" if kind == "step" else "C2", label=f"{kind}: measured mean")
        b.loglog(sizes, [max(r[3], 0.5) for r in rows], "--",
                 color="C0" if kind == "step" else "C2", label=f"{kind}: theory")
    b.set(xlabel="step [u] or ramp [u/s]", ylabel="delay [samples]",
          title="Detection delay, p_false_alarm 1e-6 (24 logs per size)")
    b.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def accuracy_tables(quick: bool):
    """The false alarms, the delays and the fused rate after a fault: (table lines, the
    examples and the delay rows the figure draws)."""
    lines = []
    plan = ([(1e-3, 20_000), (1e-4, 40_000)] if quick else
            [(1e-3, 100_000), (1e-4, 400_000), (1e-6, 2_000_000)])
    lines += ["| p_false_alarm | samples x gyros | exclusions started | per healthy "
              "gyro-sample | / p | outlier / drift / noise / stuck |", "|---|---|---|---|---|---|"]
    for p, t_len, count, healthy, by_kind in false_alarms(plan):
        rate = count / healthy
        lines.append(f"| {p:g} | {t_len:,} x {GYROS} | {count} | {rate:.3g} "
                     f"(s.e. {math.sqrt(max(count, 1)) / healthy:.2g}) | {rate / p:.2f} | "
                     + " / ".join(str(v) for v in by_kind.values()) + " |")
    runs = 6 if quick else 24
    step_sizes = (0.1, 0.2, 0.3, 0.5, 1.0)
    ramp_slopes = (0.005, 0.01, 0.02, 0.05, 0.2)
    delay_rows = {"step": delays("step", step_sizes, runs, 1e-6),
                  "ramp": delays("ramp", ramp_slopes, runs, 1e-6)}
    lines += ["", "| fault | size | detected within 100 s | theory | mean delay [samples] | "
              "theory | median |", "|---|---|---|---|---|---|---|"]
    for kind, unit in (("step", "u"), ("ramp", "u/s")):
        for size, got, missed, theory, found in delay_rows[kind]:
            mean = f"{np.mean(got):.1f}" if got.size else "-"
            median = f"{np.median(got):.0f}" if got.size else "-"
            lines.append(f"| {kind} | {size:g} {unit} | {runs - missed} of {runs} | "
                         f"{found:.2f} | {mean} | {theory:.1f} | {median} |")
    examples = after_exclusion(3 if quick else 10)
    lines += ["", "| fault on 1 of 8 gyros | RMSE after it / healthy-only filter: with "
              "detection, mean (largest) | without detection, mean |", "|---|---|---|"]
    for kind, (ratios, plain_ratios, _) in examples.items():
        lines.append(f"| {kind} | {ratios.mean():.3f} ({ratios.max():.3f}) | "
                     f"{plain_ratios.mean():.2f} |")
    return lines + [""], examples, delay_rows


def cost_table(t_len: int) -> list[str]:
    lines = ["| gyros | without detection [us/step] | detection, p 1e-6 | exclusions | "
             "/ without | detection, p 1e-9 | exclusions | / without | full recursion: "
             "without | with detection | one exclusion costs [ms] | in full-recursion "
             "steps |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, row in cost(t_len, min(t_len, 200_000)):
        plain, det, quiet = row["plain"], row[1e-6], row[1e-9]
        count = row[1e-6, "exclusions"]
        # each exclusion's share of the difference between the two rates' runs [ms]
        each = ((det - quiet) * t_len / 1e3 / count if count and not row[1e-9, "exclusions"]
                else float("nan"))
        lines.append(f"| {n} | {plain:.3f} | {det:.3f} | {count} | {det / plain:.2f} | "
                     f"{quiet:.3f} | {row[1e-9, 'exclusions']} | {quiet / plain:.2f} | "
                     f"{row['plain, full']:.2f} | {row['detection, full']:.2f} | {each:.0f} | "
                     f"{each * 1e3 / row['plain, full']:,.0f} |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plot", help="the figure: a step fault excluded, and the delays")
    ap.add_argument("--record", action="store_true", help="append to benchmarks/RESULTS.md")
    ap.add_argument("--quick", action="store_true", help="short logs (a smoke run)")
    ap.add_argument("--cost", action="store_true", help="only the cost per step")
    args = ap.parse_args()
    if args.cost and args.plot:
        ap.error("--plot draws the accuracy runs, which --cost leaves out")
    import jax

    jax.config.update("jax_enable_x64", True)
    lines = []
    if not args.cost:
        lines, examples, delay_rows = accuracy_tables(args.quick)
    lines += cost_table(40_000 if args.quick else 1_000_000)
    print("\n".join(lines))
    if args.plot:
        plot(args.plot, examples, delay_rows)
    if args.record:
        command = "python benchmarks/bench_faults.py" + (" --cost" if args.cost else "")
        with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(f"\n### Fault detection and exclusion ({datetime.date.today()}, "
                    f"{platform.machine()}, `{command}`)\n\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
