"""The `gyrojax` command line: `gyrojax demo`, `allan`, `fit`, `fuse`, `tune` and `montecarlo`."""

import argparse
import math
import os
import shlex
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np


class _Progress:
    """Stage-by-stage progress on stderr, with elapsed time."""

    def __init__(self, quiet: bool = False):
        self.start = time.perf_counter()
        self.quiet = quiet

    def __call__(self, message: str):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.start:7.1f} s] {message}", file=sys.stderr,
                  flush=True)


class _Percent:
    """The fraction done of one long step, on stderr: redrawn in place on a terminal, every
    10% otherwise (a log file gets ten lines, not thousands)."""

    def __init__(self, label: str, quiet: bool = False):
        self.label, self.quiet, self.shown = label, quiet, -1
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def __call__(self, fraction: float):
        pct = int(100 * fraction)
        if self.quiet or pct == self.shown or (not self.tty and pct // 10 == self.shown // 10):
            return
        self.shown = pct
        line = f"  {self.label}: {pct:3d}% ({time.perf_counter() - self.start:.0f} s)"
        end = "\n" if (not self.tty or pct == 100) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


class _Bar:
    """A progress bar over a known number of steps, on stderr ('\\r'-redrawn on a terminal)."""

    def __init__(self, total: int, quiet: bool = False, width: int = 30):
        self.total, self.done, self.quiet, self.width = max(total, 1), 0, quiet, width
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def step(self, message: str):
        self.done += 1
        if self.quiet:
            return
        filled = int(self.width * self.done / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        line = (f"[{bar}] {self.done}/{self.total} {time.perf_counter() - self.start:6.1f} s "
                f"{message}")
        end = "\n" if (not self.tty or self.done == self.total) else ""
        print(("\r" if self.tty else "") + line[:160], end=end, file=sys.stderr, flush=True)


def _save_figure(fig, path):
    from ._io import atomic_write

    fmt = Path(path).suffix.lower().lstrip(".") or "png"
    if fmt not in fig.canvas.get_supported_filetypes():
        raise ValueError(f"{path}: cannot write a plot as {fmt!r}; use .png, .pdf or .svg")
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, format=fmt))


_DEMO_MIN_SECONDS = 120.0  # the shortest the tests run; shorter logs can fail to fit (60 s did)


def _demo(args) -> int:
    import jax

    from . import _paper
    from ._allan import allan_variance
    from ._io import allan_to_json, write_json
    from ._plot import plot_allan
    from ._simulate import simulate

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
    independent log. At most `max_steps` BFGS steps keep the step's time bounded (about 20 s
    here, 10^5 samples tuned): where a parameter runs off towards 0 or infinity the solver
    would otherwise use all of the default 200."""
    import jax

    from . import _rate_experiment as rx
    from . import units
    from ._io import json_number
    from ._kalman import kalman_filter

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
    say(f"wrote {out / 'tuning.md'}, {out / 'tuning.json'}, {out / 'tuning_loss.png'} and "
        f"{out / 'tuning_error.png'}")
    say(f"summary: on held-out data the tuned filter is {verdict['word']} than the "
        f"Allan-derived one (RMSE {verdict['tuned_rmse']:.4g} against "
        f"{verdict['allan_rmse']:.4g} deg/s); on an independent log the ratio is {ratio:.3f}")


def _demo_fuse(fits, names, out, seed, say):
    """The paper's rate-table test with the two fitted axes as two gyros in series."""
    import jax

    from . import _rate_experiment as rx
    from ._io import atomic_write, write_json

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
    from ._array_model import _noise_arrays
    from ._noise import NoiseParams

    n, k = _noise_arrays([fits[a] for a in names])
    return NoiseParams(N=n, K=k)


def _demo_fit(allan, names, out, duration, say):
    """Fit both axes, compare with Table 3, and write fit.png, fit.json and table3.md."""
    from fitting import fit_allan, slope_method
    from fitting._report import covers, fit_note, table3

    from . import _paper
    from ._io import atomic_write, write_json
    from ._plot import plot_allan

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


def _params_json(params, unit, names):
    from ._io import json_number
    from ._noise import FIELDS, PARAM_UNITS

    p = params.broadcast()
    return {
        name: {f: {"value": json_number(np.ravel(getattr(p, f))[i]),
                   "unit": PARAM_UNITS[f].format(u=unit)} for f in FIELDS}
        for i, name in enumerate(names)
    }


# A .npy log larger than this as float64 is read out of core (the in-memory path holds a few
# copies of it); --chunk-size asks for that at any size.
_IN_MEMORY_BYTES = 1 << 30


def _npy_shape(path) -> tuple | None:
    """The shape of a .npy file from its header, None where it cannot be read (the reader
    that follows reports why)."""
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False).shape
    except (ValueError, OSError):
        return None


_JITTER_NOTE = 0.05  # rms interval jitter, as a fraction of 1/rate, that earns a note


class _Log(NamedTuple):
    """A log as the commands read it (`_load_timed`)."""

    data: np.ndarray  # (T, C) channels [rate unit]
    names: list
    truth: np.ndarray | None  # the --truth column, or None
    rate: float  # [Hz]
    clock: dict | None  # the --time record (a SampleClock as JSON, the rows used), or None
    mask: np.ndarray | None  # samples present, with --gaps fill; else None
    first_row: int  # the file's 0-based data row of data[0]
    truth_name: str | None = None  # the --truth column's name (the option may be an index)


def _one_instance(path, instances) -> None:
    """An ArduPilot IMU log with several IMUs logs their rows interleaved, told apart only by
    the instance column I: analysed together they would be one channel switching between
    gyros (and their biases) every row."""
    found = np.unique(instances)
    if found.size > 1:
        listed = ", ".join(f"{v:g}" for v in found[:8]) + (", ..." if found.size > 8 else "")
        raise ValueError(f"{path}: the rows interleave ArduPilot IMU instances {listed} "
                         "(column 'I'): keep one instance's rows, e.g. mavlogdump.py --types "
                         "IMU --condition 'IMU.I==0' --format csv")


def _column_roles(path, names, columns, args, truth=None) -> dict:
    """The file's column index of each role: "time" (--time), "truth" (`truth`) and
    "channels" (`columns`, or every other column); errors name the file and the column."""
    from ._io import _parse_columns

    timed = getattr(args, "time", None) is not None
    roles = {}
    skip = {}
    if timed:
        time_col = _parse_columns(args.time, names, path)
        if len(time_col) != 1:
            raise ValueError(f"{path}: --time names one column, got {args.time!r}")
        skip[time_col[0]] = "the --time column"
        roles["time"] = time_col[0]
    if truth is not None:
        try:
            truth_col = _parse_columns(truth, names, path)
        except ValueError:
            raise ValueError(f"{path}: no column {truth!r} for --truth (columns: {names}; "
                             "a name or a 0-based index)") from None
        if len(truth_col) != 1:
            raise ValueError(f"{path}: --truth names one column, got {truth!r}")
        if truth_col[0] in skip:
            raise ValueError(f"{path}: --truth and --time name the same column {truth!r}")
        skip[truth_col[0]] = "the truth column"
        roles["truth"] = truth_col[0]
    cols = list(range(len(names))) if columns is None else _parse_columns(columns, names,
                                                                            path)
    if timed and columns is not None and roles["time"] in cols:
        raise ValueError(f"{path}: --columns includes the --time column "
                         f"{names[roles['time']]!r}")
    if truth is not None and columns is not None and roles["truth"] in cols:
        raise ValueError(f"{path}: --columns includes the --truth column "
                         f"{names[roles['truth']]!r}: the truth is scored against, not fused")
    cols = [c for c in cols if c not in skip]
    if not cols:
        raise ValueError(f"{path}: no {'gyro ' if truth else ''}column besides "
                         + " and ".join(f"{what} {names[i]!r}" for i, what in skip.items()))
    roles["channels"] = cols
    return roles


