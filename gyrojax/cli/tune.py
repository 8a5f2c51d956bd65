"""`gyrojax tune`: the array filter's noise tuned by gradient descent on the training part of
a rate-table log and scored on its held-out part, against the Allan-derived filter."""

import sys
from pathlib import Path

import numpy as np

from ._filter_inputs import (
    _NO_REST,
    _check_at_rest,
    _check_params_match_log,
    _params_from_fit_json,
    _rest_in_part_read,
)
from ._logs import _read_gyro_log
from ._options import _UNITS_HELP, _number, _positive, _timing_options
from ._output import _save_figure
from ._progress import _note, _Progress

NOT_WORSE_TOL = 0.01  # "not worse": held-out RMSE at most 1% above the Allan-derived filter's
ALLAN_KF, TUNED_KF = "Kalman filter, Allan-derived", "Kalman filter, tuned"


def _tune_and_score(z, truth, fs, params, *, q_omega, loss, holdout, rest_s, burn_in_s,
                    max_steps, unit, say, verbose, first_row=0, start_s=0.0, tuning=None):
    """Tune the Allan-derived filter on the first (1 - holdout) of a rate-table log and score
    it, the tuned filter and the baselines on the held-out rest. Validates before any work.
    `rest_s` and `burn_in_s` count from the file's first sample; the part read (`z`) starts
    `start_s` after it (with --gaps longest). `tuning`: more of `tune_filter`'s options
    (validation blocks, simulated logs, bootstrap)."""
    from fitting import tune_filter

    from .. import _rate_experiment as rx
    from .._array_model import GyroArrayModel

    t_len = z.shape[0]
    n_train = int(round((1.0 - holdout) * t_len))
    skip = 0 if rest_s == 0 else int(round((rest_s - start_s) * fs))
    burn = skip if burn_in_s is None else max(int(round((burn_in_s - start_s) * fs)), 0)
    if not (0 < skip or rest_s == 0) or not skip < n_train:
        raise ValueError(f"--rest {rest_s:g} s ({skip} samples in the part read) must be at "
                         f"least one sample and shorter than the training part ({n_train} "
                         f"samples, {n_train / fs:g} s), or 0 (no rest)")
    _check_at_rest(truth, skip, rest_s, unit, first_row)
    if not 0 <= burn < n_train:
        raise ValueError(f"--burn-in {burn_in_s} s ({burn} samples) must lie in [0, "
                         f"{n_train / fs:g} s), the training part")
    if t_len - n_train < 2:
        raise ValueError(f"--holdout {holdout} leaves {t_len - n_train} sample(s) to score on")
    if max_steps < 1:
        raise ValueError(f"--max-steps must be a positive number of BFGS steps, got {max_steps}")
    if q_omega is None:
        q_omega = rx.default_q_omega(z[:n_train], fs, params)
        q_source = "estimated from the training part of the log (`q_omega_from_data`)"
    else:
        q_source = "given (--q-omega)"
    start = GyroArrayModel.from_noise(params, fs, q_omega, **rx.rate_prior(skip > 0))
    say(f"tuning on {n_train:,} samples ({n_train / fs:g} s; loss {loss!r}, burn-in "
        f"{burn / fs:g} s), q_omega start {q_omega:.4g} ({unit})^2/s^3, {q_source}")
    res = tune_filter(start, z[:n_train], truth[:n_train], loss, burn_in=burn,
                      at_rest=rx.at_rest(n_train, skip),
                      max_steps=max_steps, verbose=verbose, **(tuning or {}))
    say(f"  {_short_status(res.status)} after {res.steps} BFGS steps "
        f"({len(res.loss_history)} loss evaluations) in {res.seconds:.1f} s; scoring on the "
        f"held-out {t_len - n_train:,} samples")
    # the rest in the part read (with --gaps longest it starts `start_s` into the file)
    held = rx.run_holdout(z, truth, fs, {ALLAN_KF: start, TUNED_KF: res.model}, n_train,
                          rest_s=skip / fs, unit=unit)
    settings = {"loss": loss, "holdout": holdout, "rest_s": rest_s, **(tuning or {}),
                "rest_in_part_read_s": skip / fs, "burn_in_s": burn / fs,
                "q_omega_start": {"value": q_omega, "unit": f"({unit})^2/s^3",
                                  "source": q_source}}
    return res, held, settings


def _short_status(status: str) -> str:
    """"success", or the solver's message without its class name."""
    if status == "success":
        return status
    text = status.split("<", 1)[-1].rstrip(">")
    return text.split(". ")[0].rstrip(".")


