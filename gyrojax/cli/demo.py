"""`gyrojax demo`: the paper's study on simulated AM-GYRO V02 axes: the Allan fit against its
Table 3, the array filter, and tuning on a rate-table log."""

import time
from pathlib import Path

import numpy as np

from ._options import _number
from ._output import _params_json, _save_figure
from ._progress import _Progress
from .tune import ALLAN_KF, TUNED_KF, _tune_and_score, _tune_report

_DEMO_MIN_SECONDS = 120.0  # the shortest the tests run; shorter logs can fail to fit (60 s did)


def run(args) -> int:
    import jax

    from .. import _paper
    from .._allan import allan_variance
    from .._io import allan_to_json, write_json
    from .._plot import plot_allan
    from .._simulate import simulate

    say = _Progress(args.quiet)
    out = Path(args.out)
    fs = _paper.SAMPLE_RATE
    duration = _paper.PAPER_DURATION if args.paper_length else args.duration
    if duration < _DEMO_MIN_SECONDS:
        raise ValueError(f"--duration must be at least {_DEMO_MIN_SECONDS:g} s (the demo fits "
                         f"three noise terms to the log), got {duration:g}")
    n = int(round(duration * fs))
    params = _paper.am_gyro_v02("deg/s")
    say(f"simulating two AM-GYRO V02 axes (Cho & Kwag Table 3) at {fs:g} Hz for "
        f"{duration / 3600:.2f} h ({n:,} samples per axis)")
    offsets = np.array([0.35, -0.21])  # deg/s: constant biases like the paper's raw data
    rate = np.asarray(simulate(jax.random.key(args.seed), params, fs, n)) + offsets
    say("computing the overlapping Allan deviation (about 10 taus per decade)")
    t0 = time.perf_counter()
    allan = allan_variance(rate, fs, "log")
    t_allan = time.perf_counter() - t0
    say(f"  {len(allan.tau)} taus from {float(allan.tau[0]):g} s to {float(allan.tau[-1]):g} s "
        f"in {t_allan:.2f} s")
    names = list(_paper.AXES)
    doc = allan_to_json(allan, names, "deg/s")
    doc["simulated_params"] = _params_json(params, "deg/s", names)
    write_json(out / "allan.json", doc)
    fig = plot_allan(allan, params, unit="deg/s", display_unit="deg/h", model_fs=fs,
                     names=[f"AM-GYRO V02, {a} axis (simulated)" for a in names],
                     title=f"Overlapping Allan deviation, {duration / 3600:.2f} h at {fs:g} Hz")
    _save_figure(fig, out / "allan.png")
    say(f"wrote {out / 'allan.png'} and {out / 'allan.json'}")
    paper_model = _demo_fit(allan, names, out, duration, say)
    _demo_fuse(paper_model, names, out, args.seed, say)
    _demo_tune(paper_model, names, out, args.seed, say, duration=min(200.0, duration))
    return 0