def _header_units(path, names, roles, args) -> None:
    """The units the columns used give, against --units and --time-unit: in brackets in the
    header ('w_x [rad s^-1]', '#timestamp [ns]'), or by a common log's naming convention
    (ROS's `angular_velocity`, PX4's `gyro_rad[0]`, ArduPilot's `TimeUS`; `units.name_unit`).
    A unit fills in an option not given (with a note). A bracketed unit that contradicts the
    option is an error: analysed in --units the data would be off by the units' factor,
    without a word; a name's convention is weaker evidence, so a contradiction is a note. A
    channel picked by default whose header or name says it is not a rate (an acceleration, a
    temperature, raw counts, a time) is refused, unless every other column picked by default
    is a rate by its header or name: then those are the gyro columns (an IMU export with its
    accelerometer, EuRoC's or ArduPilot's), with a note. One that --columns or --truth picks
    gets a note. A `fit` batch settles the units of all its files first (`_batch_units`)."""
    from .units import ardupilot_field, header_unit, name_unit

    used = roles["channels"] + ([roles["truth"]] if "truth" in roles else [])
    picked = getattr(args, "columns", None) is not None
    rates, named, refused, analysed = {}, {}, [], []
    rate_columns, refused_columns = [], []
    for i in used:
        kind, unit = header_unit(names[i]) or (None, None)
        strong = kind is not None
        if not strong:
            kind, unit = name_unit(names[i]) or (None, None)
        ardupilot = not strong and kind is None and ardupilot_field(names[i], names)
        if ardupilot:
            kind, unit = ardupilot, names[i]
        if kind == "rate":
            (rates if strong else named).setdefault(unit, names[i])
            rate_columns.append(i)
            continue
        if kind is None:
            continue
        if kind == "unknown":
            _note(args, f"{path}: column {names[i]!r} gives a unit gyrojax does not know "
                        f"({unit}); it is read in --units ({args.units})")
            continue
        what = "times" if kind == "time" else kind
        by = (f"in {unit} by its header" if strong else "in ArduPilot's IMU message"
              if ardupilot else "by its name")
        if picked or i == roles.get("truth"):
            analysed.append(f"{path}: column {names[i]!r} holds {what} {by}, not an angular "
                            "rate; it is analysed as one, in {units}, as the options ask")
        elif kind == "time" and strong:
            raise ValueError(
                f"{path}: column {names[i]!r} holds times ({unit}) by its header, not an "
                f"angular rate: give --time {shlex.quote(names[i])} to read the rate from it, "
                "or --columns to pick the gyro columns")
        else:
            refused.append(f"{names[i]!r} ({what} {by})")
            refused_columns.append(i)
    gyros = [i for i in roles["channels"] if i in rate_columns]
    # mavlogdump's float 'timestamp' beside TimeUS: left out too (`_refuse_time_column` would)
    timelike = {i for i in roles["channels"] if _time_named(names[i])} - set(rate_columns)
    if refused and gyros and not picked and set(roles["channels"]) <= (
            set(rate_columns) | set(refused_columns) | timelike):
        roles["channels"] = gyros  # an IMU export: its rate columns are the gyros
        left = refused + [f"{names[i]!r} (times by its name)" for i in sorted(timelike)]
        _note(args, f"{path}: reading the angular-rate columns "
                    f"{[names[i] for i in gyros]} as the gyros, leaving out "
                    f"{', '.join(left[:4])}{' and more' if len(left) > 4 else ''}; "
                    "--columns picks others")
        refused = []
    if refused:
        raise ValueError(f"{path}: not angular rates: " + ", ".join(refused[:6])
                         + (f" and {len(refused) - 6} more" if len(refused) > 6 else "")
                         + "; pick the gyro columns with --columns")
    if len(rates) > 1:
        raise ValueError(f"{path}: the headers of the columns used give different rate units ("
                         + ", ".join(f"{n!r}: {u}" for u, n in rates.items())
                         + "); convert them to one unit first")
    if not rates and len(named) > 1 and args.units_source is None:
        raise ValueError(f"{path}: the names of the columns used suggest different rate units ("
                         + ", ".join(f"{n!r}: {u}" for u, n in named.items())
                         + "); give --units, or pick the columns of one unit with --columns")
    if "time" in roles:
        name = names[roles["time"]]
        kind, unit = header_unit(name) or (None, None)
        if kind == "unknown":
            _note(args, f"{path}: the --time column {name!r} gives a unit gyrojax does not "
                        f"know ({unit}); it is read in --time-unit ({args.time_unit})")
            kind = None
        if kind not in (None, "time"):
            raise ValueError(f"{path}: the --time column {name!r} holds {kind} "
                             f"({unit}) by its header, not timestamps")
        if kind == "time":
            _adopt(args, "time_unit", unit, name, path)
        elif (by_name := name_unit(name, time_column=True)) is not None:
            _adopt(args, "time_unit", by_name[1], name, path, by_name=True)
    if rates:
        (unit, name), = rates.items()
        _adopt(args, "units", unit, name, path)
    elif len(named) == 1:
        (unit, name), = named.items()
        _adopt(args, "units", unit, name, path, by_name=True)
    for message in analysed:  # after the unit is settled
        _note(args, message.format(units=args.units))


def _note(args, message) -> None:
    """A note on stderr: printed with --quiet too (that silences progress, not findings);
    not by a `_batch_units` probe, whose notes come once, after it."""
    if not getattr(args, "_probe", False):
        print(f"gyrojax: note: {message}", file=sys.stderr)


def _note_default_units(args) -> None:
    """Once per command: the rates are read in deg/s because nothing said otherwise (a rad/s
    log read so gives a Kalibr file 57x too small)."""
    if getattr(args, "units_source", "") is None and not getattr(args, "_default_noted", False):
        args._default_noted = True
        _note(args, "reading the rates as deg/s, the default: neither --units nor the columns "
                    "say their unit")


def _adopt(args, option, unit, column, path, by_name: bool = False) -> None:
    """Take a column's `unit` for `option` (--units or --time-unit) where neither the command
    line nor an earlier file has set it. Where it disagrees: an error for a header's unit, a
    note for a name's (`by_name`)."""
    flag = "--" + option.replace("_", "-")
    source = getattr(args, option + "_source", flag)
    given = (f"the name of {path}'s column {column!r}" if by_name
             else f"the header of {path} ({column!r})")
    if source is None:
        setattr(args, option, unit)
        setattr(args, option + "_source", given)
        _note(args, f"{flag} {unit}, from {given}")
    elif getattr(args, option) == unit:
        return
    elif by_name:
        _note(args, f"{path}: column {column!r} is named like {unit}, but {source} says "
                    f"{getattr(args, option)}; the latter is used")
    else:
        raise ValueError(f"{path}: the header gives column {column!r} in {unit}, but "
                         f"{source} says {getattr(args, option)}; give {flag} {unit} (or "
                         "convert the column)")


def _load_timed(path, rate, columns, args, say, truth=None) -> _Log:
    """A log's channels (`columns`; never the --time or the `truth` column), their names, the
    `truth` column and the rate; only the columns used are read and checked.

    With --time the rate comes from the timestamps (checked against --rate where both are
    given), and a gap stops with an error, or with --gaps longest cuts the log to its longest
    stretch without one: a cumsum-based Allan variance, or a filter stepping at a fixed rate,
    would take the samples on either side of a gap for neighbours. With --gaps fill (`fuse`)
    the gaps are filled with masked samples (`_filled`)."""
    from ._clock import TIME_UNITS, sample_clock
    from ._io import exact_integer_column, read_columns
    from .units import ardupilot_field

    timed = getattr(args, "time", None) is not None
    roles = {}

    instance = []  # ArduPilot's IMU instance column, read to check the rows are one IMU's

    def pick(names):
        roles.update(_column_roles(path, names, columns, args, truth))
        _header_units(path, names, roles, args)
        if ardupilot_field("I", names) and "I" in names:
            instance.append(names.index("I"))
        return [roles[r] for r in ("time", "truth") if r in roles] + roles["channels"] + instance

    full, picked = read_columns(path, pick)
    if instance:
        _one_instance(path, full[:, -1])
        full, picked = full[:, :-1], picked[:-1]
    _note_default_units(args)
    n_aux = len(roles) - 1  # time and truth lead, in that order
    data, names = full[:, n_aux:], picked[n_aux:]
    if columns is None:
        _refuse_time_column(path, data, names)
    truth_values = full[:, n_aux - 1] if truth is not None else None
    truth_name = picked[n_aux - 1] if truth is not None else None
    if not timed:
        return _Log(np.ascontiguousarray(data), names, truth_values, rate, None, None, 0,
                    truth_name)
    time_name = picked[0]
    stamps = exact_integer_column(path, roles["time"], full[:, 0])
    clock = sample_clock(stamps, rate, time_unit=args.time_unit,
                         name=f"{path}: --time column {time_name!r}")
    if rate is None:
        _check_plausible_rate(path, time_name, clock.rate, args.time_unit,
                              args.time_unit_source,
                              bool(np.all(np.asarray(stamps) == np.round(stamps))), args)
    rate = clock.rate
    if clock.jitter * rate > _JITTER_NOTE:
        _note(args, f"{path}: the sample intervals jitter by {100 * clock.jitter * rate:.0f}% "
                    "of 1/rate (rms); if the samples themselves are that uneven, not only their "
                    "stamps, the shortest taus of the Allan variance are not reliable")
    start_s = lambda row: float(stamps[row] - stamps[0]) * TIME_UNITS[args.time_unit]  # noqa: E731
    record = {**clock.to_json(), "time_column": time_name}
    lo, hi = 0, full.shape[0]
    if clock.gap_rows:
        a, b = clock.longest()
        where = (f"the first {clock.gap_seconds[0]:.3g} s long, before data row "
                 f"{clock.gap_rows[0] + 1}")
        if args.gaps == "fill":
            if truth is not None:
                raise ValueError(f"{path}: --gaps fill does not go with --truth: the "
                                 "rate-table scores need every sample (--gaps longest)")
            return _filled(data, names, clock, say, path,
                           {**record, "rows_used": [0, hi], "start_s": 0.0}, where)
        if args.gaps == "error":
            raise ValueError(
                f"{path}: {len(clock.gap_rows)} gap(s) in the timestamps ({where}); the "
                f"samples on either side of a gap are not {1 / rate:.3g} s apart. --gaps "
                f"longest analyses the longest stretch without one: data rows {a + 1}-{b}, "
                f"{(b - a) / rate:.6g} s")
        lo, hi = a, b
        say(f"{path}: {clock.describe()} ({where}); using data rows {lo + 1}-{hi}, "
            f"{(hi - lo) / rate:.6g} s, the longest stretch without a gap")
    else:
        say(f"{path}: {clock.describe()}")
    record.update(rows_used=[lo, hi], start_s=float(start_s(lo)))
    return _Log(np.ascontiguousarray(data[lo:hi]), names,
                None if truth_values is None else truth_values[lo:hi], rate, record, None, lo,
                truth_name)


