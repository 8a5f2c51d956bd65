"""The `gyrojax` command line: `gyrojax demo` and `gyrojax allan`."""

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


def _save_figure(fig, path):
    from ._io import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, format="png"))


def _demo(args) -> int:
    import jax

    from . import _paper, units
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
    ds = units.to_datasheet(params, "deg/s")
    print("\nSimulated noise (Table 3 units) and the measured Allan deviation:")
    print(f"{'axis':<6}{'N [deg/sqrt(h)]':>17}{'K [deg/h/sqrt(h)]':>19}{'B [deg/h]':>11}"
          f"{'ADEV(1 s) [deg/h]':>19}{'min ADEV [deg/h]':>18}")
    adev_h = np.asarray(allan.adev) * 3600.0
    i1 = int(np.argmin(np.abs(np.asarray(allan.tau) - 1.0)))
    for i, a in enumerate(names):
        print(f"{a:<6}{float(ds.N[i]):>17.4f}{float(ds.K[i]):>19.4f}{float(ds.B[i]):>11.4f}"
              f"{adev_h[i1, i]:>19.4f}{adev_h[:, i].min():>18.4f}")
    say(f"wrote {out / 'allan.png'} and {out / 'allan.json'}")
    return 0


def _params_json(params, unit, names):
    from ._noise import FIELDS, PARAM_UNITS

    p = params.broadcast()
    return {
        name: {f: {"value": float(np.ravel(getattr(p, f))[i]),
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
