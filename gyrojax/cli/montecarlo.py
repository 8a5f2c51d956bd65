"""`gyrojax montecarlo`: Monte-Carlo of the array filter over array sizes and correlations
between gyros, against the ideal 1/sqrt(N) gain."""

import sys
from pathlib import Path

from ._filter_inputs import _params_from_fit_json
from ._options import _number, _number_list, _positive
from ._output import _save_figure
from ._progress import _Progress


def run(args) -> int:
    _check_processes(args)
    if args.processes is not None and args.process_id is None:
        _scenario(args)  # bad input refused here, before N processes start
        return _launch(args)
    lead = _join(args)  # before any JAX computation
    import fitting  # the command line may use both sides

    from .._io import atomic_write, write_json

    say = _Progress(args.quiet or not lead)
    sizes, rhos, params, source = _scenario(args)
    say(f"gyro: {source}; sizes {sizes}, {args.runs} runs, rho {rhos}, fs {args.rate:g} Hz")
    results = []
    for rho in rhos:
        results.append(fitting.monte_carlo(
            params, args.rate, args.q_omega, sizes=sizes, runs=args.runs, rho=rho,
            static_seconds=args.static, rate_seconds=args.rate_table, tune_seconds=args.tune,
            seed=args.seed, unit=args.units, markov_states=not args.no_markov_states,
            chunk=args.chunk, progress=lambda m, r=rho: say(f"rho {r:g}: {m}")))
        say(f"rho {rho:g}: {results[-1].seconds:.1f} s over {results[-1].n_devices} "
            f"device(s)")
    if not lead:
        return 0  # process 0 writes the outputs
    out = Path(args.out)
    doc = {"gyro": {"source": source, "N": {"value": float(params.N),
                                            "unit": f"{args.units}/sqrt(Hz)"},
                    "K": {"value": float(params.K), "unit": f"{args.units}/s/sqrt(Hz)"},
                    **({"G": {"value": float(params.G), "unit": args.units},
                        "Tc": {"value": float(params.Tc), "unit": "s"}}
                       if float(params.G) > 0 else {})},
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


def _scenario(args):
    """The checked settings: sizes, correlations, the gyro's NoiseParams and where it came
    from."""
    from fitting._montecarlo import REST_SECONDS, check_correlation, check_settings

    from .. import _paper
    from .._noise import NoiseParams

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
        # a kept Gauss-Markov term is simulated, and a state of the filters unless
        # --no-markov-states
        params = NoiseParams(N=float(every.N[args.channel]), K=float(every.K[args.channel]),
                             G=float(every.G[args.channel]), Tc=float(every.Tc[args.channel]))
        source = f"{args.params}, channel {args.channel}"
    else:
        if args.units != "deg/s":
            raise ValueError("the default gyro (AM-GYRO V02, Table 3) is given in deg/s; pass "
                             "--params for another unit")
        x = _paper.am_gyro_v02("deg/s")
        params = NoiseParams(N=float(x.N[0]), K=float(x.K[0]), B=float(x.B[0]))
        source = "AM-GYRO V02 X axis (Cho & Kwag 2021, Table 3)"
    for rho in rhos:  # the library's own checks, before any process starts
        check_settings(params, args.rate, sizes, args.runs, rho, args.static, args.rate_table,
                       REST_SECONDS, args.tune)
    return sizes, rhos, params, source


def _check_processes(args) -> None:
    together = [o for o, v in (("--coordinator", args.coordinator),
                               ("--num-processes", args.num_processes),
                               ("--process-id", args.process_id)) if v is not None]
    if together and len(together) < 3:
        raise ValueError("--coordinator, --num-processes and --process-id go together (one "
                         f"process of a program run on several); got only {', '.join(together)}")
    if args.processes is not None and not args.processes >= 1:
        raise ValueError(f"--processes must be 1 or more local processes, got {args.processes}")
    if args.processes is not None and together and args.num_processes != args.processes:
        raise ValueError("--processes launches its own processes; leave out --num-processes")
    if args.chunk is not None and args.chunk < 1:
        raise ValueError(f"--chunk must be 1 or more runs per device, got {args.chunk}")


def _join(args) -> bool:
    """Join the program's other processes where this is one of several; True for the one
    that writes the outputs (process 0, or the only one)."""
    if args.coordinator is None:
        return True
    from fitting._processes import initialize_processes

    try:
        initialize_processes(args.coordinator, args.num_processes, args.process_id)
    except RuntimeError as e:
        raise ValueError(str(e)) from None
    return args.process_id == 0


def _launch(args) -> int:
    """--processes N: this command as N local processes of one program (`launch_local`);
    process 0 shows progress and writes the outputs."""
    from fitting._processes import launch_local

    outcome = launch_local(["-m", "gyrojax", *args.argv], args.processes)
    failed = [(i, rc, tail) for i, (rc, tail, stopped) in enumerate(outcome)
              if rc != 0 and not stopped]
    if not failed:
        return 0
    for i, rc, tail in failed:
        if i == 0:
            continue  # its own error is on stderr already
        how = f"was killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
        last = " | ".join(line for line in tail.strip().splitlines()[-3:])
        print(f"gyrojax: error: process {i} of {args.processes} {how}" + (f": {last}" if last
              else ""), file=sys.stderr)
    if outcome[0][0] != 0:  # process 0 writes the outputs, all or none
        print(f"gyrojax: the {args.processes} processes stopped; no output was written",
              file=sys.stderr)
    return max(rc if rc > 0 else 1 for _, rc, _ in failed)


def add_parser(sub) -> None:
    """The `gyrojax montecarlo` subcommand and its options."""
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
    mc.add_argument("--no-markov-states", action="store_true",
                    help="a Gauss-Markov term of --params is simulated but left out of the "
                    "filters (default: a state of every gyro)")
    mc.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    mc.add_argument("--chunk", type=int, help="runs per device per compiled call (default 8, "
                    "fewer for long logs); the same --chunk gives the same result on any "
                    "number of devices or processes")
    mc.add_argument("--processes", type=int, help="run as this many local JAX processes "
                    "(jax.distributed, CPU collectives), each with its share of the runs")
    mc.add_argument("--coordinator", help="HOST:PORT of process 0, for one process of a run on "
                    "several machines (with --num-processes and --process-id)")
    mc.add_argument("--num-processes", type=int, help="processes of the run (with "
                    "--coordinator)")
    mc.add_argument("--process-id", type=int, help="this process's number, 0 to "
                    "--num-processes - 1 (0 writes the outputs)")
    mc.add_argument("--out", required=True, help="output folder")
    mc.add_argument("--quiet", action="store_true", help="no progress on stderr (notes stay)")
    mc.set_defaults(func=run)