_TIME_NAMES = ("t", "time", "times", "timestamp", "timestamps", "stamp", "sec", "secs",
               "seconds", "millis", "micros", "epoch")


_PLAUSIBLE_HZ = (1.0, 1e5)  # gyro logs: 1 Hz (averaged) to 100 kHz


def _check_plausible_rate(path, column, rate, unit, source, integer, args) -> None:
    """Timestamps that give a rate no gyro log has are in another unit than they were read
    in: microseconds since boot (PX4, ArduPilot) read as seconds give 250 Hz as 0.00025 Hz,
    and every tau with them. A rate that is right all the same is accepted when --rate says
    so too (and the timestamps agree with it)."""
    from ._clock import TIME_UNITS

    lo, hi = _PLAUSIBLE_HZ
    options = {u: rate * TIME_UNITS[unit] / f for u, f in TIME_UNITS.items()}
    likely = [u for u, r in options.items() if lo <= r < hi and u != unit]
    if lo <= rate < hi:
        if source is None and integer and likely:  # integer stamps, the unit defaulted
            _note(args, f"{path}: the --time column {column!r} read in s gives {rate:.4g} Hz; "
                        f"in {likely[0]} it would give {options[likely[0]]:.4g} Hz: give "
                        "--time-unit if seconds are wrong")
        return
    read = f"read in {unit}" + (f" ({source})" if source else "")
    fix = ("; the header's unit looks wrong: correct it, or give --rate and leave --time out"
           if source and source.startswith("the header") else
           ". Give --time-unit " + (likely[0] if likely else "UNIT")
           + f" (or, if {rate:.4g} Hz is right, --rate {rate:.4g} as well)")
    raise ValueError(
        f"{path}: the --time column {column!r} {read} gives {rate:.4g} Hz, a rate no gyro log "
        "has; in " + ", ".join(f"{u}: {r:.4g} Hz" for u, r in options.items() if u != unit)
        + fix)


def _time_named(name: str) -> bool:
    """Named like a time column: t, time..., timestamp, t_... (a bracketed unit aside)."""
    from .units import split_header_unit

    base = split_header_unit(name)[0].lower()
    return base in _TIME_NAMES or base.startswith(("time", "t_"))


def _refuse_time_column(path, data, names) -> None:
    """A column whose values only increase (named like time, or over 50 samples or more) is a
    timestamp or counter column: taken for a gyro it would be analysed as a rate ramp,
    without a word."""
    for i, name in enumerate(names):
        named = _time_named(name)
        # a gyro's noise makes a run of 50 samples that only increase all but impossible
        if (named and data.shape[0] > 1 or data.shape[0] >= 50) and np.all(
                np.diff(data[:, i]) > 0):
            why = "named so, and it only increases" if named else "it only increases"
            raise ValueError(
                f"{path}: column {name!r} looks like timestamps or a counter ({why}): give "
                f"--time {shlex.quote(name)} to read the rate from it, or --columns to pick "
                "the channels")


def _filled(data, names, clock, say, path, record, where):
    """`data` placed on a uniform grid at `clock.rate`, each gap's missing samples zeros
    under a False mask (the filter predicts through them): each interval that is not a gap
    is one step, a gap as many as it spans."""
    steps = np.ones(data.shape[0] - 1, np.int64)
    steps[np.asarray(clock.gap_rows) - 1] = [max(round(g * clock.rate), 2)
                                             for g in clock.gap_seconds]
    slots = np.concatenate([[0], np.cumsum(steps)])
    filled = np.zeros((slots[-1] + 1, data.shape[1]))
    filled[slots] = data
    mask = np.zeros(filled.shape, bool)
    mask[slots] = True
    added = filled.shape[0] - data.shape[0]
    say(f"{path}: {clock.describe()} ({where}); {added:,} masked sample(s) fill the gaps")
    return _Log(filled, names, None, clock.rate, {**record, "filled_samples": added}, mask, 0)


def _log_allan(path, rate, columns, taus, confidence, chunk_size, say, quiet=False,
               args=None):
    """The Allan variance of a rate log file and its channel names. A .npy is read out of
    core with `chunk_size`, or when it is larger than _IN_MEMORY_BYTES as float64 (with the
    fraction done shown as it goes). Also returns the --time record (`_load_timed`), or
    None."""
    from ._allan import allan_variance
    from ._allan_stream import DEFAULT_CHUNK, check_chunk_size
    from ._io import _parse_columns, column_names

    shape = _npy_shape(path) if str(path).lower().endswith(".npy") else None
    if chunk_size is not None and shape is None:
        raise ValueError(f"{path}: --chunk-size (out of core) needs a readable .npy file")
    if chunk_size is not None:
        check_chunk_size(chunk_size, "--chunk-size")
    out_of_core = shape is not None and len(shape) in (1, 2) and (
        chunk_size is not None or 8 * math.prod(shape) > _IN_MEMORY_BYTES)
    if out_of_core and getattr(args, "time", None) is not None:
        raise ValueError(f"{path}: --time reads the whole log into memory, and this one is read "
                         "out of core; give --rate and leave out --time")
    if out_of_core:
        _note_default_units(args)
        names = column_names(path)
        cols = _parse_columns(columns, names, str(path))
        say(f"{Path(path).name}: {shape[0]:,} samples x {len(cols)} channel(s), read out of "
            f"core in chunks of {chunk_size or DEFAULT_CHUNK:,} samples")
        allan = allan_variance(str(path), rate, taus, confidence=confidence,
                               chunk_size=chunk_size, columns=None if columns is None else cols,
                               progress=_Percent("Allan variance, out of core", quiet))
        return allan, [names[c] for c in cols], None
    log = _load_timed(path, rate, columns, args, say)
    say(f"{Path(path).name}: {log.data.shape[0]:,} samples x {log.data.shape[1]} channel(s) "
        f"{log.names}")
    return allan_variance(log.data, log.rate, taus, confidence=confidence), log.names, log.clock


def _constant_channels(allan) -> list[int]:
    """The channels whose Allan variance is 0 at every tau: constant columns."""
    avar = np.asarray(allan.avar).reshape(len(allan.tau), -1)
    return np.flatnonzero(np.all(avar == 0, axis=0)).tolist()


