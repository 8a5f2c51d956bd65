"""Scale out: many long logs fitted serially and on a local Dask cluster (`fitting.fit_files`),
and the Monte-Carlo as one process and as several JAX processes (`gyrojax montecarlo
--processes`).

Files. 
8 static logs of 10^7 samples (3 gyro axes at 1 kHz, 2.8 h each: white noise, a Gauss-Markov
bias and a rate random walk, written as .npy) are fitted with the default candidates, first
one after the other in this process, then as one task per file on `--workers` local Dask
worker processes (`fit_files(..., workers=N)`), both from cold: neither run finds a compiled
program from the other (the persistent compilation cache is off). Checks that the two give
the same fits bit for bit, and prints each file's time, the speed-up, and the peak memory of
each worker.

What a cluster of k machines would give: each file costs c seconds of work (I/O, Allan
variance, fit) once a worker has compiled, and each worker pays the compiles once (C
seconds, its first file's extra time). With n files over k workers the wall time is about
C + ceil(n / k) c plus the start of the workers; the serial run takes C + n c. The per-file
times measured here give c and C; I/O is timed on its own (reading one file from the page
cache, and from disk where the cache is dropped by the OS, not here).

Monte-Carlo. `gyrojax montecarlo` (sizes 1-16, `--runs`, the default 600 s static and 30 s
rate-table logs at 100 Hz, `--chunk 8`) timed as one process and with `--processes`, each a
fresh command from cold; the two montecarlo.json files must be equal byte for byte.

Usage: python benchmarks/bench_scale_out.py [--part files|montecarlo|both] [--files 8]
           [--samples 1e7] [--workers 2] [--runs 32] [--processes 2] [--dir DIR] [--record]
"""

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("GYROJAX_CACHE_DIR", "off")


def write_logs(folder: Path, n_files: int, n: int, fs: float) -> list[Path]:
    import jax

    import gyrojax as gj

    params = gj.NoiseParams(N=[0.01, 0.012, 0.009], K=[2e-4, 3e-4, 1.5e-4],
                            G=[2e-3, 1.5e-3, 2.5e-3], Tc=[30.0, 60.0, 20.0])
    paths = []
    for i in range(n_files):
        path = folder / f"imu{i:02d}.npy"
        if not path.exists():
            z = np.asarray(gj.simulate(jax.random.key(1000 + i), params, fs, n))
            np.save(path, z)
        paths.append(path)
    return paths


