"""Human-readable views of fits: the figure note, the Kalibr file, the paper's Table 3 layout."""

import math

import numpy as np

from gyrojax import units

from ._allan_fit import AllanFit


def fit_note(fit: AllanFit, unit: str) -> str:
    """The fitted terms in datasheet units with their intervals, one per line."""
    ds = fit.to_datasheet(unit)
    pct = f"{100 * fit.confidence:g}%"
    lines = [f"fit: {'+'.join(fit.terms)}  ({pct} intervals, chi2/dof {fit.chi2:.0f}/{fit.dof})"]
    for term in fit.terms:
        v, lo, hi, u = ds[term]
        lines.append(f"{term} = {v:.3g} [{lo:.3g}, {hi:.3g}] {u}")
    upper = units.to_datasheet(fit.upper, unit)
    for term in ("N", "B", "K"):
        bound = float(getattr(upper, term))
        if term not in fit.terms and np.isfinite(bound):
            lines.append(f"{term} not resolved: < {bound:.3g} "
                         f"{units.datasheet_units(unit)[term]}")
    if "B" in fit.terms:
        v, lo, hi, _ = ds["f0"]
        lines.append(f"f0 = {v:.3g} [{lo:.3g}, {hi:.3g}] Hz" if fit.f0_resolved
                     else f"f0 unresolved: > {lo:.3g} Hz")
    if "G" in fit.terms:
        v, lo, hi, _ = ds["Tc"]
        lines.append(f"Tc = {v:.3g} [{lo:.3g}, {hi:.3g}] s" + (
            "" if fit.tc_resolved else " (outside the taus: G, Tc not told apart)"))
    lines.append(f"median |ln(model/AVAR)| {fit.median_abs_log:.3f}, largest "
                 f"{fit.max_abs_log:.2f}")
    if fit.status.startswith("misfit"):
        lines.append("MISFIT: the model does not describe this curve")
    elif fit.misspecified:
        lines.append(f"model not exact (chi2/dof {fit.chi2 / fit.dof:.3g}): discrepancy "
                     f"{fit.discrepancy:.2g} in ln AVAR")
    return "\n".join(lines)


# The longest interval between a visual-inertial estimator's updates (a 10 Hz camera): a
# Gauss-Markov term correlated for less is white noise to it, one correlated for longer a drift
_ESTIMATOR_HORIZON = 0.1  # [s]