def _allan(args) -> int:
    from ._io import allan_to_json, write_json
    from ._plot import plot_allan

    say = _Progress(args.quiet)
    taus = args.taus
    if taus not in ("octave", "decade", "log", "all"):
        try:
            taus = np.array([float(t) for t in taus.split(",")])
        except ValueError:
            raise ValueError(f"--taus must be octave, decade, log, all or comma-separated "
                             f"seconds, got {args.taus!r}") from None
        if not np.all(np.isfinite(taus) & (taus > 0)):
            raise ValueError(f"--taus: every tau must be a positive number of seconds, got "
                             f"{args.taus!r}")
    if not 0 < args.confidence < 1:  # before the log is read
        raise ValueError(f"--confidence is the intervals' level as a fraction in (0, 1), "
                         f"0.95 for 95%; got {args.confidence:g}")
    say(f"reading {args.file} and computing the Allan deviation")
    try:
        allan, names, clock = _log_allan(args.file, args.rate, args.columns, taus,
                                         args.confidence, args.chunk_size, say, args.quiet, args)
    except ValueError as e:  # the library names its argument; the user gave the option
        if str(e).startswith("`taus`"):
            raise ValueError("--taus" + str(e)[len("`taus`"):]) from None
        raise
    if isinstance(taus, np.ndarray):  # whole cluster sizes: say where that moved a tau
        used = np.asarray(allan.tau)
        asked = np.unique(taus)  # (the same size as `used` where no tau merged or repeated)
        if used.size != taus.size or np.any(np.abs(used / asked - 1) > 0.01):
            _note(args, f"--taus {args.taus}: computed at tau = "
                        f"{', '.join(f'{t:g}' for t in used)} s, whole multiples of the "
                        f"sample interval {1 / allan.fs:g} s, in increasing order, each once")
    for i in _constant_channels(allan):
        _note(args, f"{args.file}: column {names[i]!r} is constant: its Allan deviation is 0 at "
                    "every tau")
    doc = allan_to_json(allan, names, args.units)
    if clock is not None:
        doc["clock"] = clock
    write_json(args.json, doc)
    say(f"wrote {args.json}")
    if args.plot:
        fig = plot_allan(allan, unit=args.units, display_unit=args.units, names=names,
                         title=Path(args.file).name)
        _save_figure(fig, args.plot)
        say(f"wrote {args.plot}")
    return 0


def _output_stems(files) -> list[str]:
    """One output name per file: its stem, or where stems collide, the stem with as many of
    its folders in front as tell the files apart (d1/imu.csv, d2/imu.csv -> d1_imu, d2_imu),
    then its extension (imu.csv, imu.npy -> imu_csv, imu_npy). The same file twice is an
    error: its outputs would overwrite each other."""
    paths = [Path(f).resolve() for f in files]
    first = {}
    for f, p in zip(files, paths):
        if p in first:
            raise ValueError(f"{f}: given twice (also as {first[p]})")
        first[p] = f

    def name(p, depth, ext):  # the folders below the root (an absolute name would escape)
        folders = p.parent.parts[1:]
        parts = [*folders[len(folders) - depth:], p.stem] if depth else [p.stem]
        return "_".join(parts + ([p.suffix.lstrip(".")] if ext and p.suffix else []))

    stems = [p.stem for p in paths]
    for stem in set(stems):
        group = [i for i, st in enumerate(stems) if st == stem]
        if len(group) == 1:
            continue
        deepest = max(len(paths[i].parent.parts) for i in group)
        for ext in (False, True):
            tried = [[name(paths[i], d, ext) for i in group] for d in range(deepest)]
            unique = next((t for t in tried if len(set(t)) == len(t)), None)
            if unique is not None:
                break
        for i, new in zip(group, unique):
            stems[i] = new
    if len(set(stems)) < len(stems):
        raise ValueError(f"the files' output names collide ({stems}); rename the files")
    return stems


def _unit_free(name: str) -> str:
    """A column's name without the unit its header gives ('gx [deg/s]' -> 'gx'); brackets
    holding anything else stay ('gyro_rad[0]')."""
    from .units import header_unit, split_header_unit

    return split_header_unit(name)[0] if header_unit(name) else name


def _file_parts(names) -> list[str]:
    """Channel names as parts of file names: a unit the header gives and characters a file
    name should not hold left out ('w_x [rad/s]' -> 'w_x': a '/' would make a folder;
    'gyro_rad[2]' -> 'gyro_rad_2'), numbered where that leaves two alike."""
    import re

    parts = [re.sub(r"[^\w.-]+", "_", _unit_free(n)).strip("_") or "channel" for n in names]
    out = []
    for i, p in enumerate(parts):
        name = f"{p}_{i}" if parts.count(p) > 1 else p
        while name in out or (name != p and name in parts):
            name += "_"
        out.append(name)
    return out


def _batch_units(args) -> None:
    """`_header_units` for every file of a `fit` batch, before any work: each file's columns
    are checked, and a unit the columns give (where --units or --time-unit is not given) is
    taken only where every file gives the same one. Files that give different units, or
    some a unit and others none, are an error: one file's header must not decide another's
    unit."""
    import copy

    from ._io import column_names

    found = {"units": {}, "time_unit": {}}  # option -> file -> (unit, where)
    for f in args.files:
        names = column_names(f)
        probe = copy.copy(args)
        probe._probe = True  # the notes come once, below
        _header_units(f, names, _column_roles(f, names, args.columns, args), probe)
        for option in found:
            if getattr(args, option + "_source") is None and getattr(probe, option + "_source"):
                found[option][f] = getattr(probe, option), getattr(probe, option + "_source")
    for option, per_file in found.items():
        if not per_file:
            continue
        flag = "--" + option.replace("_", "-")
        given = {u for u, _ in per_file.values()}
        if len(given) > 1:
            raise ValueError(f"the files' columns give different {flag}: "
                             + ", ".join(f"{f}: {u}" for f, (u, _) in per_file.items())
                             + "; fit them in separate runs")
        (unit,) = given
        silent = [f for f in args.files if f not in per_file]
        if silent:
            raise ValueError(f"{next(iter(per_file))}'s columns give {flag} {unit}, but "
                             f"{', '.join(silent)} say(s) nothing of it: give {flag} {unit} if "
                             "it holds for every file, or fit them in separate runs")
        setattr(args, option, unit)
        setattr(args, option + "_source", "the columns of every file")
        _, where = next(iter(per_file.values()))
        _note(args, f"{flag} {unit}, from {where}" + (
            f" (and the other {len(per_file) - 1} file(s))" if len(per_file) > 1 else ""))


_MIN_FIT_SAMPLES = 100


