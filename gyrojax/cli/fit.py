"""`gyrojax fit`: the Allan deviation and noise-model fit of each channel of one or more logs
(gyros and accelerometers, each in its own unit), as JSON, plots and the noise configurations
of Kalibr, OpenVINS, VINS-Fusion and ORB-SLAM3 (`fitting._configs`)."""

import copy
import os
import sys
from pathlib import Path

from ._columns import _batch_units, _note_default_units, channel_units
from ._logs import _constant_channels, _log_allan
from ._options import _UNITS_HELP, _number, _timing_options
from ._output import _figure_bytes, _file_parts, _output_stems, plots_to_a_folder
from ._progress import _Bar, _note

_MIN_FIT_SAMPLES = 100


@plots_to_a_folder
def run(args) -> int:
    from fitting._batch import map_files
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
    _note_default_units(args)  # once, here: each file's task works on a copy of args
    stems = _output_stems(args.files)
    if (args.plot or args.kalibr) and stems != [Path(f).stem for f in args.files]:
        _note(args, "files share a name; their plots and Kalibr files are named "
              + ", ".join(f"{f} -> {st}" for f, st in zip(args.files, stems)
                          if Path(f).stem != st))
    # per file: its streams read (and their timestamps), the Allan deviations, the fits, the
    # plots drawn; one task each (`fitting._batch`), here or on Dask workers
    topics = getattr(args, "topics", None) or [getattr(args, "topic", None)]
    per_file = (3 + (args.time is not None)) * len(topics)  # the steps of a file's stages
    client = _client(args)
    try:
        if client is None:
            bar = _Bar(per_file * len(args.files), args.quiet)
            task = _FileTask(args, terms, plot_units, bar.step)
        else:  # one step per file, as it comes back
            bar = _Bar(len(args.files), args.quiet)
            task = _FileTask(args, terms, plot_units, None)

        def done(i, outcome):
            value = outcome.value or {}
            error = outcome.error or value.get("error")
            for line in value.get("messages", []):  # a worker's notes, in its file's turn
                print(line, file=sys.stderr)
            if client is not None:
                bar.step(f"{Path(args.files[i]).name}: " + ("done" if error is None
                                                            else "failed"))
            elif error is not None:  # the failed file's stages left: the bar ends full
                bar.step(f"{Path(args.files[i]).name}: failed",
                         steps=max(per_file * (i + 1) - bar.done, 0))
            if error is not None and len(args.files) > 1:  # one file: its error below
                print(f"gyrojax: error: {_named(args.files[i], error)}", file=sys.stderr)

        outcomes = map_files(task, list(zip(args.files, stems)), client=client, on_done=done)
    finally:
        if client is not None:
            _close(client, args)
    outcomes = [o if not (o.value or {}).get("error") else
                o._replace(value=None, error=o.value["error"]) for o in outcomes]
    failed = [(f, o) for f, o in zip(args.files, outcomes) if o.error is not None]
    if len(failed) == len(args.files):
        raise ValueError(_named(*failed[0][:1], failed[0][1].error) if len(failed) == 1 else
                         f"none of the {len(failed)} files could be fitted (above)")
    channels, kalibr_files, config_files = [], {}, {}
    for path, stem, outcome in zip(args.files, stems, outcomes):
        if outcome.error is not None:
            continue
        entries, axes, rates_of = (outcome.value[k] for k in ("entries", "axes", "rates"))
        channels += entries
        for target, image in outcome.value["figures"]:
            atomic_write(target, lambda tmp, b=image: Path(tmp).write_bytes(b))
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
    failures = sum(e["status"].startswith("failed") for e in channels) + len(failed)
    rates = {c["fs"] for c in channels}  # one per file with --time: then per channel only
    write_json(args.json, {"unit": args.units, "fs": rates.pop() if len(rates) == 1 else None,
                           "channels": channels,
                           "kalibr_files": kalibr_files, "config_files": config_files,
                           "failed_files": [{"file": str(f), "error": o.error,
                                             "finished": o.finished} for f, o in failed]})
    if not args.quiet:
        for c in channels:
            kept = "+".join(c["terms"]) or "-"
            print(f"{c['file']} {c['name']}: {kept} ({c['status']})", file=sys.stderr)
        print(f"wrote {args.json}", file=sys.stderr)
    if failed:
        unfinished = [str(f) for f, o in failed if not o.finished]
        print(f"gyrojax: {len(failed)} of {len(args.files)} files failed: no results or "
              "files of theirs were written; the JSON's failed_files lists them"
              + (f"; not finished: {', '.join(unfinished)}" if unfinished else ""),
              file=sys.stderr)
    return 1 if failures else 0


def _named(path, error: str) -> str:
    """An error about a file, naming it where the message does not."""
    return error if str(path) in error else f"{path}: {error}"


class _FileTask:
    """One file's work (`_fit_file`), picklable for a Dask worker: with `say` None it runs
    there, quiet, from this command's folder (relative paths read the same files, where the
    worker sees this file system), its notes and its error returned as values, printed here
    in the file's turn."""

    def __init__(self, args, terms, plot_units, say):
        self.args, self.terms, self.plot_units, self.say = args, terms, plot_units, say
        self.cwd = os.getcwd()

    def __getstate__(self):
        return {**self.__dict__, "say": None}

    def __call__(self, item):
        path, stem = item
        if self.say is not None:
            return _fit_file(path, stem, self.args, self.terms, self.plot_units, self.say)
        from fitting._batch import _message

        from . import _use_compilation_cache

        _use_compilation_cache()  # on the worker: its compiles kept for the next run
        if os.path.isdir(self.cwd) and os.getcwd() != self.cwd:
            os.chdir(self.cwd)
        args = copy.copy(self.args)
        args.quiet, args._notes = True, []
        try:
            out = _fit_file(path, stem, args, self.terms, self.plot_units, lambda _m: None)
        except Exception as e:  # the file's failure, with the notes that came before it
            return {"error": _message(e), "messages": args._notes}
        return {**out, "messages": args._notes}