def kalibr_values(fit: AllanFit, unit: str) -> dict:
    """Kalibr N and K of one axis [SI]: `gyroscope_noise_density` and `gyroscope_random_walk`
    for a gyro, `accelerometer_...` for an accelerometer (`unit` an acceleration). An
    unresolved K is replaced by its upper bound (`fit.upper.K`; failing that,
    sqrt(3 AVAR(tau_max) / tau_max), the largest random walk the longest tau allows): a filter
    tuned with K = 0 would trust its bias forever. An unresolved N likewise (failing its bound,
    sqrt(AVAR(tau_min) tau_min)): Kalibr divides by the noise density. A Gauss-Markov term adds
    its short-term drift, the random walk of K^2 = 2 G^2 / Tc it follows up to Tc, to the
    random walk (Kalibr's bias has no other model); one correlated for less than
    `_ESTIMATOR_HORIZON` is white noise to the estimator, and adds its long-term density
    N^2 = 2 G^2 Tc to the noise density instead. The bias instability B is never written
    into the random walk."""
    density, walk = units.kalibr_names(unit)
    si = units.si_unit(unit)
    k = fit.to_kalibr(unit)
    note = ""
    if "K" not in fit.terms:
        k_bound = float(fit.upper.K)
        how = "its upper confidence bound"
        if not np.isfinite(k_bound):
            tau, avar = float(fit.tau[-1]), float(fit.avar[-1])
            k_bound = math.sqrt(3.0 * avar / tau)
            how = "the largest value the longest tau allows"
        k[walk] = float(units.convert_rate(k_bound, unit, si))
        note = f"K not resolved by this log: {how}"
    g, tc = (float(fit.params.G), float(fit.params.Tc)) if "G" in fit.terms else (0.0, 0.0)
    if "G" in fit.terms and tc >= _ESTIMATOR_HORIZON:
        # Kalibr's bias is a random walk: a Gauss-Markov term drifts like one with K^2 =
        # 2 G^2 / Tc up to Tc, and a filter told less would trust its bias too long
        k[walk] = math.hypot(k[walk], float(units.convert_rate(math.sqrt(2.0 * g * g / tc),
                                                               unit, si)))
        note = (note + "; " if note else "") + (
            "random walk includes the Gauss-Markov term's drift, sqrt(2 G^2 / Tc)")
    if "N" not in fit.terms:  # Kalibr divides by it: an unresolved N enters at its bound too
        n_bound = float(fit.upper.N)
        how = "its upper confidence bound"
        if not np.isfinite(n_bound):
            tau, avar = float(fit.tau[0]), float(fit.avar[0])
            n_bound = math.sqrt(avar * tau)
            how = "the largest value the shortest tau allows"
        k[density] = float(units.convert_rate(n_bound, unit, si))
        note = (note + "; " if note else "") + f"N not resolved by this log: {how}"
    if "G" in fit.terms and tc < _ESTIMATOR_HORIZON:
        # correlated for less than an estimator's update interval: over every interval it
        # integrates, the term averages out like white noise of density sqrt(2 G^2 Tc)
        k[density] = math.hypot(k[density], float(units.convert_rate(math.sqrt(2.0 * g * g * tc),
                                                                     unit, si)))
        note = (note + "; " if note else "") + (
            f"noise density includes the Gauss-Markov term (Tc {tc:.3g} s, shorter than "
            f"{_ESTIMATOR_HORIZON:g} s: white over an update interval), sqrt(2 G^2 Tc)")
    return {**k, "unit": dict(zip((density, walk), units.kalibr_units(unit))), "note": note}


def kalibr_yaml(source: str, axes: dict, fs: float, topic: str | None = None,
                inflate: float | None = None) -> str:
    """A Kalibr `imu.yaml` (see `fitting._configs`); kept for the gyro-only callers."""
    from ._configs import estimator_config

    return estimator_config("kalibr", source, axes, fs, topic=topic, inflate=inflate)[1]