def _fit(args) -> int:
    from fitting import fit_allan
    from fitting._report import fit_note, kalibr_values, kalibr_yaml

    from ._io import atomic_write, json_number, write_json
    from ._noise import TERMS
    from ._plot import plot_allan

    if args.plot_units is not None and args.plot is None:
        raise ValueError("--plot-units sets the unit of the plots; give --plot too")
    plot_units = args.plot_units or "deg/h"
    terms = tuple(t.strip() for t in args.terms.split(","))
    if not terms or any(t not in TERMS for t in terms):  # before the first file's Allan variance
        raise ValueError(f"--terms must be comma-separated names from {','.join(TERMS)}, got "
                         f"{args.terms!r}")
    _batch_units(args)  # every file's columns and units, before the first file's minutes
    stems = _output_stems(args.files)
    if (args.plot or args.kalibr) and stems != [Path(f).stem for f in args.files]:
        _note(args, "files share a name; their plots and Kalibr files are named "
              + ", ".join(f"{f} -> {st}" for f, st in zip(args.files, stems)
                          if Path(f).stem != st))
    # per file: reading (and its timestamps), the Allan deviation, the fit
    bar = _Bar((3 + (args.time is not None)) * len(args.files), args.quiet)
    channels, kalibr_files, failures = [], {}, 0
    for path, stem in zip(args.files, stems):
        allan, names, clock = _log_allan(path, args.rate, args.columns, "log", 0.683,
                                         args.chunk_size, bar.step, args.quiet, args)
        rate = allan.fs
        if allan.n_samples < _MIN_FIT_SAMPLES:
            raise ValueError(f"{path}: {allan.n_samples} samples are too few to fit a noise "
                             f"model (at least {_MIN_FIT_SAMPLES}; a useful fit takes thousands)")
        for i in _constant_channels(allan):
            raise ValueError(f"{path}: column {names[i]!r} is constant: it has no noise to fit; "
                             "leave it out with --columns")
        bar.step(f"{Path(path).name}: Allan deviation, {len(allan.tau)} taus")
        try:
            fits = fit_allan(allan, terms=terms, select=not args.no_select, throw=False)
        except ValueError as e:  # e.g. a constant channel: an AVAR of zeros
            raise ValueError(f"{path}: {e}") from None
        fits = fits if isinstance(fits, list) else [fits]
        bar.step(f"{Path(path).name}: fitted {len(fits)} channel(s)")
        axes, notes, models = {}, [], []
        for name, fit in zip(names, fits):
            entry = {"name": name, "file": str(path), "fs": rate}
            if clock is not None:
                entry["clock"] = clock
            if isinstance(fit, str):
                failures += 1
                print(f"gyrojax: {path} column {name!r}: fit failed: {fit}", file=sys.stderr)
                entry.update(status=f"failed: {fit}", terms=[], params=None)
                notes.append(f"fit failed: {fit}")
                models.append(None)
            else:
                entry.update(status=fit.status, terms=list(fit.terms),
                             params=fit.to_json(args.units),
                             datasheet={k: {"value": json_number(v[0]), "low": json_number(v[1]),
                                            "high": json_number(v[2]), "unit": v[3]}
                                        for k, v in fit.to_datasheet(args.units).items()},
                             chi2=fit.chi2, dof=fit.dof, confidence=fit.confidence,
                             quality=fit.quality())
                axes[name] = kalibr_values(fit, args.units)
                entry["kalibr"] = axes[name]
                notes.append(fit_note(fit, args.units))
                models.append(fit.params)
            channels.append(entry)
        if args.plot:
            for i, (name, part) in enumerate(zip(names, _file_parts(names))):
                fig = plot_allan(allan.channel(i), models[i], unit=args.units,
                                 display_unit=plot_units, names=[f"{stem}: {name}"],
                                 model_fs=rate, notes=[notes[i]], model_label="fitted model")
                _save_figure(fig, Path(args.plot) / f"{stem}_{part}.png")
        if args.kalibr and axes:
            text = kalibr_yaml(str(path), axes, rate)
            target = Path(args.kalibr) / f"{stem}.imu.yaml"
            atomic_write(target, lambda tmp, text=text: Path(tmp).write_text(text))
            kalibr_files[str(path)] = str(target)
    rates = {c["fs"] for c in channels}  # one per file with --time: then per channel only
    write_json(args.json, {"unit": args.units, "fs": rates.pop() if len(rates) == 1 else None,
                           "channels": channels,
                           "kalibr_files": kalibr_files})
    if not args.quiet:
        for c in channels:
            kept = "+".join(c["terms"]) or "-"
            print(f"{c['file']} {c['name']}: {kept} ({c['status']})", file=sys.stderr)
        print(f"wrote {args.json}", file=sys.stderr)
    return 1 if failures else 0


_MIN_FILTER_SAMPLES = 10  # below this the data say nothing of q_omega, nor of the filter


def _enough_samples(path, data):
    if data.shape[0] < _MIN_FILTER_SAMPLES:
        raise ValueError(f"{path}: {data.shape[0]} sample(s); the filter needs at least "
                         f"{_MIN_FILTER_SAMPLES}")


def _read_gyro_log(path, columns, truth, args, say) -> _Log:
    """The gyro columns of a log (`_load_timed`), with `truth` (a column) that column, which
    is never taken as a gyro; at least _MIN_FILTER_SAMPLES of them."""
    log = _load_timed(path, args.rate, columns, args, say, truth)
    _enough_samples(path, log.data)
    return log


def _params_from_fit_json(path, n_gyros, unit, gyro_names=None, sampled=None):
    """Per-gyro N and K from a `gyrojax fit` JSON (a dropped K at its upper bound); `n_gyros`
    None takes every fitted channel. With the log's `gyro_names`, fitted channels of the same
    names are matched to them by name (any order); other names are matched by position, with
    a note on stderr, unless a name is at another position in the log (a slip, such as the
    fit's first gyro given as --truth). `sampled`, a dict, receives per gyro (in the log's
    order) the rate each was fitted at, 'fs' [Hz], and its quantization 'Q' [unit s]."""
    import json

    from . import units
    from ._noise import NoiseParams

    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file (--params: a `gyrojax fit` JSON)")
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not readable as JSON ({e})") from None
    if not (isinstance(doc, dict) and isinstance(doc.get("channels"), list)
            and all(isinstance(c, dict) for c in doc["channels"])):
        other = next((f" (it is `gyrojax {cmd}`'s output)" for cmd, key in (
            ("allan", "adev"), ("tune", "tuning"), ("fuse", "fused_noise_prediction"),
            ("montecarlo", "sizes")) if isinstance(doc, dict) and key in doc), "")
        raise ValueError(f"{path}: not a `gyrojax fit` JSON{other}: --params takes the file "
                         "`gyrojax fit --json` writes, with a 'channels' list of fits")
    if "unit" not in doc:
        raise ValueError(f"{path}: not a `gyrojax fit` JSON: it has no 'unit'")
    try:
        units.rate_factor(doc["unit"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: its 'unit': {e}") from None
    try:
        channels = [c for c in doc["channels"] if c.get("params")]
        names = [str(c.get("name", i)) for i, c in enumerate(channels)]
        factor = units.rate_factor(doc["unit"]) / units.rate_factor(unit)
        n = [c["params"]["N"]["value"] for c in channels]
        k = [c["params"]["K"]["value"] if c["params"]["K"]["kept"] else c["params"]["K"]["upper"]
             for c in channels]
        fs = [c.get("fs") for c in channels]
        q = [(c["params"].get("Q") or {}).get("value") or 0.0 for c in channels]
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        what = f"no {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: not a `gyrojax fit` JSON: a fitted channel's record is "
                         f"incomplete ({what}; expected 'unit' and, per channel, 'params' with "
                         "N and K)") from None
    if n_gyros is not None and len(channels) > n_gyros and gyro_names is not None:
        # a 3-axis fit for a log of its x axes: the log's gyros picked out of it by name
        bare, log_bare = [_unit_free(g) for g in names], [_unit_free(g) for g in gyro_names]
        if all(bare.count(g) == 1 for g in log_bare):
            pick = [bare.index(g) for g in log_bare]
            _note(None, f"{path}: using its channels {[names[i] for i in pick]} (of {names}) "
                        "for the log's gyros, by name")
            names, n, k, fs, q = ([v[i] for i in pick] for v in (names, n, k, fs, q))
            channels = [channels[i] for i in pick]
    if n_gyros is not None and len(channels) != n_gyros:
        raise ValueError(f"{path}: has {len(channels)} fitted channel(s), the log has {n_gyros} "
                         "gyro column(s)" + (
                             f" ({list(gyro_names)}, not all of them among its {names})"
                             if gyro_names is not None and len(channels) > n_gyros else ""))
    for name, vals in (("N", n), ("K", k)):
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0
               for v in vals):
            raise ValueError(f"{path}: a channel has no usable {name} ({vals}); refit or pass "
                             "the filter a model by hand")
    if gyro_names is not None and names != list(gyro_names):
        bare, log_bare = names, list(gyro_names)
        if sorted(bare) != sorted(log_bare):  # 'g1' fitted is 'g1 [deg/s]' in the log
            bare, log_bare = [_unit_free(g) for g in names], [_unit_free(g) for g in gyro_names]
        if sorted(bare) == sorted(log_bare) and len(set(bare)) == len(bare):
            order = [bare.index(g) for g in log_bare]
            n, k, fs, q = ([v[i] for i in order] for v in (n, k, fs, q))
        else:
            moved = [g for i, g in enumerate(log_bare) if g in bare and bare.index(g) != i]
            if moved:
                raise ValueError(
                    f"{path}'s channels are {names}, the log's gyro columns {list(gyro_names)}: "
                    f"{moved[0]!r} is fitted channel {bare.index(moved[0]) + 1} but log gyro "
                    f"{log_bare.index(moved[0]) + 1}, so matching them by position would give "
                    "gyros each other's noise; check --columns and --truth")
            _note(None, f"{path}'s channels {names} are matched to the log's gyro columns "
                        f"{list(gyro_names)} by position")
    if sampled is not None:
        sampled.update(fs=fs, Q=[v * factor if isinstance(v, (int, float)) else 0.0
                                 for v in q])
    return NoiseParams(N=np.asarray(n) * factor, K=np.asarray(k) * factor)


_NOISE_MISMATCH = 2.0  # the log's sample-to-sample noise against the fit's, as an ADEV ratio