def _reset_peak():
    """Linux: the process's peak resident memory (VmHWM) reset to its present size."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _peak_mib() -> float:
    with open("/proc/self/status") as f:
        line = next(x for x in f if x.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024.0


def same(a, b) -> bool:
    for fa, fb in zip(a.fits, b.fits):
        if fa.terms != fb.terms:
            return False
        for f in ("N", "K", "B", "G", "Tc", "Q", "R"):
            for which in ("params", "ci_low", "ci_high"):
                x, y = (np.asarray(getattr(getattr(g, which), f)) for g in (fa, fb))
                if not np.array_equal(x, y, equal_nan=True):
                    return False
    return np.array_equal(np.asarray(a.allan.avar), np.asarray(b.allan.avar))


def montecarlo(runs: int, processes: int) -> tuple[str, bool]:
    """The Monte-Carlo as 1 and as `processes` JAX processes: wall times, equal JSON."""
    import subprocess

    env = {**os.environ, "MPLBACKEND": "Agg"}
    common = [sys.executable, "-m", "gyrojax", "montecarlo", "--runs", str(runs), "--chunk",
              "8", "--quiet"]
    times, docs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for p in (1, processes):
            out = Path(tmp) / f"p{p}"
            extra = [] if p == 1 else ["--processes", str(p)]
            t = time.perf_counter()
            res = subprocess.run([*common, "--out", str(out), *extra], env=env,
                                 capture_output=True, text=True)
            times[p] = time.perf_counter() - t
            assert res.returncode == 0, res.stderr[-2000:]
            docs[p] = (out / "montecarlo.json").read_bytes()
            print(f"  {p} process(es): {times[p]:.1f} s", flush=True)
    identical = docs[1] == docs[processes]
    text = "\n".join([
        f"### bench_scale_out.py --part montecarlo: {runs} runs, sizes 1-16, 1 against "
        f"{processes} JAX processes, {datetime.date.today()}, {platform.machine()}, "
        f"{os.cpu_count()} cores",
        "",
        "| | wall time [s] |",
        "|---|---|",
        f"| `gyrojax montecarlo --runs {runs} --chunk 8` | {times[1]:.1f} |",
        f"| the same with `--processes {processes}` | {times[processes]:.1f} |",
        "",
        f"- speed-up {times[1] / times[processes]:.2f}x; montecarlo.json byte for byte the "
        f"same: {identical}",
    ])
    return text, identical


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("files", "montecarlo", "both"), default="both")
    ap.add_argument("--runs", type=int, default=32, help="Monte-Carlo runs")
    ap.add_argument("--processes", type=int, default=2, help="Monte-Carlo processes")
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--samples", type=float, default=1e7)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--dir", help="folder for the logs (kept); default a temporary one")
    ap.add_argument("--record", action="store_true", help="append to benchmarks/RESULTS.md")
    args = ap.parse_args()
    ok = True
    if args.part in ("files", "both"):
        ok = files(args) and ok
    if args.part in ("montecarlo", "both"):
        print(f"Monte-Carlo, {args.runs} runs:", flush=True)
        text, same_json = montecarlo(args.runs, args.processes)
        print(text)
        if args.record:
            from _results import record

            record(text + f"\n\n`python benchmarks/bench_scale_out.py --part montecarlo "
                   f"--runs {args.runs} --processes {args.processes}`")
        ok = same_json and ok
    return 0 if ok else 1


def files(args) -> bool:
    import fitting
    from fitting._batch import local_client

    folder = Path(args.dir or tempfile.mkdtemp(prefix="gyrojax_batch_"))
    folder.mkdir(parents=True, exist_ok=True)
    n = int(args.samples)
    t = time.perf_counter()
    paths = write_logs(folder, args.files, n, args.rate)
    print(f"{len(paths)} logs of {n:,} samples x 3 in {folder} ({time.perf_counter() - t:.0f} s "
          "to write the missing ones)", flush=True)
    t = time.perf_counter()
    np.load(paths[0]).sum()
    io_s = time.perf_counter() - t

    def show(k, total, path):
        print(f"  {k}/{total} {Path(path).name} ({time.perf_counter() - start:.1f} s)",
              flush=True)

    print("serial, in this process:", flush=True)
    _reset_peak()
    start = time.perf_counter()
    serial = fitting.fit_files(paths, args.rate, progress=show)
    t_serial = time.perf_counter() - start
    here_peak = _peak_mib()

    print(f"{args.workers} Dask workers (local processes):", flush=True)
    start = time.perf_counter()
    client = local_client(args.workers)
    t_up = time.perf_counter() - start
    client.run(_reset_peak)  # a worker's peak over its files alone
    dask = fitting.fit_files(paths, args.rate, client=client, progress=show)
    t_dask = time.perf_counter() - start
    peaks = sorted(client.run(_peak_mib).values())
    client.close()
    client.cluster.close()

    assert all(r.ok for r in serial + dask), [r.error for r in serial + dask if not r.ok]
    identical = all(same(a, b) for a, b in zip(serial, dask))
    per_file = np.array([r.seconds for r in serial])
    c = float(np.median(per_file[1:])) if len(per_file) > 1 else float(per_file[0])
    compile_s = float(per_file[0] - c)
    dask_files = np.array([r.seconds for r in dask])
    machine = f"{platform.machine()}, {os.cpu_count()} cores"
    lines = [
        f"### bench_scale_out.py --part files: {len(paths)} logs of {n:,} samples x 3 axes, "
        f"serial against {args.workers} Dask workers, {datetime.date.today()}, {machine}",
        "",
        "| | wall time [s] | per file after the first [s] (median) | first file [s] |",
        "|---|---|---|---|",
        f"| serial (`fit_files(paths, fs)`) | {t_serial:.1f} | {c:.1f} | {per_file[0]:.1f} |",
        f"| {args.workers} workers (`fit_files(paths, fs, workers={args.workers})`) | "
        f"{t_dask:.1f} (cluster start {t_up:.1f}) | "
        f"{float(np.median(np.sort(dask_files)[args.workers:])):.1f} | "
        f"{float(np.max(dask_files)):.1f} |",
        "",
        f"- speed-up: {t_serial / t_dask:.2f}x on {os.cpu_count()} cores; the fits are the "
        f"same bit for bit: {identical}",
        f"- per file c = {c:.1f} s of work once compiled, of which reading the .npy from the "
        f"page cache {io_s:.2f} s; the first file's extra {compile_s:.1f} s are the compiles "
        "(paid once per worker)",
        f"- peak memory: this process {here_peak:.0f} MiB (the serial run); each worker "
        + ", ".join(f"{p:.0f}" for p in peaks) + " MiB",
        f"- k machines, one worker each: about {compile_s:.0f} + ceil({len(paths)} / k) x "
        f"{c:.0f} s (the serial run's {compile_s:.0f} + {len(paths)} x {c:.0f} s)",
    ]
    text = "\n".join(lines)
    print(text)
    if args.record:
        from _results import record

        record(text + f"\n\n`python benchmarks/bench_scale_out.py --part files --files "
               f"{len(paths)} --samples {args.samples:g} --workers {args.workers}`")
    return identical


if __name__ == "__main__":
    sys.exit(main())
