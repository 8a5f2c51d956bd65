"""The `gyrojax` command line: `gyrojax demo`, `gyrojax allan`, `gyrojax fit`."""

import argparse
import sys
import time
from pathlib import Path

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

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, format="png"))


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
    _demo_fit(allan, names, out, duration, say)
    return 0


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
    fig = plot_allan(allan, _stack_params(paper_model, names), unit="deg/s",
                     display_unit="deg/h", model_fs=allan.fs, model_label="fitted N+B+K model",
                     names=[f"AM-GYRO V02, {a} axis (simulated)" for a in names],
                     notes=[fit_note(paper_model[a], "deg/s") for a in names],
                     title="Noise-model fit (95% intervals)")
    _save_figure(fig, out / "fit.png")
    say(f"wrote {out / 'fit.png'}, {out / 'fit.json'} and {out / 'table3.md'}")


def _stack_params(fits, names):
    """One NoiseParams with an entry per axis, from per-axis fits."""
    from ._noise import FIELDS, NoiseParams

    return NoiseParams(**{f: np.array([float(getattr(fits[a].params, f)) for a in names])
                          for f in FIELDS})


def _params_json(params, unit, names):
    from ._io import json_number
    from ._noise import FIELDS, PARAM_UNITS

    p = params.broadcast()
    return {
        name: {f: {"value": json_number(np.ravel(getattr(p, f))[i]),
                   "unit": PARAM_UNITS[f].format(u=unit)} for f in FIELDS}
        for i, name in enumerate(names)
    }


def _allan(args) -> int:
    from . import units
    from ._allan import allan_variance
    from ._io import allan_to_json, load_log, write_json
    from ._plot import plot_allan

    say = _Progress(args.quiet)
    units.rate_factor(args.units)  # reject an unknown unit before any work
    taus = args.taus
    if taus not in ("octave", "decade", "log", "all"):
        try:
            taus = np.array([float(t) for t in taus.split(",")])
        except ValueError:
            raise ValueError(f"--taus must be octave, decade, log, all or comma-separated "
                             f"seconds, got {args.taus!r}") from None
    if args.chunk_size is not None:
        if not args.file.endswith(".npy") or args.columns is not None:
            raise ValueError("--chunk-size (out-of-core) needs a .npy file and no --columns")
        say(f"reading {args.file} out of core in chunks of {args.chunk_size:,} samples")
        allan = allan_variance(args.file, args.rate, taus, confidence=args.confidence,
                               chunk_size=args.chunk_size)
        names = [f"col{i}" for i in range(allan.n_channels)]
    else:
        say(f"reading {args.file}")
        data, names = load_log(args.file, args.columns)
        say(f"  {data.shape[0]:,} samples x {data.shape[1]} channel(s) {names}; "
            "computing the Allan deviation")
        allan = allan_variance(data, args.rate, taus, confidence=args.confidence)
    write_json(args.json, allan_to_json(allan, names, args.units))
    say(f"wrote {args.json}")
    if args.plot:
        fig = plot_allan(allan, unit=args.units, display_unit=args.units, names=names,
                         title=Path(args.file).name)
        _save_figure(fig, args.plot)
        say(f"wrote {args.plot}")
    return 0


