"""`gyrojax fuse`: the Kalman fusion of an array log (one column per gyro of one axis) into one
rate, with the noise from a `gyrojax fit` JSON, scored against a truth column where given."""

import contextlib
import sys
from pathlib import Path

import numpy as np

from ._filter_inputs import (
    _NO_REST,
    _check_at_rest,
    _check_params_match_log,
    _check_still,
    _params_from_fit_json,
    _rest_in_part_read,
)
from ._logs import _read_gyro_log
from ._options import _UNITS_HELP, _number, _positive, _probability, _timing_options
from ._output import _save_figure
from ._progress import _note, _Progress


def _longest_present(mask, path) -> slice:
    """The longest run of rows in which every gyro is present."""
    full = np.concatenate([[False], mask.all(axis=1), [False]])
    edges = np.flatnonzero(np.diff(full.astype(np.int8)))
    starts, stops = edges[::2], edges[1::2]
    if not starts.size:
        raise ValueError(f"{path}: no sample where every gyro has a value, to read q_omega "
                         "from the data: give --q-omega (a gyro that is NaN throughout "
                         "could also be left out with --columns)")
    k = int(np.argmax(stops - starts))
    return slice(int(starts[k]), int(stops[k]))


def run(args) -> int:
    from .. import _rate_experiment as rx
    from .._array_model import GyroArrayModel
    from .._fusion import fused_noise
    from .._io import atomic_write, write_json
    from .._io.checks import nonfinite_kept
    from .._kalman import kalman_filter

    say = _Progress(args.quiet)
    if args.detect_faults and args.truth is not None:
        raise ValueError("--detect-faults does not go with --truth: the rate-table scores "
                         "compare the filter without it against the baselines")
    _params_from_fit_json(args.params, None, args.units)  # a bad --params before a long read
    with nonfinite_kept() if args.detect_faults else contextlib.nullcontext():
        log = _read_gyro_log(args.file, args.columns, args.truth, args, say)
    data, names, truth, rate, clock, mask = log[:6]
    given_mask = mask
    if args.detect_faults and not np.isfinite(data).all():
        # the filter masks and reports them; the checks and the plot leave them out
        mask = np.isfinite(data) if mask is None else mask & np.isfinite(data)
    say(f"{args.file}: {data.shape[0]:,} samples x {data.shape[1]} gyro(s) {names}")
    sampled = {}
    params = _params_from_fit_json(args.params, data.shape[1], args.units, names, sampled)
    _check_params_match_log(args, data, mask, rate, names, params, sampled)
    out = Path(args.out)
    rest_s = 2.0 if args.rest is None and truth is not None else args.rest
    at_rest = None
    if rest_s == 0:
        if truth is not None:
            _note(args, _NO_REST)
        n_rest = 0
    elif rest_s is not None:
        n_rest = _rest_in_part_read(args, rest_s, rate, clock, log.first_row)
        if not 0 < n_rest < data.shape[0]:
            raise ValueError(f"--rest {rest_s:g} s must be at least one sample and shorter "
                             f"than the log ({data.shape[0] / rate:g} s), or 0 (no rest)")
        at_rest = rx.at_rest(data.shape[0], n_rest)
        if truth is not None:
            _check_at_rest(truth, n_rest, rest_s, args.units, log.first_row)
        else:
            _check_still(args, data[:n_rest] if mask is None else np.where(
                mask[:n_rest], data[:n_rest], np.nan), params, rate, rest_s)
    if truth is not None:
        res = rx.run_rate_table(data, truth, rate, params, q_omega=args.q_omega,
                                rest_s=n_rest / rate, unit=args.units)
        omega = res.outputs["Kalman filter"]
        q_omega = res.q_omega
        if not args.quiet:
            print(rx.table_markdown(res), file=sys.stderr)
        write_json(out / "rate_table.json", {**rx.rate_table_json(res),
                                              **({} if clock is None else {"clock": clock})})
        _save_figure(rx.plot_rate_table(res), out / "rate_table.png")
    else:
        q_omega = args.q_omega
        if q_omega is None:  # from the longest stretch where every gyro is present
            stretch = slice(None) if mask is None else _longest_present(mask, args.file)
            q_omega = rx.default_q_omega(data[stretch], rate, params)
            if q_omega <= rx.Q_OMEGA_FLOOR:
                _note(args, f"the log shows no motion beyond the gyros' white noise, so q_omega "
                            f"is {q_omega:g} ({args.units})^2/s^3 and the fused rate barely "
                            "moves; give --q-omega for a log with motion")
    # --rest 0: the first sample's rate is unknown
    model = GyroArrayModel.from_noise(params, rate, q_omega, **rx.rate_prior(rest_s != 0))
    detect = ({"fault_detection": True, "p_false_alarm": args.p_false_alarm}
              if args.detect_faults else {})
    if args.detect_faults and data.shape[1] < 2:
        raise ValueError(f"{args.file}: --detect-faults compares each gyro with the others: "
                         f"it needs at least 2 gyros, the log has {data.shape[1]}")
    res_kf = kalman_filter(model, data, given_mask if args.detect_faults else mask,
                           at_rest=at_rest, **detect)
    omega, sd = np.asarray(res_kf.omega), np.sqrt(np.asarray(res_kf.omega_var))
    # from the log's first sample: with --gaps longest the stretch starts later
    t = (0.0 if clock is None else clock["start_s"]) + np.arange(data.shape[0]) / rate
    faults = _fault_record(res_kf, names, t, args) if args.detect_faults else None
    fn = fused_noise(model)
    table = np.column_stack([t, omega, sd])
    atomic_write(out / "fused.csv", lambda tmp: np.savetxt(
        tmp, table, delimiter=",", header=f"t_s,omega_{args.units},omega_sd_{args.units}",
        comments=""))
    write_json(out / "fused.json", {
        "file": str(args.file), "unit": args.units, "fs": rate, "gyros": names,
        **({} if clock is None else {"clock": clock}),
        "q_omega": {"value": q_omega, "unit": f"({args.units})^2/s^3"},
        "rest": {"seconds": rest_s if rest_s is not None else 0.0,
                 "zero_rate_update": bool(rest_s)},
        "fused_noise_prediction": {
            "N": {"value": float(fn.N), "unit": f"{args.units}/sqrt(Hz)"},
            "K": {"value": float(fn.K), "unit": f"{args.units}/s/sqrt(Hz)"},
            "drift_growth": {"value": float(fn.drift_growth), "unit": f"({args.units})^2/s"}},
        **({} if faults is None else {"faults": faults})})
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax = fig.subplots()
    shown = data if mask is None else np.where(mask, data, np.nan)  # gaps left blank
    for i, nm in enumerate(names):
        ax.plot(t, shown[:, i], lw=0.4, alpha=0.6, label=f"raw {nm}")
    ax.plot(t, omega, "k", lw=0.8, label="Kalman filter")
    if faults is not None:
        _shade_faults(ax, t, res_kf, names)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"rate [{args.units}]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{Path(args.file).name}: fused rate")
    _save_figure(fig, out / "fused.png")
    written = ["fused.csv", "fused.json", "fused.png"] + (
        ["rate_table.json", "rate_table.png"] if truth is not None else [])
    say(f"wrote {', '.join(str(out / w) for w in written[:-1])} and {out / written[-1]}")
    return 0