def _check_params_match_log(args, data, mask, rate, names, params, sampled) -> None:
    """Notes where --params looks like another sensor's or another rate's: the fit's sample
    rate differs from the log's, or a gyro's Allan deviation at 1/rate, read from its
    sample-to-sample differences (a median, which motion hardly moves), is off the fitted
    model's sqrt(N^2 fs + 3 Q^2 fs^2) by more than 2x. The filter weighs the gyros by N: with
    another sensor's N it can follow the rate far worse than a raw gyro, without an error."""
    fitted = {f for f in sampled["fs"] if isinstance(f, (int, float))}
    if fitted and any(abs(f / rate - 1.0) > 0.01 for f in fitted):
        _note(args, f"{args.params} was fitted at {', '.join(f'{f:g}' for f in sorted(fitted))} "
                    f"Hz, this log is read at {rate:g} Hz: if they are one sensor, --rate (or "
                    "the --time column's unit) is wrong for one of them")
    for i, name in enumerate(names):
        z = data[:, i] if mask is None else np.where(mask[:, i], data[:, i], np.nan)
        d = np.diff(z)
        d = d[np.isfinite(d)]
        if d.size < 100:
            continue
        spread = 1.4826 * np.median(np.abs(d - np.median(d)))  # sd of a Gaussian's
        if not spread > 0:  # quantized counts: half the differences are 0
            continue
        seen = spread / math.sqrt(2.0)
        n_i, q_i = float(params.N[i]), sampled["Q"][i]
        model = math.sqrt(n_i**2 * rate + 3.0 * q_i**2 * rate**2)
        if not 1 / _NOISE_MISMATCH <= seen / model <= _NOISE_MISMATCH:
            _note(args, f"gyro {name!r}: its Allan deviation at 1/rate, from the log's "
                        f"sample-to-sample differences, is {seen:.3g} {args.units}, "
                        f"{seen / model:.2g}x what {args.params} predicts ({model:.3g}, N = "
                        f"{n_i:.3g} {args.units}/sqrt(Hz)): is the fit from this sensor, in "
                        "these units, at this rate? The filter weighs the gyros by N")


def _longest_present(mask) -> slice:
    """The longest run of rows in which every gyro is present."""
    full = np.concatenate([[False], mask.all(axis=1), [False]])
    edges = np.flatnonzero(np.diff(full.astype(np.int8)))
    starts, stops = edges[::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return slice(int(starts[k]), int(stops[k]))


def _fuse(args) -> int:
    from . import _rate_experiment as rx
    from ._array_model import GyroArrayModel
    from ._fusion import fused_noise
    from ._io import atomic_write, write_json
    from ._kalman import kalman_filter

    say = _Progress(args.quiet)
    _params_from_fit_json(args.params, None, args.units)  # a bad --params before a long read
    log = _read_gyro_log(args.file, args.columns, args.truth, args, say)
    data, names, truth, rate, clock, mask = log[:6]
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
            q_omega = rx.default_q_omega(data if mask is None else data[_longest_present(mask)],
                                         rate, params)
            if q_omega <= rx.Q_OMEGA_FLOOR:
                _note(args, f"the log shows no motion beyond the gyros' white noise, so q_omega "
                            f"is {q_omega:g} ({args.units})^2/s^3 and the fused rate barely "
                            "moves; give --q-omega for a log with motion")
    # --rest 0: the first sample's rate is unknown
    model = GyroArrayModel.from_noise(params, rate, q_omega, **rx.rate_prior(rest_s != 0))
    res_kf = kalman_filter(model, data, mask, at_rest=at_rest)
    omega, sd = np.asarray(res_kf.omega), np.sqrt(np.asarray(res_kf.omega_var))
    fn = fused_noise(model)
    # from the log's first sample: with --gaps longest the stretch starts later
    t = (0.0 if clock is None else clock["start_s"]) + np.arange(data.shape[0]) / rate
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
            "drift_growth": {"value": float(fn.drift_growth), "unit": f"({args.units})^2/s"}}})
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax = fig.subplots()
    shown = data if mask is None else np.where(mask, data, np.nan)  # gaps left blank
    for i, nm in enumerate(names):
        ax.plot(t, shown[:, i], lw=0.4, alpha=0.6, label=f"raw {nm}")
    ax.plot(t, omega, "k", lw=0.8, label="Kalman filter")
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


NOT_WORSE_TOL = 0.01  # "not worse": held-out RMSE at most 1% above the Allan-derived filter's
_NO_REST = ("--rest 0: the log has no rest period, so the raw gyros and the baselines keep "
            "their offsets (nothing to calibrate them on), the filters have no zero-rate "
            "update and take the first sample's rate as unknown, and the scores start at the "
            "first sample")
ALLAN_KF, TUNED_KF = "Kalman filter, Allan-derived", "Kalman filter, tuned"


def _rest_in_part_read(args, rest_s, rate, clock, first_row) -> int:
    """The samples of --rest (the file's first `rest_s` seconds) in the part read: with
    --gaps longest that part may start later, and counted from its own start the rest would
    pin a stretch that may be moving. A rest that ends before it is an error."""
    if rest_s == 0:  # no rest: nothing to count, nothing to pin
        return 0
    start_s = 0.0 if clock is None else clock["start_s"]
    n_rest = round((rest_s - start_s) * rate)
    if start_s > 0 and n_rest <= 0:
        raise ValueError(f"--rest {rest_s:g} s ends before the part of the log that is read: "
                         f"the longest stretch without a gap starts {start_s:g} s after the "
                         f"first sample (data row {first_row + 1}), and the rest is counted "
                         "from the first sample")
    if start_s > 0:
        _note(args, f"the part read starts {start_s:g} s into the log (--gaps longest): its "
                    f"first {n_rest / rate:g} s are what is left of --rest {rest_s:g} s")
    return n_rest


def _check_still(args, z_rest, params, rate, rest_s):
    """Without a truth, --rest is taken on trust; a note where the gyros' average varies over
    it 3x more (rms) than their white noise explains, as it would if the log moved there."""
    from ._array_model import GyroArrayModel

    rows = np.isfinite(z_rest).any(axis=1)  # with --gaps, the samples some gyro has
    if rows.sum() < 50:
        return
    white = np.asarray(GyroArrayModel.from_noise(params, rate, q_omega=1.0).N) ** 2 * rate
    avg = np.nanmean(z_rest[rows], axis=1)
    expected = float(np.sqrt(np.mean(white) / z_rest.shape[1]))
    seen = float(np.nanstd(avg))
    if seen > 3.0 * expected:
        _note(args, f"over --rest {rest_s:g} s the gyros' average varies by {seen:.3g} "
                    f"{args.units} rms, {seen / expected:.1f}x what their white noise explains "
                    f"({expected:.3g} {args.units}): if the log moves there, the zero-rate "
                    "update reads the motion as bias")


def _check_at_rest(truth, skip, rest_s, unit, first_row=0):
    """The --rest period is where the raw gyros' offsets are read and the filters take their
    zero-rate update (the baselines' and the filters' scores depend on it): the truth must be
    at rest there, within 1% of its largest rate. `first_row`: the file's data row of
    truth[0] (with --gaps longest)."""
    truth = np.asarray(truth)
    top = float(np.max(np.abs(truth)))
    moving = np.abs(truth[:skip]) > 0.01 * top
    if moving.any():
        raise ValueError(
            f"the truth column moves during the first --rest {rest_s:g} s (from data row "
            f"{first_row + int(np.argmax(moving)) + 1}, up to "
            f"{float(np.max(np.abs(truth[:skip]))):.3g} "
            f"{unit}): that is where the raw gyros' offsets are read and the filter's biases "
            "pinned. Start the log at rest, or give a --rest that ends before the motion")