def _verdict(held):
    a, b = held.scores[ALLAN_KF]["rmse"], held.scores[TUNED_KF]["rmse"]
    ratio = b / a
    # a difference under the tolerance either way is no difference, not "better"
    word = ("better" if ratio < 1 - NOT_WORSE_TOL else "worse" if ratio > 1 + NOT_WORSE_TOL
            else f"neither better nor worse (within {NOT_WORSE_TOL:.0%})")
    return {"allan_rmse": a, "tuned_rmse": b, "tuned_over_allan": ratio,
            "tolerance": NOT_WORSE_TOL, "not_worse": bool(ratio <= 1 + NOT_WORSE_TOL),
            "word": word, "unit": held.unit}


def _tune_notes(res, held, mismatch: str) -> list:
    """Why tuned and Allan-derived values differ, from the numbers of this run."""
    notes = []
    if res.loss == "tracking":
        notes.append("N_1 is held at its Allan value: the tracking loss sees only the filter's "
                     "gains, which do not change when Q and R are scaled together, so it fixes "
                     "the ratios to N_1^2 (second table), not the overall scale. `--loss nll` "
                     "fixes the scale as well.")
    from fitting._tune import _flat

    ratios = dict(zip(res.names, _flat(res.model) / _flat(res.start)))
    notes.append(f"q_omega (tuned / start = {ratios['q_omega']:.3g}) has no Allan counterpart: "
                 "it describes the table's motion (how fast the true rate may wander), not the "
                 "gyros. It starts from the data's estimate, and tuning sets the filter's "
                 "bandwidth for this profile; the paper's profile (constant rates, sharp "
                 "reversals) is not a random walk, so no value of it is the true one.")
    moved = [f"{k} x{v:.3g}" for k, v in ratios.items()
             if k != "q_omega" and abs(np.log(v)) > np.log(1.1)]
    if moved:
        notes.append(f"Changed by more than 10%: {', '.join(moved)}. The filter's model has "
                     "only white noise (N) and a random-walk bias (K) per gyro. " + mismatch
                     + " Tuning picks the N and K with which this model tracks best on this "
                     "log: effective values that absorb what the model lacks (a larger K lets a "
                     "bias follow a slow wander; a much smaller N_i makes the filter follow gyro "
                     "i almost sample by sample), not better estimates of the Allan "
                     "coefficients.")
    else:
        notes.append("No N or K moved by more than 10% from its Allan value.")
    fs = 1.0 / (held.t[1] - held.t[0])
    seconds = (len(held.t) - held.n_train) / fs
    mean = {k: held.scores[k]["angle_drift"] / seconds for k in (ALLAN_KF, TUNED_KF)}
    if any(mean[k] ** 2 >= 0.1 * held.scores[k]["rmse"] ** 2 for k in mean):
        notes.append(
            f"Much of both filters' held-out error is a constant offset they carry from the "
            f"start of the log: mean rate error {mean[ALLAN_KF]:+.3g} {held.unit} (Allan-derived) "
            f"and {mean[TUNED_KF]:+.3g} {held.unit} (tuned), against RMSEs of "
            f"{held.scores[ALLAN_KF]['rmse']:.3g} and {held.scores[TUNED_KF]['rmse']:.3g}. The "
            "common mode of the biases (all up, the rate down) is unobservable once the table "
            "moves: the error the zero-rate update over the rest period leaves in it persists, "
            "in the training and the held-out part alike (a longer --rest makes it smaller). "
            "A held-out gain that comes from a smaller carried offset does not show that the "
            "tuned values carry over to another log.")
    weak = [k for k in res.names if not res.identifiable[k] and not res._held(k)]
    if weak:
        notes.append(f"Not identified by this log: {', '.join(weak)}. A change by a factor of 2 "
                     "moves the loss by less than its own noise (standard error of ln above "
                     "ln(2) / 2, measured over the log's blocks and over logs simulated from the "
                     "tuned model), so the tuned filter keeps them at their start values "
                     f"(chosen: {res.chosen}).")
    gone = [k for k, v in ratios.items() if v < 1e-6 or v > 1e6]
    if gone:
        notes.append(f"Driven to the edge of the range (more than 10^6 from the start): "
                     f"{', '.join(gone)}. The loss prefers a limit the model does not describe "
                     "(the rate profile or the gyro noise is far from the filter's model).")
    return notes


def _validation_section(res, fs) -> list:
    """The tuner's own validation and bootstrap, as report lines."""
    b = res.blocks
    if not b["validation"]:
        return ["## Validation within the training part", "",
                "None (--validation-every 0): the tuned values are the training loss's optimum."]
    lines = ["## Validation within the training part", "",
             f"The training part was cut into {b['n']} blocks of {b['seconds']:g} s; "
             f"{b['validation']} of them (one in {b['every']}) were held out of the training "
             "loss. Each eligible candidate is scored on them; the most conservative one within "
             "one standard error of the best was chosen (the standard error of the difference, "
             "the larger of its spread over the held-out blocks and over logs simulated from "
             "the tuned model). A candidate that moves a parameter the log does not identify "
             "is not eligible: the held-out blocks share the log's realisation, which it may "
             "have fitted.",
             "", res.validation_table()]
    if res.bootstrap is not None:
        bs = res.bootstrap
        lines += ["", f"Parametric bootstrap: {bs['replicates']} refits on logs simulated from "
                  f"the tuned model ({bs['converged']} converged); its 95% intervals are in the "
                  "first table."]
    else:
        lines += ["", "No bootstrap was run (--bootstrap N refits on N simulated logs)."]
    return lines