def table3(truth: dict, fits: dict, slope: dict, unit: str, axes) -> str:
    """The paper's Table 3 layout (N deg/sqrt(h), K deg/h/sqrt(h), B deg/h), one column per axis:
    truth, our estimate with its interval, the slope method's read-off."""
    rows = [("Angle Random Walk (N) [deg/sqrt(h)]", "N"), ("Rate Random Walk (K) [deg/h/sqrt(h)]",
                                                          "K"), ("Bias Stability (B) [deg/h]", "B")]
    head = "| noise | " + " | ".join(f"{a} truth | {a} gyrojax (95%) | {a} slope" for a in axes)
    out = [head + " |", "|---" * (1 + 3 * len(axes)) + "|"]
    for label, term in rows:
        cells = [label]
        for a in axes:
            v, lo, hi, _ = fits[a].to_datasheet(unit)[term]
            est = (f"{v:.4f} [{lo:.4f}, {hi:.4f}]" if term in fits[a].terms
                   else "not resolved")
            sm = float(getattr(units.to_datasheet(slope[a], unit), term))
            cells += [f"{truth[a][term]:.4f}", est, f"{sm:.4f}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def covers(fit: AllanFit, truth_datasheet: dict, unit: str) -> dict:
    """Whether each true datasheet value lies inside the fit's interval."""
    ds = fit.to_datasheet(unit)
    return {t: bool(ds[t][1] <= v <= ds[t][2]) for t, v in truth_datasheet.items()
            if not np.isnan(v)}


def plot_tune_loss(res, unit: str):
    """The training loss of a `TuneResult` at every evaluation (line-search trials and the
    refits of the validation's candidates included), its running best, and the held-out
    blocks' loss at the same evaluations, with the start values for reference. The axis
    spans the start and the best values; trials far above it (rejected line-search steps)
    are drawn at its top edge."""
    from matplotlib.figure import Figure

    hist = np.asarray(res.loss_history)
    val = np.asarray(res.validation_history)
    has_val = val.size == hist.size and bool(np.isfinite(val).any())
    ylabel = {"tracking": f"mean squared rate error [({unit})^2]",
              "nll": "innovation NLL per sample [1]",
              "combined": "NLL + weight x tracking / start [1]"}[res.loss]
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    k = np.arange(1, len(hist) + 1)
    best = np.minimum.accumulate(np.where(np.isfinite(hist), hist, np.inf))
    lo, hi = float(best[-1]), float(hist[0])
    if has_val:
        lo, hi = min(lo, float(np.nanmin(val))), max(hi, float(val[0]))
    span = max(hi - lo, 1e-12 * max(abs(hi), 1e-300))
    top = hi + 0.25 * span
    above = ~(hist <= top)  # NaN included
    ax.plot(k[~above], hist[~above], ".", ms=4, alpha=0.6, label="training blocks")
    if above.any():
        ax.plot(k[above], np.full(above.sum(), top), "^", ms=5, color="C3",
                label=f"trial above the axis ({above.sum()})")
    ax.plot(k, best, lw=1.2, label="training: best so far")
    if has_val:
        shown = val <= top
        ax.plot(k[shown], val[shown], ".", ms=3, alpha=0.6, color="C2",
                label="held-out blocks (same evaluations)")
        chosen = next((r for r in res.validation if r.get("chosen")), None)
        if chosen is not None:
            ax.axhline(chosen["validation_loss"], color="C2", ls="--", lw=0.8,
                       label=f"held-out, chosen ({chosen['name']}): "
                             f"{chosen['validation_loss']:.6g}")
    ax.axhline(float(hist[0]), color="k", ls=":", lw=0.8, label=f"start: {float(hist[0]):.6g}")
    ax.set_ylim(lo - 0.1 * span, top + 0.05 * span)
    ax.set_xlabel("loss evaluation")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"tune_filter, loss={res.loss!r}: {res.status[:40]}, {res.steps} BFGS steps, "
                 f"{res.seconds:.1f} s; best {float(best[-1]):.6g}", fontsize=9)
    return fig


def plot_tune_intervals(res, unit: str):
    """Each free parameter's tuned value over its start, with its 95% interval (and the
    bootstrap's, where run), on a log axis; the parameters not identified in grey."""
    from matplotlib.figure import Figure

    from ._tune import _flat

    start = dict(zip(res.names, _flat(res.start)))
    tuned = dict(zip(res.names, _flat(res.model)))
    names = list(res.intervals)
    fig = Figure(figsize=(8, 0.5 + 0.45 * len(names) + 1.0), layout="constrained")
    ax = fig.subplots()
    boot = (res.bootstrap or {}).get("params", {})
    for y, name in enumerate(names):
        color = "C0" if res.identifiable[name] else "0.6"
        lo, hi = res.intervals[name]
        s = start[name]
        lo_s, hi_s = max(lo / s, 1e-6), min(hi / s, 1e6)
        ax.plot([lo_s, hi_s], [y, y], color=color, lw=3, alpha=0.6,
                label="95% interval (identified)" if res.identifiable[name] and y == 0 else None)
        ax.plot(tuned[name] / s, y, "o", color=color)
        if name in boot:
            ax.plot([boot[name]["low"] / s, boot[name]["high"] / s], [y + 0.2, y + 0.2],
                    color="C1", lw=1.5, label="bootstrap 95%" if y == 0 else None)
    ax.axvline(1.0, color="k", ls=":", lw=0.8, label="start")
    ax.set_xscale("log")
    ax.set_yticks(range(len(names)),
                  [f"{n}{'' if res.identifiable[n] else ' (not identified)'}" for n in names])
    ax.set_xlabel("tuned / start [1] (interval clipped to 1e-6 .. 1e6)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best")
    ax.set_title(f"tune_filter: chosen {res.chosen!r}", fontsize=9)
    return fig