def _demo_tune(fits, names, out, seed, say, duration: float = 200.0, max_steps: int = 100):
    """Learned tuning on a simulated rate-table log: tune the Allan-derived filter (the fitted
    N, K) on the first half, score on the held-out second half, and both filters on a second,
    independent log. At most `max_steps` BFGS steps per solve keep the step's time bounded
    (about 50 s here, 10^5 samples tuned, with the validation's refit and simulated logs):
    where a parameter runs off towards 0 or infinity the solver would otherwise use all of
    the default 200."""
    import jax

    from .. import _rate_experiment as rx
    from .. import units
    from .._io import json_number
    from .._kalman import kalman_filter

    params = _filter_params(fits, names)
    fs = 1000.0
    say(f"learned tuning: a {duration:g} s rate-table log ({int(duration * fs):,} samples), the "
        "filter from the fitted N and K tuned on the tracking error of the first half")
    z, truth, sim = rx.simulate_paper_rate_table(jax.random.key(seed + 2), duration=duration,
                                                 fs=fs)
    res, held, settings = _tune_and_score(
        z, truth, fs, params, q_omega=None, loss="tracking", holdout=0.5, rest_s=2.0,
        burn_in_s=None, max_steps=max_steps, unit="deg/s", say=say, verbose=False)
    ds = units.to_datasheet(sim, "deg/s")
    lacks = [f"{label} ({', '.join(f'{float(v):.3g}' for v in np.atleast_1d(getattr(ds, t)))}"
             f" {units.DATASHEET_UNITS[t]})"
             for t, label in (("Q", "quantization"), ("B", "bias instability"),
                              ("R", "rate ramp"))
             if np.any(np.asarray(getattr(sim, t)) > 0)]
    unresolved = [a for a in names if "K" not in fits[a].terms]
    mismatch = (f"The simulated gyros (Table 3) also have {' and '.join(lacks)}, which it "
                "lacks." if lacks else "The simulated gyros have no other noise term.")
    if unresolved:
        mismatch += (f" The Allan K of {', '.join(unresolved)} is the fit's upper bound: the "
                     "demo's log is too short to resolve it.")
    # the held-out part shares the filter's carried state with the training part; a log with
    # fresh noise (same profile) is the check that the tuned values carry over
    z2, truth2, _ = rx.simulate_paper_rate_table(jax.random.key(seed + 3), duration=duration,
                                                 fs=fs)
    skip = int(round(2.0 * fs))
    fresh = {name: rx.score(kalman_filter(model, z2, at_rest=rx.at_rest(len(z2), skip)).omega,
                            truth2, fs, skip)
             for name, model in ((ALLAN_KF, res.start), (TUNED_KF, res.model))}
    ratio = fresh[TUNED_KF]["rmse"] / fresh[ALLAN_KF]["rmse"]
    extra = ("## The same filters on an independent log\n\n"
             f"A second simulated log (fresh noise, the same profile, {duration:g} s, scored "
             f"after 2 s at rest): RMSE {fresh[TUNED_KF]['rmse']:.4g} deg/s tuned against "
             f"{fresh[ALLAN_KF]['rmse']:.4g} deg/s Allan-derived (ratio {ratio:.4f}), max "
             f"error {fresh[TUNED_KF]['max_error']:.4g} against "
             f"{fresh[ALLAN_KF]['max_error']:.4g} deg/s.\n")
    report, verdict = _tune_report(
        out, "tuning", f"Learned noise tuning (simulated, {duration:g} s at {fs:g} Hz)", res,
        held, settings, "deg/s", mismatch,
        {"source": "simulated paper rate table (two AM-GYRO V02, Table 3)", "gyros": names},
        extra_md=extra,
        extra_json={"independent_log": {
            "scores": {k: {**{m: json_number(x) for m, x in v.items()},
                           "units": {"rmse": "deg/s", "max_error": "deg/s",
                                     "angle_drift": "deg"}} for k, v in fresh.items()},
            "tuned_over_allan_rmse": json_number(ratio)}})
    print("\n" + report)
    say(f"wrote {out / 'tuning.md'}, {out / 'tuning.json'}, {out / 'tuning_loss.png'}, "
        f"{out / 'tuning_intervals.png'} and {out / 'tuning_error.png'}")
    say(f"summary: on held-out data the tuned filter is {verdict['word']} than the "
        f"Allan-derived one (RMSE {verdict['tuned_rmse']:.4g} against "
        f"{verdict['allan_rmse']:.4g} deg/s); on an independent log the ratio is {ratio:.3f}")


def _demo_fuse(fits, names, out, seed, say):
    """The paper's rate-table test with the two fitted axes as two gyros in series."""
    import jax

    from .. import _rate_experiment as rx
    from .._io import atomic_write, write_json

    params = _filter_params(fits, names)
    say("rate-table test: two gyros in series on the paper's 30 deg/s, +-30 deg swing (60 s), "
        "Kalman filter from the fitted N and K")
    z, truth, _ = rx.simulate_paper_rate_table(jax.random.key(seed + 1), duration=60.0)
    res = rx.run_rate_table(z, truth, 1000.0, params)
    text = ("# Rate-table test (simulated, 60 s at 1 kHz, scored after 2 s at rest)\n\n"
            + rx.table_markdown(res) + "\n")
    print("\n" + text)
    atomic_write(out / "rate_table.md", lambda tmp: Path(tmp).write_text(text))
    write_json(out / "rate_table.json", rx.rate_table_json(res))
    _save_figure(rx.plot_rate_table(res), out / "rate_table.png")
    say(f"wrote {out / 'rate_table.png'}, {out / 'rate_table.json'} and {out / 'rate_table.md'}")