def _tune_report(out, stem, title, res, held, settings, unit, mismatch, meta, extra_md="",
                 extra_json=None):
    """Write <stem>.json, <stem>.md, <stem>_loss.png, <stem>_intervals.png and
    <stem>_error.png; returns the report text and the verdict."""
    from fitting._report import plot_tune_intervals, plot_tune_loss

    from .. import _rate_experiment as rx
    from .._io import atomic_write, write_json

    fs = 1.0 / (held.t[1] - held.t[0])
    verdict = _verdict(held)
    t_len = len(held.t)
    text = [f"# {title}", "",
            f"Tuned with loss={res.loss!r} on the first {1 - settings['holdout']:.0%} of the log "
            f"(0 s to {held.n_train / fs:g} s, burn-in {settings['burn_in_s']:g} s), scored on "
            f"the held-out rest ({held.n_train / fs:g} s to {t_len / fs:g} s). BFGS: "
            f"{_short_status(res.status)}, {res.steps} steps, {len(res.loss_history)} loss "
            f"evaluations, {res.seconds:.1f} s. Loss at the start "
            f"{float(res.loss_history[0]):.6g}, best {float(np.nanmin(res.loss_history)):.6g} "
            f"[{res.to_json(unit)['loss_history']['unit']}].", "",
            "## Allan-derived (start) vs tuned", "", res.comparison(unit), "",
            "Scale-free ratios:", "", res.ratio_table(), "",
            *_validation_section(res, fs), "",
            "## Held-out scores", "", rx.holdout_markdown(held), "",
            f"**Tuned filter on held-out data: {verdict['word']}** than the Allan-derived "
            f"one: RMSE {verdict['tuned_rmse']:.4g} {unit} against "
            f"{verdict['allan_rmse']:.4g} {unit} (ratio {verdict['tuned_over_allan']:.4f}; "
            f"not worse means at most {NOT_WORSE_TOL:.0%} above).", "",
            "## Where tuned and Allan-derived values differ", ""]
    text += [f"- {n}" for n in _tune_notes(res, held, mismatch)]
    report = "\n".join(text) + "\n" + ("\n" + extra_md if extra_md else "")
    doc = {**meta, "unit": unit, "fs": fs, **settings, "tuning": res.to_json(unit),
           "scores": rx.holdout_json(held),
           "verdict": {k: v for k, v in verdict.items() if k != "word"}, **(extra_json or {})}
    loss_fig = plot_tune_loss(res, unit)
    interval_fig = plot_tune_intervals(res, unit)
    err_fig = rx.plot_holdout_error(held, ALLAN_KF, TUNED_KF)
    write_json(out / f"{stem}.json", doc)
    atomic_write(out / f"{stem}.md", lambda tmp: Path(tmp).write_text(report))
    _save_figure(loss_fig, out / f"{stem}_loss.png")
    _save_figure(interval_fig, out / f"{stem}_intervals.png")
    _save_figure(err_fig, out / f"{stem}_error.png")
    return report, verdict


