"""`gyrojax fuse`: the Kalman fusion of an array log (one column per gyro of one axis) into one
rate, with the noise from a `gyrojax fit` JSON, scored against a truth column where given.

A static log (`--static`, or a log that shows no motion beyond the gyros' white noise) is
fused as a virtual gyro: the rate passes unfiltered (`gyrojax.static_q_omega`) and the fused
output gets its own datasheet beside its gyros' (`fitting.virtual_gyro`)."""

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
    from .._fusion import (
        STATIC_BANDWIDTH_FS,
        fused_noise,
        rate_bandwidth,
        static_prior,
        static_q_omega,
    )
    from .._io import atomic_write, write_json
    from .._io.checks import nonfinite_kept
    from .._kalman import kalman_filter

    say = _Progress(args.quiet)
    if args.detect_faults and args.truth is not None:
        raise ValueError("--detect-faults does not go with --truth: the rate-table scores "
                         "compare the filter without it against the baselines")
    if args.static and args.truth is not None:
        raise ValueError("--static is for a log at rest; --truth is a rate table's: give one")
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
    static = False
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
        q_omega, static = args.q_omega, args.static
        if q_omega is None and not static:  # from the longest stretch where every gyro is present
            stretch = slice(None) if mask is None else _longest_present(mask, args.file)
            q_omega = rx.default_q_omega(data[stretch], rate, params)
            if q_omega <= rx.Q_OMEGA_FLOOR or not rx.shows_motion(data[stretch]):
                static, q_omega = True, None
                _note(args, "the log shows no motion beyond the gyros' noise: fused as a "
                            "static log (a virtual gyro; --static says so, --q-omega "
                            "overrides)")
        if q_omega is None:
            q_omega = static_q_omega(params, rate)
            _note(args, f"static log: q_omega {q_omega:.4g} ({args.units})^2/s^3 puts the "
                        f"rate's bandwidth at {STATIC_BANDWIDTH_FS:g} fs = "
                        f"{STATIC_BANDWIDTH_FS * rate:g} Hz, so the fused output passes the "
                        "rate unfiltered, a gyro sampled like its inputs")
    # --rest 0: the first sample's rate is unknown
    prior = rx.rate_prior(rest_s != 0)
    if static:  # the fused output keeps the gyros' mean bias, as a gyro does
        g = np.asarray(params.G)  # in state order: each gyro with G > 0 carries a state
        prior = {"P0": static_prior(data.shape[1], **prior, markov_sd=g[g > 0])}
    model = GyroArrayModel.from_noise(params, rate, q_omega, **prior)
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
    # before any file is written: a failure here leaves none behind
    sheet = _datasheet(model, data, given_mask if args.detect_faults else mask, omega, names,
                       args, say) if static else None
    fn = fused_noise(model)
    bandwidth = rate_bandwidth(model)
    table = np.column_stack([t, omega, sd])
    atomic_write(out / "fused.csv", lambda tmp: np.savetxt(
        tmp, table, delimiter=",", header=f"t_s,omega_{args.units},omega_sd_{args.units}",
        comments=""))
    write_json(out / "fused.json", {
        "file": str(args.file), "unit": args.units, "fs": rate, "gyros": names,
        **({} if clock is None else {"clock": clock}),
        "q_omega": {"value": q_omega, "unit": f"({args.units})^2/s^3"},
        "rate_bandwidth": {"value": bandwidth, "unit": "Hz",
                           "unfiltered": bool(bandwidth >= rate / 2)},
        "static": static,
        "gauss_markov_states": [names[i] for i in model.markov],
        "rest": {"seconds": rest_s if rest_s is not None else 0.0,
                 "zero_rate_update": bool(rest_s)},
        "fused_noise_prediction": {
            "N": {"value": float(fn.N), "unit": f"{args.units}/sqrt(Hz)"},
            "K": {"value": float(fn.K), "unit": f"{args.units}/s/sqrt(Hz)"},
            "drift_growth": {"value": float(fn.drift_growth), "unit": f"({args.units})^2/s"}},
        **({} if faults is None else {"faults": faults})})
    _save_figure(_plot_fused(t, data if mask is None else np.where(mask, data, np.nan), omega,
                             names, args, res_kf if faults is not None else None),
                 out / "fused.png")
    written = ["fused.csv", "fused.json", "fused.png"]
    if sheet is not None:
        write_json(out / "datasheet.json", sheet[0])
        _save_figure(sheet[1], out / "datasheet.png")
        written += ["datasheet.json", "datasheet.png"]
    written += ["rate_table.json", "rate_table.png"] if truth is not None else []
    say(f"wrote {', '.join(str(out / w) for w in written[:-1])} and {out / written[-1]}")
    return 0


