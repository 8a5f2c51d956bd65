"""`gyrojax fit`: the Allan deviation and noise-model fit of each channel of one or more logs
(gyros and accelerometers, each in its own unit), as JSON, plots and the noise configurations
of Kalibr, OpenVINS, VINS-Fusion and ORB-SLAM3 (`fitting._configs`)."""

import sys
from pathlib import Path

from ._columns import _batch_units, channel_units
from ._logs import _constant_channels, _log_allan
from ._options import _UNITS_HELP, _number, _timing_options
from ._output import _file_parts, _output_stems, _save_figure, plots_to_a_folder
from ._progress import _Bar, _note

_MIN_FIT_SAMPLES = 100


@plots_to_a_folder
def run(args) -> int:
    from fitting._configs import FORMATS, estimator_config

    from .._io import atomic_write, stream_name, write_json
    from .._noise import TERMS

    formats = [f.strip() for f in (args.format or "kalibr").split(",")]
    if not formats or any(f not in FORMATS for f in formats) or len(set(formats)) < len(formats):
        raise ValueError(f"--format must be comma-separated names from {','.join(FORMATS)}, "
                         f"got {args.format!r}")
    if args.kalibr is None and (args.format is not None or args.inflate is not None):
        raise ValueError("--format and --inflate set the configuration files; give --kalibr "
                         "DIR, their folder, too")
    if args.inflate is not None and not args.inflate > 0:  # before the first file's work
        raise ValueError(f"--inflate is a factor > 0, got {args.inflate:g}")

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
    # per file and stream: reading (and its timestamps), the Allan deviation, the fit
    topics = getattr(args, "topics", None) or [getattr(args, "topic", None)]
    bar = _Bar((3 + (args.time is not None)) * len(args.files) * len(topics), args.quiet)
    channels, kalibr_files, config_files, failures = [], {}, {}, 0
    for path, stem in zip(args.files, stems):
        axes, rates_of = {}, {}  # over the file's streams: channel -> Kalibr values, rate
        for topic in topics:
            args.topic = topic
            entries, stream_axes, rate = _fit_stream(path, stem, args, terms, bar,
                                                     plot_units, several=len(topics) > 1)
            channels += entries
            failures += sum(e["status"].startswith("failed") for e in entries)
            axes.update(stream_axes)
            rates_of.update(dict.fromkeys(stream_axes, rate))
        if args.kalibr and axes:
            named = [n for n in (stream_name(path, t) for t in topics) if n]
            rate = _update_rate(axes, rates_of)
            for fmt in formats:
                suffix, text = estimator_config(fmt, str(path), axes, rate,
                                                topic=named[0] if len(named) == 1 else named,
                                                inflate=args.inflate, rates=rates_of)
                target = Path(args.kalibr) / f"{stem}{suffix}"
                atomic_write(target, lambda tmp, text=text: Path(tmp).write_text(text))
                config_files.setdefault(str(path), []).append(str(target))
                if fmt == "kalibr":
                    kalibr_files[str(path)] = str(target)
    rates = {c["fs"] for c in channels}  # one per file with --time: then per channel only
    write_json(args.json, {"unit": args.units, "fs": rates.pop() if len(rates) == 1 else None,
                           "channels": channels,
                           "kalibr_files": kalibr_files, "config_files": config_files})
    if not args.quiet:
        for c in channels:
            kept = "+".join(c["terms"]) or "-"
            print(f"{c['file']} {c['name']}: {kept} ({c['status']})", file=sys.stderr)
        print(f"wrote {args.json}", file=sys.stderr)
    return 1 if failures else 0


def _update_rate(axes: dict, rates_of: dict) -> float:
    """The rate the estimator's IMU topic runs at: the gyro's, where a bag's gyro and
    accelerometer come on topics of their own rates (RealSense; its united topic runs at the
    gyro's rate). The densities and random walks are continuous-time: the rate only sets how
    the estimator discretises them."""
    gyro = [rates_of[a] for a, v in axes.items() if "gyroscope_noise_density" in v]
    return (gyro or list(rates_of.values()))[0]