def _tune_and_score(z, truth, fs, params, *, q_omega, loss, holdout, rest_s, burn_in_s,
                    max_steps, unit, say, verbose, first_row=0, start_s=0.0):
    """Tune the Allan-derived filter on the first (1 - holdout) of a rate-table log and score
    it, the tuned filter and the baselines on the held-out rest. Validates before any work.
    `rest_s` and `burn_in_s` count from the file's first sample; the part read (`z`) starts
    `start_s` after it (with --gaps longest)."""
    from fitting import tune_filter

    from . import _rate_experiment as rx
    from ._array_model import GyroArrayModel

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
                      max_steps=max_steps, verbose=verbose)
    say(f"  {_short_status(res.status)} after {res.steps} BFGS steps "
        f"({len(res.loss_history)} loss evaluations) in {res.seconds:.1f} s; scoring on the "
        f"held-out {t_len - n_train:,} samples")
    # the rest in the part read (with --gaps longest it starts `start_s` into the file)
    held = rx.run_holdout(z, truth, fs, {ALLAN_KF: start, TUNED_KF: res.model}, n_train,
                          rest_s=skip / fs, unit=unit)
    settings = {"loss": loss, "holdout": holdout, "rest_s": rest_s,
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
        notes.append(f"Not constrained by this log (flat directions of the loss): "
                     f"{', '.join(weak)}; their tuned values mean little.")
    gone = [k for k, v in ratios.items() if v < 1e-6 or v > 1e6]
    if gone:
        notes.append(f"Driven to the edge of the range (more than 10^6 from the start): "
                     f"{', '.join(gone)}. The loss prefers a limit the model does not describe "
                     "(the rate profile or the gyro noise is far from the filter's model).")
    return notes


def _tune_report(out, stem, title, res, held, settings, unit, mismatch, meta, extra_md="",
                 extra_json=None):
    """Write <stem>.json, <stem>.md, <stem>_loss.png and <stem>_error.png; returns the report
    text and the verdict."""
    from fitting._report import plot_tune_loss

    from . import _rate_experiment as rx
    from ._io import atomic_write, write_json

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
    err_fig = rx.plot_holdout_error(held, ALLAN_KF, TUNED_KF)
    write_json(out / f"{stem}.json", doc)
    atomic_write(out / f"{stem}.md", lambda tmp: Path(tmp).write_text(report))
    _save_figure(loss_fig, out / f"{stem}_loss.png")
    _save_figure(err_fig, out / f"{stem}_error.png")
    return report, verdict


def _tune(args) -> int:

    say = _Progress(args.quiet)
    if not 0 < args.holdout < 1:  # before reading anything
        raise ValueError(f"--holdout must lie strictly between 0 and 1 (the fraction of the log "
                         f"held out for scoring), got {args.holdout}")
    if args.q_omega is not None and not (np.isfinite(args.q_omega) and args.q_omega > 0):
        raise ValueError(f"--q-omega must be a positive PSD [unit^2/s^3], got {args.q_omega}")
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
        first_row=log.first_row)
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
    say(f"wrote {out / 'tune.json'}, {out / 'tune.md'}, {out / 'tune_loss.png'} and "
        f"{out / 'tune_error.png'}")
    if res.status != "success":
        print(f"gyrojax: tuning did not converge ({_short_status(res.status)}); the outputs "
              "hold the last iterate (try --max-steps, or see tune.md for a parameter that "
              "ran off)", file=sys.stderr)
        return 1
    return 0


