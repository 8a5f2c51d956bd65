"""The `gyrojax` command line: `gyrojax demo`, `allan`, `fit`, `fuse`, `tune` and `montecarlo`.

One module per command (`demo.py`, `allan.py`, ...), each with `add_parser(sub)` (its options)
and `run(args)` (its work, returning the exit status). The plumbing they share:

- `_logs.py`: reading a log (CSV or .npy, through `gyrojax._io`) into rates on a sample clock,
  in memory or out of core; `_columns.py`: which column is a channel, the time or the truth,
  and the units their headers give;
- `_filter_inputs.py`: a `gyrojax fit` JSON as the array filter's noise, checked against the log,
  and the rest period at a log's start;
- `_options.py`: argument types and the options several commands share;
- `_output.py`: output paths checked before any work, plots and per-channel file names;
- `_progress.py`: progress, bars and notes on stderr.

`main` parses, checks the outputs, and runs the command with all of its files written together
or none (`gyrojax._io.outputs_together`); bad input ends in one `gyrojax: error:` line and
exit status 2, never a traceback."""

import argparse
import os
import sys
import warnings

from . import allan, demo, fit, fuse, montecarlo, tune
from ._output import _check_outputs


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyrojax", description="Noise characterisation and fusion of MEMS gyroscopes.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo.add_parser(sub)
    allan.add_parser(sub)
    fit.add_parser(sub)
    fuse.add_parser(sub)
    tune.add_parser(sub)
    montecarlo.add_parser(sub)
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


def _format_time_column(args) -> None:
    """--time from the format: a bag's, ULog's or EuRoC CSV's timestamps are always read (the
    rate checked against them where --rate is given too), where every file has the same
    timestamp column. An unreadable file is left to the command, which says why."""
    from .._io import time_column

    paths = getattr(args, "files", None) or [getattr(args, "file", None)]
    try:
        found = {time_column(p, getattr(args, "topic", None)) for p in paths if p}
    except (ValueError, OSError):
        return
    if len(found) == 1 and None not in found:
        args.time = found.pop()
        args.time_from_format = True
        if args.rate is not None:
            print(f"gyrojax: note: the timestamps of {', '.join(map(str, paths))} are read as "
                  f"the format defines them; --rate {args.rate:g} is checked against them",
                  file=sys.stderr)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    # `gyrojax montecarlo --processes N` runs the same command line again in each process
    args.argv = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    _use_compilation_cache()
    if getattr(args, "topic", None) is not None:
        topics = [t.strip() for t in args.topic.split(",")]
        if len(topics) > 1 and not getattr(args, "several_topics", False):
            print("gyrojax: error: --topic names one topic here (`gyrojax fit` takes several: "
                  "a gyro and an accelerometer topic, --topic A,B)", file=sys.stderr)
            return 2
        if not all(topics) or len(set(topics)) < len(topics):
            print(f"gyrojax: error: --topic {args.topic!r}: topics separated by commas, each "
                  "once", file=sys.stderr)
            return 2
        args.topic, args.topics = topics[0], topics
    if hasattr(args, "time"):
        if args.time is None:
            _format_time_column(args)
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
        # fuse's default fills dropouts with masked samples, which the rate-table scores of
        # --truth cannot take: there they stop with an error naming the other choices
        default = args.gaps_choices[0]
        if default == "fill" and getattr(args, "truth", None) is not None:
            default = "error"
        args.time_unit, args.gaps = args.time_unit or "s", args.gaps or default
    if hasattr(args, "units"):
        args.units_source = "--units" if args.units is not None else None  # or a header
        args.units = args.units or "deg/s"
    for opt in ("units", "plot_units"):  # 'rad/sec', 'dps', 'deg/hr' as RATE_UNITS names them
        if getattr(args, opt, None) is not None:
            from ..units import canonical_rate_unit

            try:
                setattr(args, opt, canonical_rate_unit(getattr(args, opt)))
            except ValueError as e:
                print(f"gyrojax: error: --{opt.replace('_', '-')}: {e}", file=sys.stderr)
                return 2
    if getattr(args, "rate", 1.0) is not None and getattr(args, "rate", 1.0) <= 0:
        print(f"gyrojax: error: --rate must be a positive sample rate in Hz, got {args.rate}",
              file=sys.stderr)
        return 2
    from .._io import outputs_together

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