def _fit(args) -> int:
    from fitting import fit_allan
    from fitting._report import fit_note, kalibr_values, kalibr_yaml

    from . import units
    from ._allan import allan_variance
    from ._io import atomic_write, json_number, load_log, write_json
    from ._plot import plot_allan

    units.rate_factor(args.units)
    terms = tuple(t.strip() for t in args.terms.split(","))
    for f in args.files:
        if not Path(f).exists():
            raise ValueError(f"{f}: no such file")
    bar = _Bar(3 * len(args.files), args.quiet)
    channels, kalibr_files, failures = [], {}, 0
    for path in args.files:
        stem = Path(path).stem
        data, names = load_log(path, args.columns)
        bar.step(f"{Path(path).name}: {data.shape[0]:,} x {data.shape[1]} loaded")
        allan = allan_variance(data, args.rate, "log")
        del data
        bar.step(f"{Path(path).name}: Allan deviation, {len(allan.tau)} taus")
        fits = fit_allan(allan, terms=terms, select=not args.no_select, throw=False)
        fits = fits if isinstance(fits, list) else [fits]
        bar.step(f"{Path(path).name}: fitted {len(fits)} channel(s)")
        axes, notes, models = {}, [], []
        for name, fit in zip(names, fits):
            entry = {"name": name, "file": str(path)}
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
                             chi2=fit.chi2, dof=fit.dof, confidence=fit.confidence)
                axes[name] = kalibr_values(fit, args.units)
                entry["kalibr"] = axes[name]
                notes.append(fit_note(fit, args.units))
                models.append(fit.params)
            channels.append(entry)
        if args.plot:
            for i, name in enumerate(names):
                fig = plot_allan(allan.channel(i), models[i], unit=args.units,
                                 display_unit=args.plot_units, names=[f"{stem}: {name}"],
                                 model_fs=args.rate, notes=[notes[i]], model_label="fitted model")
                _save_figure(fig, Path(args.plot) / f"{stem}_{name}.png")
        if args.kalibr and axes:
            text = kalibr_yaml(str(path), axes, args.rate)
            target = Path(args.kalibr) / f"{stem}.imu.yaml"
            atomic_write(target, lambda tmp, text=text: Path(tmp).write_text(text))
            kalibr_files[str(path)] = str(target)
    write_json(args.json, {"unit": args.units, "fs": args.rate, "channels": channels,
                           "kalibr_files": kalibr_files})
    if not args.quiet:
        for c in channels:
            kept = "+".join(c["terms"]) or "-"
            print(f"{c['file']} {c['name']}: {kept} ({c['status']})", file=sys.stderr)
        print(f"wrote {args.json}", file=sys.stderr)
    return 1 if failures else 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyrojax", description="Noise characterisation and fusion of MEMS gyroscopes.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="simulate the paper's AM-GYRO V02 axes and analyse them")
    demo.add_argument("--out", default="gyrojax-demo", help="output folder (default %(default)s)")
    demo.add_argument("--duration", type=float, default=3600.0,
                      help="simulated log length in s (default %(default)s)")
    demo.add_argument("--paper-length", action="store_true",
                      help="simulate the paper's full 6 h 40 min (24 M samples per axis)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true", help="no progress messages")
    demo.set_defaults(func=_demo)

    allan = sub.add_parser("allan", help="Allan deviation of a rate log (CSV or .npy)")
    allan.add_argument("file", help="CSV (header optional) or .npy log, one column per channel")
    allan.add_argument("--rate", type=float, required=True, help="sample rate in Hz")
    allan.add_argument("--columns", help="comma-separated column names or 0-based indices")
    allan.add_argument("--units", default="deg/s", help="rate unit of the log (default deg/s)")
    allan.add_argument("--json", required=True, help="output JSON path")
    allan.add_argument("--plot", help="output PNG path")
    allan.add_argument("--taus", default="log", help="octave, decade, log (default), all, or "
                       "comma-separated averaging times in s")
    allan.add_argument("--confidence", type=float, default=0.683)
    allan.add_argument("--chunk-size", type=int, help="read a .npy out of core in chunks")
    allan.add_argument("--quiet", action="store_true")
    allan.set_defaults(func=_allan)

    fit = sub.add_parser("fit", help="Allan deviation and noise-model fit of rate logs")
    fit.add_argument("files", nargs="+", help="CSV or .npy logs, one column per gyro axis")
    fit.add_argument("--rate", type=float, required=True, help="sample rate in Hz")
    fit.add_argument("--units", default="deg/s", help="rate unit of the logs (default deg/s)")
    fit.add_argument("--columns", help="comma-separated column names or 0-based indices")
    fit.add_argument("--json", required=True, help="output JSON with every channel's fit")
    fit.add_argument("--plot", help="folder for one PNG per channel")
    fit.add_argument("--plot-units", default="deg/h", help="y-axis unit of the plots")
    fit.add_argument("--kalibr", help="folder for one Kalibr <stem>.imu.yaml per file")
    fit.add_argument("--terms", default="Q,N,B,K,R", help="candidate terms (default Q,N,B,K,R)")
    fit.add_argument("--no-select", action="store_true",
                     help="fit exactly --terms instead of selecting the supported ones")
    fit.add_argument("--quiet", action="store_true")
    fit.set_defaults(func=_fit)
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if getattr(args, "rate", 1.0) is not None and getattr(args, "rate", 1.0) <= 0:
        print(f"gyrojax: error: --rate must be a positive sample rate in Hz, got {args.rate}",
              file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except (ValueError, TypeError, OSError) as e:
        print(f"gyrojax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gyrojax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