def _number_list(text, name, kind):
    try:
        values = [kind(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name} must be comma-separated {kind.__name__}s, got {text!r}") \
            from None
    if not values:
        raise ValueError(f"{name} is empty")
    return values


def _montecarlo(args) -> int:
    import fitting  # the command line may use both sides
    from fitting._montecarlo import REST_SECONDS, check_correlation

    from . import _paper
    from ._io import atomic_write, write_json
    from ._noise import NoiseParams

    say = _Progress(args.quiet)
    sizes = _number_list(args.sizes, "--sizes", int)
    if min(sizes) < 1:
        raise ValueError(f"--sizes: array sizes are numbers of gyros, 1 or more; got "
                         f"{args.sizes}")
    rhos = _number_list(args.rho, "--rho", float)
    for rho in rhos:  # all of them before the first scenario's minutes of work
        check_correlation(rho, max(sizes), f"--rho {rho:g}")
    if args.tune < 0:
        raise ValueError(f"--tune must be 0 (no tuning) or a training log length in s, got "
                         f"{args.tune:g}")
    if args.rate_table <= REST_SECONDS:
        raise ValueError(f"--rate-table {args.rate_table:g} s must be longer than the "
                         f"{REST_SECONDS:g} s at rest that start it")
    if args.params is None and args.channel != 0:
        raise ValueError("--channel picks a channel of --params; give --params too")
    if args.params is not None:
        every = _params_from_fit_json(args.params, None, args.units)
        if not 0 <= args.channel < every.N.shape[0]:
            raise ValueError(f"{args.params}: no channel {args.channel} (it has "
                             f"{every.N.shape[0]})")
        params = NoiseParams(N=float(every.N[args.channel]), K=float(every.K[args.channel]))
        source = f"{args.params}, channel {args.channel}"
    else:
        if args.units != "deg/s":
            raise ValueError("the default gyro (AM-GYRO V02, Table 3) is given in deg/s; pass "
                             "--params for another unit")
        x = _paper.am_gyro_v02("deg/s")
        params = NoiseParams(N=float(x.N[0]), K=float(x.K[0]), B=float(x.B[0]))
        source = "AM-GYRO V02 X axis (Cho & Kwag 2021, Table 3)"
    say(f"gyro: {source}; sizes {sizes}, {args.runs} runs, rho {rhos}, fs {args.rate:g} Hz")
    results = []
    for rho in rhos:
        results.append(fitting.monte_carlo(
            params, args.rate, args.q_omega, sizes=sizes, runs=args.runs, rho=rho,
            static_seconds=args.static, rate_seconds=args.rate_table, tune_seconds=args.tune,
            seed=args.seed, unit=args.units, progress=lambda m, r=rho: say(f"rho {r:g}: {m}")))
    out = Path(args.out)
    doc = {"gyro": {"source": source, "N": {"value": float(params.N),
                                            "unit": f"{args.units}/sqrt(Hz)"},
                    "K": {"value": float(params.K), "unit": f"{args.units}/s/sqrt(Hz)"}},
           "scenarios": [r.to_json() for r in results]}
    first = doc["scenarios"][0]["sizes"]  # the first --rho's, at the top level as a summary
    doc = {"sizes": [row["n_gyros"] for row in first],
           "fused_N": [row["arw_fit_median"]["value"] for row in first],
           "predicted_N": [row["arw_predicted"]["value"] for row in first],
           "N_unit": f"{args.units}/sqrt(Hz)", "summary_rho": rhos[0], **doc}
    md = "\n\n".join([f"# Monte-Carlo over array sizes\n\nGyro: {source}."]
                     + [r.table_markdown() for r in results]) + "\n"
    fig = fitting.plot_monte_carlo(results)
    # everything is computed before the first file is written: a failure leaves no output
    write_json(out / "montecarlo.json", doc)
    atomic_write(out / "montecarlo.md", lambda tmp: Path(tmp).write_text(md))
    _save_figure(fig, out / "montecarlo.png")
    if not args.quiet:
        print(md, file=sys.stderr)
    say(f"wrote {out / 'montecarlo.json'}, {out / 'montecarlo.md'} and {out / 'montecarlo.png'}")
    return 0


def _number(text: str) -> float:
    """An option's number: NaN and inf are refused by argparse, naming the option."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _positive(text: str) -> float:
    """An option's number that must be > 0 (a duration, a PSD), refused by argparse otherwise."""
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _timing_options(cmd, fill: bool = False) -> None:
    cmd.add_argument("--time", help="the timestamp column (name or 0-based index): the rate "
                     "is read from it and the log checked for gaps; never taken as a channel")
    cmd.add_argument("--time-unit", choices=("s", "ms", "us", "ns"),
                     help="unit of --time (default: the unit its header gives in brackets, "
                     "e.g. '#timestamp [ns]', else s)")
    cmd.add_argument("--gaps", choices=("error", "longest", "fill") if fill else (
        "error", "longest"),
                     help="what a gap in the timestamps does: stop with an error (default), "
                     "analyse the longest stretch without one" + (
                         ", or fill it with masked samples the filter steps through"
                         if fill else ""))


_UNITS_HELP = ("rate unit of the log: rad/s, mrad/s, urad/s, deg/s, mdeg/s, deg/min, deg/h, "
               "rad/h, rpm, rps (default: the unit the column headers give in brackets, e.g. "
               "'gx [rad/s]', or a common log's naming convention, else deg/s)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyrojax", description="Noise characterisation and fusion of MEMS gyroscopes.")
    sub = parser.add_subparsers(dest="command", required=True)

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
    demo.set_defaults(func=_demo)

    allan = sub.add_parser("allan", help="Allan deviation of a rate log (CSV or .npy)")
    allan.add_argument("file", help="CSV (header optional) or .npy log, one column per channel")
    allan.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(allan)
    allan.add_argument("--columns", help="comma-separated column names or 0-based indices")
    allan.add_argument("--units", help=_UNITS_HELP)
    allan.add_argument("--json", required=True, help="output JSON path")
    allan.add_argument("--plot", help="output PNG path")
    allan.add_argument("--taus", default="log", help="octave, decade, log (default), all, or "
                       "comma-separated averaging times in s")
    allan.add_argument("--confidence", type=_number, default=0.683)
    allan.add_argument("--chunk-size", type=int, help="read a .npy out of core in chunks")
    allan.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    allan.set_defaults(func=_allan)

    fit = sub.add_parser("fit", help="Allan deviation and noise-model fit of rate logs")
    fit.add_argument("files", nargs="+", help="CSV or .npy logs, one column per gyro axis")
    fit.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(fit)
    fit.add_argument("--units", help=_UNITS_HELP)
    fit.add_argument("--columns", help="comma-separated column names or 0-based indices")
    fit.add_argument("--json", required=True, help="output JSON with every channel's fit")
    fit.add_argument("--plot", help="folder for one PNG per channel")
    fit.add_argument("--plot-units", help="y-axis unit of the plots (default deg/h)")
    fit.add_argument("--kalibr", help="folder for one Kalibr <stem>.imu.yaml per file")
    fit.add_argument("--terms", default="Q,N,B,K,R,G",
                     help="candidate terms (default Q,N,B,K,R,G; G: a Gauss-Markov rate with "
                     "its correlation time Tc)")
    fit.add_argument("--no-select", action="store_true",
                     help="fit exactly --terms instead of selecting the supported ones")
    fit.add_argument("--chunk-size", type=int, help="read .npy logs out of core in chunks of "
                     "this many samples (automatic above 1 GiB as float64)")
    fit.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    fit.set_defaults(func=_fit)

    fuse = sub.add_parser("fuse", help="Kalman-fuse an array log into one rate")
    fuse.add_argument("file", help="CSV or .npy log, one column per gyro (same axis)")
    fuse.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(fuse, fill=True)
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
    fuse.add_argument("--out", required=True, help="output folder")
    fuse.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    fuse.set_defaults(func=_fuse)

    tune = sub.add_parser("tune", help="tune the array filter's noise on a rate-table log and "
                          "score it on a held-out part")
    tune.add_argument("file", help="CSV or .npy log: one column per gyro and a truth column")
    tune.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(tune)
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
    tune.add_argument("--quiet", action="store_true", help="no progress or loss lines")
    tune.set_defaults(func=_tune)

    mc = sub.add_parser("montecarlo", help="Monte-Carlo of the array filter over array sizes")
    mc.add_argument("--sizes", default="1,2,4,8,16", help="array sizes (default %(default)s)")
    mc.add_argument("--runs", type=int, default=32, help="simulated arrays per size (default 32)")
    mc.add_argument("--rho", default="0", help="comma-separated correlations between gyros "
                    "(white noise and random walk), one scenario each (default 0)")
    mc.add_argument("--params", help="`gyrojax fit` JSON: the gyro to simulate (default: the "
                    "paper's AM-GYRO V02 X axis, Table 3)")
    mc.add_argument("--channel", type=int, default=0,
                    help="which fitted channel of --params (0-based; default 0)")
    mc.add_argument("--units", default="deg/s", help="rate unit (default deg/s)")
    mc.add_argument("--rate", type=_number, default=100.0, help="sample rate in Hz (default 100)")
    mc.add_argument("--static", type=_positive, default=600.0,
                    help="static log per run [s] (Allan fit of the output; default 600)")
    mc.add_argument("--rate-table", type=_positive, default=30.0,
                    help="rate-table log per run [s] (the paper's profile; default 30)")
    mc.add_argument("--tune", type=_number, default=0.0,
                    help="also tune each size's filter on a training log this long [s] "
                    "(default 0: no tuning)")
    mc.add_argument("--q-omega", type=_positive, help="rate random-walk PSD [unit^2/s^3] "
                    "(default: from the profile)")
    mc.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    mc.add_argument("--out", required=True, help="output folder")
    mc.add_argument("--quiet", action="store_true", help="no progress on stderr (notes stay)")
    mc.set_defaults(func=_montecarlo)
    return parser


def _use_compilation_cache() -> None:
    """Keep the compiled programs on disk between runs: a first `gyrojax fit` spends about
    half its time compiling. The cache lives in $GYROJAX_CACHE_DIR, by default
    ~/.cache/gyrojax/jax (under $XDG_CACHE_HOME where set); GYROJAX_CACHE_DIR=off turns it
    off. A cache configured for JAX itself (JAX_COMPILATION_CACHE_DIR) is left as it is."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    where = os.environ.get("GYROJAX_CACHE_DIR")
    if where is not None and where.strip().lower() in ("", "off", "none", "0"):
        return
    if where is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        where = os.path.join(base, "gyrojax", "jax")
    try:
        os.makedirs(where, exist_ok=True)
    except OSError:
        return  # nowhere to write: compile as usual
    if not os.access(where, os.W_OK):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # JAX recompiles when an entry cannot be read or written (another run writing it at the
    # same time, a full disk): nothing for the user to act on
    warnings.filterwarnings("ignore", message="Error (reading|writing) persistent compilation")


_IMAGE_SUFFIXES = (".png", ".pdf", ".svg")


def _check_outputs(args):
    """Output paths that cannot be written are refused before any work (a fit takes minutes)."""
    from ._io import _special

    for opt, folder in (("out", True), ("kalibr", True), ("json", False),
                        ("plot", args.func is _fit)):  # fit's --plot is a folder of plots
        raw = getattr(args, opt, None)
        if raw is None:
            continue
        path = Path(raw)
        if folder and path.exists() and not path.is_dir():
            raise ValueError(f"--{opt} {path}: is a file; give a folder")
        if folder and path.suffix.lower() in _IMAGE_SUFFIXES and not path.exists():
            raise ValueError(f"--{opt} {raw}: names a folder (one plot per channel goes into "
                             "it), not an image file; give a folder name")
        if not folder and (path.is_dir() or raw.endswith(("/", os.sep))):
            raise ValueError(f"--{opt} {raw}: is a folder; give a file name")
        if opt == "plot" and not folder and path.suffix.lower() not in _IMAGE_SUFFIXES:
            raise ValueError(f"--plot {raw}: give a file name ending in .png, .pdf or .svg")
        above = next((a for a in path.parents if a.exists()), None)
        if above is not None and not above.is_dir():
            raise ValueError(f"--{opt} {path}: {above} is a file, not a folder")
        if above is not None and not _special(path):
            written_in = path if folder and path.is_dir() else above
            try:  # a read-only folder is found now, not after the work
                tempfile.TemporaryFile(dir=os.path.realpath(written_in)).close()
            except OSError as e:
                raise ValueError(f"--{opt} {raw}: cannot write in {written_in} "
                                 f"({e.strerror or e})") from None


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    _use_compilation_cache()
    if hasattr(args, "time"):
        if args.rate is None and args.time is None:
            print("gyrojax: error: give the sample rate with --rate, or a timestamp column "
                  "with --time to read it from", file=sys.stderr)
            return 2
        given = [o for o, v in (("--time-unit", args.time_unit), ("--gaps", args.gaps)) if v]
        if given and args.time is None:
            print(f"gyrojax: error: {' and '.join(given)} set how --time is read; give --time "
                  "too", file=sys.stderr)
            return 2
        args.time_unit_source = "--time-unit" if args.time_unit else None  # or a header
        args.time_unit, args.gaps = args.time_unit or "s", args.gaps or "error"
    if hasattr(args, "units"):
        args.units_source = "--units" if args.units is not None else None  # or a header
        args.units = args.units or "deg/s"
    for opt in ("units", "plot_units"):  # 'rad/sec', 'dps', 'deg/hr' as RATE_UNITS names them
        if getattr(args, opt, None) is not None:
            from .units import canonical_rate_unit

            try:
                setattr(args, opt, canonical_rate_unit(getattr(args, opt)))
            except ValueError as e:
                print(f"gyrojax: error: --{opt.replace('_', '-')}: {e}", file=sys.stderr)
                return 2
    if getattr(args, "rate", 1.0) is not None and getattr(args, "rate", 1.0) <= 0:
        print(f"gyrojax: error: --rate must be a positive sample rate in Hz, got {args.rate}",
              file=sys.stderr)
        return 2
    from ._io import outputs_together

    held = {"files": []}
    try:
        _check_outputs(args)
        with outputs_together() as held:  # all of a command's files, or none
            return args.func(args)
    except (ValueError, TypeError, OSError) as e:
        print(f"gyrojax: error: {e}", file=sys.stderr)
        if held["files"]:  # a 'wrote ...' line above named a file that was not kept
            print("gyrojax: no output was written", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gyrojax: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        from fitting import FitError

        if isinstance(e, FitError):
            print(f"gyrojax: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