def _fit_stream(path, stem, args, terms, bar, plot_units, several: bool):
    """One stream of a log (the file, or one --topic of a bag): its Allan deviations and fits,
    plots; returns the JSON entries, {channel: Kalibr values} and the rate [Hz]. With
    `several` streams per file the channels are told apart by their topic."""
    from fitting import fit_allan
    from fitting._report import fit_note, kalibr_values

    from .._io import json_number
    from .._plot import plot_allan
    from ..units import unit_kind

    topic = args.topic if several else None
    allan, names, clock = _log_allan(path, args.rate, args.columns, "log", 0.683,
                                     args.chunk_size, bar.step, args.quiet, args)
    rate = allan.fs
    units_of = channel_units(args, names)
    where = f"{path}" + (f" topic {topic}" if topic else "")
    if allan.n_samples < _MIN_FIT_SAMPLES:
        raise ValueError(f"{where}: {allan.n_samples} samples are too few to fit a noise "
                         f"model (at least {_MIN_FIT_SAMPLES}; a useful fit takes thousands)")
    for i in _constant_channels(allan):
        raise ValueError(f"{where}: column {names[i]!r} is constant: it has no noise to fit; "
                         "leave it out with --columns")
    bar.step(f"{Path(path).name}: Allan deviation, {len(allan.tau)} taus")
    try:
        fits = fit_allan(allan, terms=terms, select=not args.no_select, throw=False)
    except ValueError as e:  # e.g. a constant channel: an AVAR of zeros
        raise ValueError(f"{where}: {e}") from None
    fits = fits if isinstance(fits, list) else [fits]
    bar.step(f"{Path(path).name}: fitted {len(fits)} channel(s)")
    key = (lambda n: f"{topic} {n}") if topic else (lambda n: n)  # noqa: E731
    entries, axes, notes, models = [], {}, [], []
    for name, fit, unit in zip(names, fits, units_of):
        entry = {"name": name, "file": str(path), "fs": rate, "unit": unit,
                 "kind": unit_kind(unit), "n_samples": allan.n_samples}
        if topic:
            entry["topic"] = topic
        if clock is not None:
            entry["clock"] = clock
        if isinstance(fit, str):
            print(f"gyrojax: {where} column {name!r}: fit failed: {fit}", file=sys.stderr)
            entry.update(status=f"failed: {fit}", terms=[], params=None)
            notes.append(f"fit failed: {fit}")
            models.append(None)
        else:
            entry.update(status=fit.status, terms=list(fit.terms),
                         params=fit.to_json(unit),
                         datasheet={k: {"value": json_number(v[0]), "low": json_number(v[1]),
                                        "high": json_number(v[2]), "unit": v[3]}
                                    for k, v in fit.to_datasheet(unit).items()},
                         chi2=fit.chi2, dof=fit.dof, confidence=fit.confidence,
                         quality=fit.quality())
            axes[key(name)] = kalibr_values(fit, unit)
            entry["kalibr"] = axes[key(name)]
            notes.append(fit_note(fit, unit))
            models.append(fit.params)
        entries.append(entry)
    if args.plot:
        labels = [key(n) for n in names]
        for i, (label, part) in enumerate(zip(labels, _file_parts(labels))):
            shown = plot_units if unit_kind(units_of[i]) == "rate" else units_of[i]
            fig = plot_allan(allan.channel(i), models[i], unit=units_of[i],
                             display_unit=shown, names=[f"{stem}: {label}"],
                             model_fs=rate, notes=[notes[i]], model_label="fitted model")
            _save_figure(fig, Path(args.plot) / f"{stem}_{part}.png")
    return entries, axes, rate


def add_parser(sub) -> None:
    """The `gyrojax fit` subcommand and its options."""
    fit = sub.add_parser("fit", help="Allan deviation and noise-model fit of rate logs")
    fit.add_argument("files", nargs="+", help="CSV or .npy logs, one column per gyro axis")
    fit.add_argument("--rate", type=_number, help="sample rate in Hz (or --time)")
    _timing_options(fit)
    fit.add_argument("--units", help=_UNITS_HELP)
    fit.add_argument("--columns", help="comma-separated column names or 0-based indices")
    fit.add_argument("--json", required=True, help="output JSON with every channel's fit")
    fit.add_argument("--plot", help="folder for one PNG per channel")
    fit.add_argument("--plot-units", help="y-axis unit of the plots (default deg/h)")
    fit.add_argument("--kalibr", help="folder for one Kalibr <stem>.imu.yaml per file (and the "
                     "--format files)")
    fit.add_argument("--format",
                     help="comma-separated estimator configurations to write into the --kalibr "
                     "folder: kalibr (<stem>.imu.yaml, default), openvins "
                     "(<stem>.kalibr_imu_chain.yaml), vins (<stem>.vins_imu.yaml), orbslam3 "
                     "(<stem>.orbslam3_imu.yaml); each in its project's units and convention")
    fit.add_argument("--inflate", type=_number,
                     help="multiply every noise value written by this factor (recorded in the "
                     "files with the reason); never applied unless given")
    fit.add_argument("--terms", default="Q,N,B,K,R,G",
                     help="candidate terms (default Q,N,B,K,R,G; G: a Gauss-Markov rate with "
                     "its correlation time Tc)")
    fit.add_argument("--no-select", action="store_true",
                     help="fit exactly --terms instead of selecting the supported ones")
    fit.add_argument("--chunk-size", type=int, help="read .npy logs out of core in chunks of "
                     "this many samples (automatic above 1 GiB as float64)")
    fit.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    fit.set_defaults(func=run, accelerometers=True, several_topics=True)