def run(args) -> int:

    say = _Progress(args.quiet)
    if not 0 < args.holdout < 1:  # before reading anything
        raise ValueError(f"--holdout must lie strictly between 0 and 1 (the fraction of the log "
                         f"held out for scoring), got {args.holdout}")
    if args.q_omega is not None and not (np.isfinite(args.q_omega) and args.q_omega > 0):
        raise ValueError(f"--q-omega must be a positive PSD [unit^2/s^3], got {args.q_omega}")
    tuning = _tuning_options(args)
    _params_from_fit_json(args.params, None, args.units)  # a bad --params before a long read
    log = _read_gyro_log(args.file, args.columns, args.truth, args, say)
    data, names, truth, rate, clock = log[:5]
    say(f"{args.file}: {data.shape[0]:,} samples x {data.shape[1]} gyro(s) {names}, truth "
        f"column {log.truth_name!r}")
    sampled = {}
    params = _params_from_fit_json(args.params, data.shape[1], args.units, names, sampled)
    _check_params_match_log(args, data, None, rate, names, params, sampled)
    _rest_in_part_read(args, args.rest, rate, clock, log.first_row)  # refused or noted
    if args.rest == 0:
        _note(args, _NO_REST)
    res, held, settings = _tune_and_score(
        data, truth, rate, params, q_omega=args.q_omega, loss=args.loss,
        holdout=args.holdout, rest_s=args.rest, burn_in_s=args.burn_in,
        start_s=0.0 if clock is None else clock["start_s"],
        max_steps=args.max_steps, unit=args.units, say=say, verbose=not args.quiet,
        first_row=log.first_row, tuning=tuning)
    mismatch = ("Where the gyros have noise it lacks (bias instability, quantization, "
                "temperature drift; a K the fit dropped enters at its upper bound), the "
                "Allan values are not the filter's best setting.")
    out = Path(args.out)
    report, verdict = _tune_report(
        out, "tune", f"Learned noise tuning: {Path(args.file).name}", res, held, settings,
        args.units, mismatch, {"file": str(args.file), "params_file": str(args.params),
                               "gyros": names, "truth_column": log.truth_name,
                               **({} if clock is None else {"clock": clock})})
    if not args.quiet:
        print(report, file=sys.stderr)
    say(f"wrote {out / 'tune.json'}, {out / 'tune.md'}, {out / 'tune_loss.png'}, "
        f"{out / 'tune_intervals.png'} and {out / 'tune_error.png'}")
    if res.status != "success":
        print(f"gyrojax: tuning did not converge ({_short_status(res.status)}); the outputs "
              "hold the last iterate (try --max-steps, or see tune.md for a parameter that "
              "ran off)", file=sys.stderr)
        return 1
    return 0


def _tuning_options(args) -> dict:
    """`tune_filter`'s validation, simulated-noise and bootstrap options from the command line
    (checked before any reading)."""
    if args.validation_every < 0 or args.validation_every == 1:
        raise ValueError(f"--validation-every must be 0 (no validation) or at least 2, got "
                         f"{args.validation_every}")
    if not (np.isfinite(args.block_seconds) and args.block_seconds > 0):
        raise ValueError(f"--block-seconds must be a positive duration [s], got "
                         f"{args.block_seconds}")
    for flag, v in (("--noise-logs", args.noise_logs), ("--bootstrap", args.bootstrap)):
        if v < 0 or v == 1:
            raise ValueError(f"{flag} must be 0 or at least 2, got {v}")
    return {"validation_every": args.validation_every, "block_seconds": args.block_seconds,
            "noise_logs": args.noise_logs, "bootstrap": args.bootstrap}


def add_parser(sub) -> None:
    """The `gyrojax tune` subcommand and its options."""
    tune = sub.add_parser("tune", help="tune the array filter's noise on a rate-table log and "
                          "score it on a held-out part")
    tune.add_argument("file", help="CSV or .npy log: one column per gyro and a truth column")
    tune.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(tune, gaps=("error", "longest"))
    tune.add_argument("--truth", required=True, help="the rate-table truth column")
    tune.add_argument("--params", required=True, help="`gyrojax fit` JSON, one channel per gyro")
    tune.add_argument("--out", required=True, help="output folder")
    tune.add_argument("--columns", help="comma-separated gyro column names or 0-based indices")
    tune.add_argument("--units", help=_UNITS_HELP)
    tune.add_argument("--loss", choices=("tracking", "nll", "combined"), default="tracking",
                      help="tracking error (default), innovation likelihood, or both")
    tune.add_argument("--q-omega", type=_positive, help="start value of the rate random-walk PSD "
                      "[unit^2/s^3] (default: from the training part of the data)")
    tune.add_argument("--rest", type=_number, default=2.0, help="seconds at rest at the start "
                      "(the filters' zero-rate update and the baselines' offset calibration; "
                      "default %(default)s)")
    tune.add_argument("--burn-in", type=_number, help="seconds left out of the tracking loss at "
                      "the start (default: --rest)")
    tune.add_argument("--holdout", type=_number, default=0.5, help="fraction of the log, at its "
                      "end, held out for scoring (default %(default)s)")
    tune.add_argument("--max-steps", type=int, default=200, help="BFGS steps at most "
                      "(default %(default)s)")
    tune.add_argument("--validation-every", type=int, default=3, help="every that-many-th "
                      "time block of the training part is held out to choose among the "
                      "candidates (0: none; default %(default)s)")
    tune.add_argument("--block-seconds", type=_number, default=30.0, help="length of those "
                      "blocks [s] (default %(default)s)")
    tune.add_argument("--noise-logs", type=int, default=8, help="logs simulated from the "
                      "tuned model on which the loss's noise is measured (default %(default)s)")
    tune.add_argument("--bootstrap", type=int, default=0, help="refits on that many simulated "
                      "logs for bootstrap intervals (default %(default)s: none)")
    tune.add_argument("--quiet", action="store_true", help="no progress or loss lines")
    tune.set_defaults(func=run)