def _filter_params(fits, names):
    """Each axis's N and K as the array filter takes them from a fit (a dropped K at its
    upper bound: `GyroArrayModel.from_noise`'s rule)."""
    from .._array_model import _noise_arrays
    from .._noise import NoiseParams

    n, k = _noise_arrays([fits[a] for a in names])[:2]  # the paper's filter: N and K
    return NoiseParams(N=n, K=k)


def _demo_fit(allan, names, out, duration, say):
    """Fit both axes, compare with Table 3, and write fit.png, fit.json and table3.md."""
    from fitting import fit_allan, slope_method
    from fitting._report import covers, fit_note, table3

    from .. import _paper
    from .._io import atomic_write, write_json
    from .._plot import plot_allan

    say("fitting the noise model to both axes (term selection by BIC, 95% intervals)")
    auto = dict(zip(names, fit_allan(allan)))
    say("fitting the paper's three-term model (N, B, K) as well")
    paper_model = dict(zip(names, fit_allan(allan, terms=("N", "B", "K"), select=False)))
    slope = {a: slope_method(allan, i) for i, a in enumerate(names)}
    truth = _paper.TABLE3_DATASHEET
    text = [f"# Table 3 reproduced from a simulated {duration / 3600:.2f} h log at 1 kHz", "",
            "Automatic term selection:", "", table3(truth, auto, slope, "deg/s", names), "",
            "The paper's model (N, B, K forced):", "",
            table3(truth, paper_model, slope, "deg/s", names), ""]
    for a in names:
        text.append(f"- {a}: kept {'+'.join(auto[a].terms)}; truth inside the three-term "
                    f"model's intervals: {covers(paper_model[a], truth[a], 'deg/s')}")
    if duration < 6 * 3600:
        text.append("- RRW only rises above the bias-instability plateau beyond about 3000 s for "
                    "these values; a log this short cannot resolve K (run --paper-length).")
    report = "\n".join(text) + "\n"
    print("\n" + report)
    atomic_write(out / "table3.md", lambda tmp: Path(tmp).write_text(report))
    write_json(out / "fit.json", {"unit": "deg/s", "channels": [
        {"name": a, "terms": list(auto[a].terms), "status": auto[a].status,
         "params": auto[a].to_json("deg/s"),
         "paper_model": paper_model[a].to_json("deg/s")} for a in names]})
    fig = plot_allan(allan, [paper_model[a] for a in names], unit="deg/s",
                     display_unit="deg/h", model_fs=allan.fs, model_label="fitted N+B+K model",
                     names=[f"AM-GYRO V02, {a} axis (simulated)" for a in names],
                     notes=[fit_note(paper_model[a], "deg/s") for a in names],
                     title="Noise-model fit (95% intervals)")
    _save_figure(fig, out / "fit.png")
    say(f"wrote {out / 'fit.png'}, {out / 'fit.json'} and {out / 'table3.md'}")
    return paper_model


def add_parser(sub) -> None:
    """The `gyrojax demo` subcommand and its options."""
    demo = sub.add_parser("demo", help="simulate the paper's AM-GYRO V02 axes and analyse them")
    demo.add_argument("--out", default="gyrojax-demo", help="output folder (default %(default)s)")
    length = demo.add_mutually_exclusive_group()
    length.add_argument("--duration", type=_number, default=3600.0,
                        help="simulated static log length in s (default %(default)s); the "
                        "tuning log is 200 s, or this where shorter")
    length.add_argument("--paper-length", action="store_true",
                      help="simulate the paper's full 6 h 40 min (24 M samples per axis)")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--quiet", action="store_true", help="no progress messages")
    demo.set_defaults(func=run)