_PLOT_POINTS = 2000  # beyond this many samples the plot shows bins, not every sample


def _binned(x, k: int):
    """Per bin of k samples (T, C) -> the bins' min, mean and max (NaN ignored; a bin of
    NaN only is NaN)."""
    t = x.shape[0] // k * k
    b = x[:t].reshape(-1, k, *x.shape[1:])
    count = np.isfinite(b).sum(axis=1)
    total = np.where(np.isfinite(b), b, 0.0).sum(axis=1)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return (np.fmin.reduce(b, axis=1), mean, np.fmax.reduce(b, axis=1))


def _plot_fused(t, shown, omega, names, args, res_faults):
    """The fused rate over the raw gyros. A long log is drawn in bins of k samples: the raw
    gyros' range per bin as a band, each gyro's bin means, and the fused rate's range and
    means: what a reader can see, not 10^5 overdrawn samples."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax = fig.subplots()
    k = max(1, shown.shape[0] // _PLOT_POINTS)
    if k == 1:  # gaps left blank
        for i, nm in enumerate(names):
            ax.plot(t, shown[:, i], lw=0.4, alpha=0.6, label=f"raw {nm}")
        ax.plot(t, omega, "k", lw=0.8, label="Kalman filter")
    else:
        tb = _binned(t, k)[1]
        lo, means, hi = _binned(shown, k)
        ax.fill_between(tb, np.fmin.reduce(lo, axis=1), np.fmax.reduce(hi, axis=1),
                        color="0.8", lw=0, label=f"raw gyros: range per {k} samples")
        for i, nm in enumerate(names):
            ax.plot(tb, means[:, i], lw=0.6, alpha=0.8, label=f"raw {nm}: mean per bin")
        flo, fmean, fhi = _binned(omega, k)
        ax.fill_between(tb, flo, fhi, color="k", alpha=0.3, lw=0,
                        label="Kalman filter: range per bin")
        ax.plot(tb, fmean, "k", lw=1.0, label="Kalman filter: mean per bin")
    if res_faults is not None:
        _shade_faults(ax, t, res_faults, names)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"rate [{args.units}]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{Path(args.file).name}: fused rate")
    return fig


def _datasheet(model, data, mask, omega, names, args, say):
    """A static log: the fused output's Allan deviation and fit beside every gyro's
    (`fitting.virtual_gyro`): (datasheet.json's content, datasheet.png's figure)."""
    from fitting import plot_virtual_gyro, virtual_gyro

    from ..units import unit_kind

    say("virtual gyro: the Allan deviations and noise fits of every gyro and of the fused "
        "output (about a minute)")
    vg = virtual_gyro(model, data, mask, names=names, fused=omega)
    shown = "deg/h" if unit_kind(args.units) == "rate" else args.units
    fig = plot_virtual_gyro(vg, args.units, shown,
                            title=f"{Path(args.file).name}: the virtual gyro")
    if not args.quiet:
        print(vg.table(args.units), file=sys.stderr)
    return ({"file": str(args.file), "unit": args.units, "fs": model.fs,
             **vg.to_json(args.units)}, fig)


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
    fuse.add_argument("--q-omega", type=_positive, help="rate random-walk PSD [unit^2/s^3], "
                      "the filter's bandwidth knob (default: from the data; on a static log, a "
                      "bandwidth of 5 fs: the rate unfiltered)")
    fuse.add_argument("--static", action="store_true",
                      help="the log is at rest: fuse it as a virtual gyro and write its "
                      "datasheet (the fused Allan deviation beside every gyro's, fitted N, B, K "
                      "with intervals, the predicted floors) to datasheet.json and "
                      "datasheet.png (automatic where the log shows no motion)")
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