def _fault_record(res, names, t, args) -> dict:
    """--detect-faults: the events (gyro names, samples from the first sample analysed, and
    seconds as fused.csv counts them), with notes on them, for fused.json."""
    events = res.faults()
    step = t[1] - t[0] if t.size > 1 else 0.0
    for ev in events:
        ev["gyro"] = names[ev["gyro"]]
        ev["start_s"] = float(t[ev["start"]])
        ev["end_s"] = float(t[ev["end"] - 1] + step)
    invalid = int(np.sum(~np.asarray(res.valid)))
    if events:
        kinds = sorted({ev["kind"] for ev in events})
        _note(args, f"{len(events)} fault event(s) ({', '.join(kinds)}), the first on "
                    f"{events[0]['gyro']} at {events[0]['start_s']:.6g} s: see fused.json")
    if invalid:
        _note(args, f"{invalid:,} sample(s) without any gyro to use: the fused rate is NaN "
                    "there")
    return {"p_false_alarm": args.p_false_alarm, "events": events,
            "samples_without_output": invalid}


def _shade_faults(ax, t, res, names):
    """Each gyro's exclusions shaded in its raw trace's colour."""
    excluded = np.asarray(res.excluded)
    for j, nm in enumerate(names):
        if excluded[:, j].any():
            ax.fill_between(t, 0, 1, where=excluded[:, j], color=f"C{j}", alpha=0.15,
                            transform=ax.get_xaxis_transform(), label=f"{nm} excluded")


def add_parser(sub) -> None:
    """The `gyrojax fuse` subcommand and its options."""
    fuse = sub.add_parser("fuse", help="Kalman-fuse an array log into one rate")
    fuse.add_argument("file", help="CSV or .npy log, one column per gyro (same axis)")
    fuse.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(fuse, gaps=("fill", "longest", "error"))
    fuse.add_argument("--params", required=True, help="`gyrojax fit` JSON, one channel per gyro")
    fuse.add_argument("--units", help=_UNITS_HELP)
    fuse.add_argument("--columns", help="comma-separated gyro column names or 0-based indices")
    fuse.add_argument("--q-omega", type=_positive, help="rate random-walk PSD [unit^2/s^3] "
                      "(default: from the data)")
    fuse.add_argument("--truth", help="a rate-table truth column: score raw, low-pass and "
                      "Kalman outputs against it")
    fuse.add_argument("--rest", type=_number,
                      help="seconds at rest at the start: the filter's zero-rate update there, "
                      "and the baselines' offset calibration with --truth (default: 2 with "
                      "--truth, else none)")
    fuse.add_argument("--detect-faults", action="store_true",
                      help="test every gyro against the others at every sample and leave a "
                      "failed one out until it passes again (steps, drifts, stuck outputs, "
                      "noise bursts; NaN samples masked): the events in fused.json, shaded "
                      "on the plot; at least 2 gyros, not with --truth")
    fuse.add_argument("--p-false-alarm", type=_probability, default=1e-6,
                      help="with --detect-faults: the probability, per gyro and sample, of "
                      "leaving a healthy gyro out (default 1e-6)")
    fuse.add_argument("--out", required=True, help="output folder")
    fuse.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    fuse.set_defaults(func=run)
