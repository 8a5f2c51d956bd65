"""The `gyrojax` command line: `gyrojax demo`, `allan`, `fit` and `fuse`."""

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
    paper_model = _demo_fit(allan, names, out, duration, say)
    _demo_fuse(paper_model, names, out, args.seed, say)
    return 0


def _demo_fuse(fits, names, out, seed, say):
    """The paper's rate-table test with the two fitted axes as two gyros in series."""
    import jax

    from . import _rate_experiment as rx
    from ._io import atomic_write, write_json

    params = _stack_params(fits, names)
    params = _with_upper_k(params, fits, names)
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


def _with_upper_k(params, fits, names):
    """Each axis's K where the fit kept it, else its upper bound (the conservative choice)."""
    import equinox as eqx

    k = [float(fits[a].params.K) if "K" in fits[a].terms else float(fits[a].upper.K)
         for a in names]
    return eqx.tree_at(lambda p: p.K, params, np.asarray(k))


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
    return paper_model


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


def _params_from_fit_json(path, n_gyros, unit):
    """Per-gyro N and K from a `gyrojax fit` JSON (a dropped K at its upper bound)."""
    import json

    from . import units
    from ._noise import NoiseParams

    try:
        doc = json.loads(Path(path).read_text())
        channels = [c for c in doc["channels"] if c.get("params")]
        factor = units.rate_factor(doc["unit"]) / units.rate_factor(unit)
        n = [c["params"]["N"]["value"] for c in channels]
        k = [c["params"]["K"]["value"] if c["params"]["K"]["kept"] else c["params"]["K"]["upper"]
             for c in channels]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a `gyrojax fit` JSON ({type(e).__name__}: {e})") from None
    if len(channels) != n_gyros:
        raise ValueError(f"{path}: has {len(channels)} fitted channel(s), the log has {n_gyros} "
                         "gyro column(s)")
    for name, vals in (("N", n), ("K", k)):
        if any(v is None or not v > 0 for v in vals):
            raise ValueError(f"{path}: a channel has no usable {name} ({vals}); refit or pass "
                             "the filter a model by hand")
    return NoiseParams(N=np.asarray(n) * factor, K=np.asarray(k) * factor)


def _fuse(args) -> int:
    from . import _rate_experiment as rx
    from . import units
    from ._array_model import GyroArrayModel
    from ._fusion import fused_noise
    from ._io import atomic_write, load_log, write_json
    from ._kalman import kalman_filter

    say = _Progress(args.quiet)
    units.rate_factor(args.units)
    data, names = load_log(args.file, args.columns)
    truth = None
    if args.truth is not None:
        full, all_names = load_log(args.file, None)
        if args.truth not in all_names:
            raise ValueError(f"{args.file}: no column {args.truth!r} for --truth (columns: "
                             f"{all_names})")
        truth = full[:, all_names.index(args.truth)]
        keep = [i for i, nm in enumerate(names) if nm != args.truth]
        data, names = data[:, keep], [names[i] for i in keep]
    say(f"{args.file}: {data.shape[0]:,} samples x {data.shape[1]} gyro(s) {names}")
    params = _params_from_fit_json(args.params, data.shape[1], args.units)
    out = Path(args.out)
    if truth is not None:
        res = rx.run_rate_table(data, truth, args.rate, params, q_omega=args.q_omega,
                                rest_s=args.rest, unit=args.units)
        omega = res.outputs["Kalman filter"]
        q_omega = res.q_omega
        print(rx.table_markdown(res), file=sys.stderr)
        write_json(out / "rate_table.json", rx.rate_table_json(res))
        _save_figure(rx.plot_rate_table(res), out / "rate_table.png")
    else:
        q_omega = args.q_omega
        if q_omega is None:
            probe = GyroArrayModel.from_noise(params, args.rate, 1.0)
            q_omega = rx.q_omega_from_data(data, args.rate, float(
                np.mean(np.asarray(probe.N) ** 2) * args.rate / data.shape[1]))
    model = GyroArrayModel.from_noise(params, args.rate, q_omega)
    res_kf = kalman_filter(model, data)
    omega, sd = np.asarray(res_kf.omega), np.sqrt(np.asarray(res_kf.omega_var))
    fn = fused_noise(model)
    t = np.arange(data.shape[0]) / args.rate
    table = np.column_stack([t, omega, sd])
    atomic_write(out / "fused.csv", lambda tmp: np.savetxt(
        tmp, table, delimiter=",", header=f"t_s,omega_{args.units},omega_sd_{args.units}",
        comments=""))
    write_json(out / "fused.json", {
        "file": str(args.file), "unit": args.units, "fs": args.rate, "gyros": names,
        "q_omega": {"value": q_omega, "unit": f"({args.units})^2/s^3"},
        "fused_noise_prediction": {
            "N": {"value": float(fn.N), "unit": f"{args.units}/sqrt(Hz)"},
            "K": {"value": float(fn.K), "unit": f"{args.units}/s/sqrt(Hz)"},
            "drift_growth": {"value": float(fn.drift_growth), "unit": f"({args.units})^2/s"}}})
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    ax = fig.subplots()
    for i, nm in enumerate(names):
        ax.plot(t, data[:, i], lw=0.4, alpha=0.6, label=f"raw {nm}")
    ax.plot(t, omega, "k", lw=0.8, label="Kalman filter")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"rate [{args.units}]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{Path(args.file).name}: fused rate")
    _save_figure(fig, out / "fused.png")
    say(f"wrote {out / 'fused.csv'}, {out / 'fused.json'} and {out / 'fused.png'}")
    return 0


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

    fuse = sub.add_parser("fuse", help="Kalman-fuse an array log into one rate")
    fuse.add_argument("file", help="CSV or .npy log, one column per gyro (same axis)")
    fuse.add_argument("--rate", type=float, required=True, help="sample rate in Hz")
    fuse.add_argument("--params", required=True, help="`gyrojax fit` JSON, one channel per gyro")
    fuse.add_argument("--units", default="deg/s", help="rate unit of the log (default deg/s)")
    fuse.add_argument("--columns", help="comma-separated gyro column names or 0-based indices")
    fuse.add_argument("--q-omega", type=float, help="rate random-walk PSD [unit^2/s^3] "
                      "(default: from the data)")
    fuse.add_argument("--truth", help="a rate-table truth column: score raw, low-pass and "
                      "Kalman outputs against it")
    fuse.add_argument("--rest", type=float, default=2.0,
                      help="seconds at rest at the start (offset calibration; with --truth)")
    fuse.add_argument("--out", required=True, help="output folder")
    fuse.add_argument("--quiet", action="store_true")
    fuse.set_defaults(func=_fuse)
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
