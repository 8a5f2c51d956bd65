"""`gyrojax allan`: the overlapping Allan deviation of a rate log, with confidence intervals,
as JSON and a plot."""

from pathlib import Path

import numpy as np

from ._columns import channel_units
from ._logs import _constant_channels, _log_allan
from ._options import _UNITS_HELP, _number, _timing_options
from ._output import _save_figure
from ._progress import _note, _Progress


def run(args) -> int:
    from .._io import allan_to_json, write_json
    from .._plot import plot_allan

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
    units_of = channel_units(args, names)
    doc = allan_to_json(allan, names, units_of)
    if clock is not None:
        doc["clock"] = clock
    write_json(args.json, doc)
    say(f"wrote {args.json}")
    if args.plot:
        fig = plot_allan(allan, unit=units_of, display_unit=units_of, names=names,
                         title=Path(args.file).name)
        _save_figure(fig, args.plot)
        say(f"wrote {args.plot}")
    return 0


def add_parser(sub) -> None:
    """The `gyrojax allan` subcommand and its options."""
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
    allan.set_defaults(func=run, accelerometers=True)