def _fit_file(path, stem, args, terms, plot_units, say) -> dict:
    """Every stream of one file fitted: its JSON entries, {channel: Kalibr values}, {channel:
    rate}, and its plots as (path, image bytes), written by the caller with the others."""
    topics = getattr(args, "topics", None) or [getattr(args, "topic", None)]
    args = copy.copy(args)  # the stream is picked on a copy: the task may run anywhere
    entries, axes, rates_of, figures = [], {}, {}, []
    for topic in topics:
        args.topic = topic
        got, stream_axes, rate, images = _fit_stream(path, stem, args, terms, say, plot_units,
                                                     several=len(topics) > 1)
        entries += got
        figures += images
        axes.update(stream_axes)
        rates_of.update(dict.fromkeys(stream_axes, rate))
    return {"entries": entries, "axes": axes, "rates": rates_of, "figures": figures}


def _client(args):
    """The Dask client of --workers (a local cluster) or --scheduler, or None. Dask's own
    logs are silenced: what went wrong with a file or the cluster is said once, here."""
    if args.workers is None and args.scheduler is None:
        return None
    import logging

    from fitting._batch import connect, local_client

    logging.getLogger("distributed").setLevel(logging.CRITICAL)

    if args.workers is not None and args.scheduler is not None:
        raise ValueError("--workers starts a local cluster and --scheduler uses a running one; "
                         "give one of them")
    if args.scheduler is not None:
        return connect(args.scheduler)
    if not args.workers >= 1:  # before Dask's start-up
        raise ValueError(f"--workers must be 1 or more processes, got {args.workers}")
    return local_client(args.workers)


def _close(client, args) -> None:
    """The client closed, and the local cluster of --workers; a scheduler already gone
    (its files are reported as not finished) is not an error here."""
    cluster = client.cluster if args.workers is not None else None
    try:
        client.close(timeout=10)
        if cluster is not None:
            cluster.close(timeout=10)
    except Exception:  # noqa: BLE001  (the outcome is reported already)
        pass


def _update_rate(axes: dict, rates_of: dict) -> float:
    """The rate the estimator's IMU topic runs at: the gyro's, where a bag's gyro and
    accelerometer come on topics of their own rates (RealSense; its united topic runs at the
    gyro's rate). The densities and random walks are continuous-time: the rate only sets how
    the estimator discretises them."""
    gyro = [rates_of[a] for a, v in axes.items() if "gyroscope_noise_density" in v]
    return (gyro or list(rates_of.values()))[0]


def _fit_stream(path, stem, args, terms, say, plot_units, several: bool):
    """One stream of a log (the file, or one --topic of a bag): its Allan deviations and fits,
    plots; returns the JSON entries, {channel: Kalibr values}, the rate [Hz] and the plots as
    (path, image bytes). With `several` streams per file the channels are told apart by their
    topic."""
    from fitting import fit_allan
    from fitting._report import fit_note, kalibr_values

    from .._io import json_number
    from .._plot import plot_allan
    from ..units import unit_kind

    topic = args.topic if several else None
    allan, names, clock = _log_allan(path, args.rate, args.columns, "log", 0.683,
                                     args.chunk_size, say, args.quiet, args)
    rate = allan.fs
    units_of = channel_units(args, names)
    where = f"{path}" + (f" topic {topic}" if topic else "")
    if allan.n_samples < _MIN_FIT_SAMPLES:
        raise ValueError(f"{where}: {allan.n_samples} samples are too few to fit a noise "
                         f"model (at least {_MIN_FIT_SAMPLES}; a useful fit takes thousands)")
    for i in _constant_channels(allan):
        raise ValueError(f"{where}: column {names[i]!r} is constant: it has no noise to fit; "
                         "leave it out with --columns")
    say(f"{Path(path).name}: Allan deviation, {len(allan.tau)} taus")
    try:
        fits = fit_allan(allan, terms=terms, select=not args.no_select, throw=False)
    except ValueError as e:  # e.g. a constant channel: an AVAR of zeros
        raise ValueError(f"{where}: {e}") from None
    fits = fits if isinstance(fits, list) else [fits]
    say(f"{Path(path).name}: fitted {len(fits)} channel(s)")
    key = (lambda n: f"{topic} {n}") if topic else (lambda n: n)  # noqa: E731
    entries, axes, notes, models, figures = [], {}, [], [], []
    for name, fit, unit in zip(names, fits, units_of):
        entry = {"name": name, "file": str(path), "fs": rate, "unit": unit,
                 "kind": unit_kind(unit), "n_samples": allan.n_samples}
        if topic:
            entry["topic"] = topic
        if clock is not None:
            entry["clock"] = clock
        if isinstance(fit, str):
            _note(args, f"{where} column {name!r}: fit failed: {fit}", kind=None)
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
            target = Path(args.plot) / f"{stem}_{part}.png"
            figures.append((target, _figure_bytes(fig, target)))
    return entries, axes, rate, figures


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
    fit.add_argument("--workers", type=int, help="fit the files on a local Dask cluster of this "
                     "many processes (pip install 'gyrojax[cluster]'); the same results")
    fit.add_argument("--scheduler", help="fit the files on the running dask.distributed "
                     "cluster at this address (tcp://HOST:8786; its workers need gyrojax)")
    fit.add_argument("--quiet", action="store_true",
                    help="no progress on stderr (notes and errors stay)")
    fit.set_defaults(func=run, accelerometers=True, several_topics=True)
