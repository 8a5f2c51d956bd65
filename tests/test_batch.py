"""Scale out: many logs fitted as tasks (here or on Dask workers, `fitting._batch`) and the
Monte-Carlo as several JAX processes (`fitting._processes`)."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting._batch import Outcome, connect, local_client, map_files
from fitting._processes import initialize_processes, launch_local

FS = 100.0


def _square(x):
    if x == 3:
        raise ValueError("three is refused")
    return x * x


def _exit_on_two(x):
    if x == 2:
        os._exit(3)  # the worker process dies mid-task, as one killed for memory
    return x + 10


@pytest.fixture(scope="module")
def client():
    # Dask's default allowed-failures (3): a task whose worker dies is tried on 3 more
    # workers, each death a worker's restart
    c = local_client(2)
    yield c
    c.close()
    c.cluster.close()


def test_map_files_here_isolates_a_failure_and_keeps_the_order():
    seen = []
    out = map_files(_square, [1, 2, 3, 4], on_done=lambda i, o: seen.append(i))
    assert [o.value for o in out] == [1, 4, None, 16]
    assert out[2] == Outcome(None, "three is refused", True)
    assert seen == [0, 1, 2, 3]


def test_map_files_on_dask_workers_isolates_a_failure_and_a_dead_worker(client):
    """Results in input order whatever the order they end in; a raising task fails alone;
    a task whose worker dies (every retry: Dask's allowed-failures) is named as such and the
    others finish."""
    seen = []
    out = map_files(_square, list(range(6)), client=client,
                    on_done=lambda i, o: seen.append(i))
    assert [o.value for o in out] == [0, 1, 4, None, 16, 25]
    assert out[3].error == "three is refused" and sorted(seen) == list(range(6))
    out = map_files(_exit_on_two, [0, 1, 2, 3], client=client)
    assert [o.value for o in out] == [10, 11, None, 13], [o.error for o in out]
    assert "its worker died while fitting it" in out[2].error and out[2].finished


def test_nothing_of_dask_is_imported_unless_asked_for():
    code = ("import sys, gyrojax, fitting, gyrojax.cli\n"
            "assert not {'dask', 'distributed'} & set(sys.modules), 'imported'\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]


def test_an_unreachable_scheduler_is_named():
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler at "
                                         "tcp://127.0.0.1:9"):
        connect("tcp://127.0.0.1:9", timeout_seconds=1.0)


def _logs(tmp_path, n_files=3, n=20_000):
    paths = []
    for i in range(n_files):
        z = gj.simulate(jax.random.key(i), gj.NoiseParams(N=[0.01, 0.02], K=[1e-3, 2e-3]), FS,
                        n)
        paths.append(tmp_path / f"imu{i}.npy")
        np.save(paths[-1], np.asarray(z))
    return paths


@pytest.mark.slow
def test_fit_files_here_equals_fit_allan_and_a_bad_file_fails_alone(tmp_path):
    good = _logs(tmp_path, 2)
    bad = tmp_path / "bad.csv"
    bad.write_text("gx\n1\nnan\n")
    done = []
    out = fitting.fit_files([good[0], bad, good[1]], FS, terms=("N", "K"),
                            progress=lambda k, n, p: done.append((k, n, p)))
    assert [r.path for r in out] == [str(good[0]), str(bad), str(good[1])]
    assert [r.ok for r in out] == [True, False, True]
    assert "non-finite" in out[1].error and out[1].fits is None
    assert [d[:2] for d in done] == [(1, 3), (2, 3), (3, 3)]
    ref = fitting.fit_allan(gj.allan_variance(np.load(good[1]), FS), terms=("N", "K"))
    for a, b in zip(out[2].fits, ref):
        assert a.terms == b.terms and float(a.params.N) == float(b.params.N)
    assert out[2].names == ["col0", "col1"] and out[2].n_samples == 20_000


@pytest.mark.slow
def test_fit_files_on_two_workers_equals_the_serial_run_bit_for_bit(tmp_path):
    """The same code on the same data in each worker's own JAX runtime: every fitted value,
    interval and Allan deviation equal, bit for bit, to the serial run's; the .npy read out
    of core on the workers (`chunk_size`) as here."""
    paths = _logs(tmp_path, 3, n=150_000)
    here = fitting.fit_files(paths, FS, chunk_size=65536)
    there = fitting.fit_files(paths, FS, chunk_size=65536, workers=2)
    for a, b in zip(here, there):
        assert a.path == b.path and a.ok and b.ok
        np.testing.assert_array_equal(np.asarray(a.allan.avar), np.asarray(b.allan.avar))
        for fa, fb in zip(a.fits, b.fits):
            assert fa.terms == fb.terms and fa.status == fb.status
            for f in ("N", "K", "B", "G", "Tc"):
                for which in ("params", "ci_low", "ci_high"):
                    x, y = (np.asarray(getattr(getattr(g, which), f)) for g in (fa, fb))
                    np.testing.assert_array_equal(x, y, err_msg=f"{which}.{f}")


def test_fit_files_bad_arguments():
    with pytest.raises(ValueError, match="`paths` is empty"):
        fitting.fit_files([], FS)
    with pytest.raises(ValueError, match="not both"):
        fitting.fit_files(["a.npy"], FS, client=object(), workers=2)
    with pytest.raises(ValueError, match="`chunk_size` must be a positive multiple"):
        fitting.fit_files(["a.npy"], FS, chunk_size=8192)
    with pytest.raises(ValueError, match="`workers` must be a positive"):
        local_client(0)


def test_launch_local_stops_the_others_when_one_fails():
    """Process 1 exits with 3; process 0, which would wait for it at the next gather, is
    stopped, and the failure is the one reported."""
    code = ("import sys, time\n"
            "if sys.argv[-1] == '1':\n"
            "    print('process one failed', file=sys.stderr); sys.exit(3)\n"
            "time.sleep(60)\n")
    out = launch_local(["-c", code], 2)
    (rc0, _, stopped0), (rc1, tail1, stopped1) = out
    assert stopped0 and rc0 != 0
    assert rc1 == 3 and not stopped1 and "process one failed" in tail1


def test_an_unreachable_coordinator_is_named():
    with pytest.raises(RuntimeError, match="coordinator at 127.0.0.1:9 cannot be reached"):
        initialize_processes("127.0.0.1:9", 2, 1, timeout_seconds=1)
    for bad, match in ((("localhost", 2, 0), "HOST:PORT"), (("127.0.0.1:9", 0, 0),
                                                            "num_processes"),
                       (("127.0.0.1:9", 2, 2), "process_id")):
        with pytest.raises(ValueError, match=match):
            initialize_processes(*bad)


def _cli(*args, cwd=None):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "gyrojax", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=cwd, timeout=600)


@pytest.mark.slow
def test_montecarlo_as_two_processes_writes_the_same_json(tmp_path):
    """`gyrojax montecarlo --processes 2` (two JAX processes, CPU collectives, one block of
    runs each per call) writes the single process's montecarlo.json byte for byte."""
    common = ["montecarlo", "--sizes", "1,2", "--runs", "5", "--static", "40", "--rate-table",
              "4", "--chunk", "2", "--seed", "3", "--quiet"]
    one = _cli(*common, "--out", tmp_path / "one")
    two = _cli(*common, "--out", tmp_path / "two", "--processes", "2")
    assert one.returncode == 0, one.stderr[-2000:]
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = ((tmp_path / d / "montecarlo.json").read_bytes() for d in ("one", "two"))
    assert a == b
    assert len(json.loads(a)["scenarios"][0]["sizes"]) == 2


def test_montecarlo_process_options_are_checked(tmp_path, capsys):
    from gyrojax.cli import main

    for extra, message in ((["--coordinator", "127.0.0.1:9"], "go together"),
                           (["--processes", "0"], "--processes must be 1 or more"),
                           (["--chunk", "0"], "--chunk must be 1 or more")):
        capsys.readouterr()
        assert main(["montecarlo", "--runs", "2", "--out", str(tmp_path / "o"), *extra]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _fit_cli(paths, out, *extra):
    return _cli("fit", *paths, "--rate", FS, "--terms", "N,K", "--json", out / "fit.json",
                "--kalibr", out / "kalibr", "--plot", out / "plots", *extra)


def _tree(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_fit_cli_batch_with_a_bad_file_keeps_the_others(tmp_path):
    """A file that fails mid-batch is reported with its error; the others' JSON entries,
    Kalibr files and plots are written, the bad one has none, and the exit status is 1."""
    good = _logs(tmp_path, 2)
    bad = tmp_path / "bad.csv"
    bad.write_text("gx\n1\nnan\n")
    res = _fit_cli([good[0], bad, good[1]], tmp_path / "out")
    assert res.returncode == 1, res.stderr[-2000:]
    assert "bad.csv: non-finite value nan" in res.stderr and "Traceback" not in res.stderr
    assert "1 of 3 files failed" in res.stderr
    doc = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert sorted({c["file"] for c in doc["channels"]}) == sorted(map(str, good))
    assert [f["file"] for f in doc["failed_files"]] == [str(bad)]
    assert sorted(p.name for p in (tmp_path / "out" / "kalibr").iterdir()) == [
        "imu0.imu.yaml", "imu1.imu.yaml"]
    assert not any("bad" in p.name for p in (tmp_path / "out" / "plots").iterdir())
    res = _fit_cli([bad], tmp_path / "none")  # nothing finished: an error, no output
    assert res.returncode == 2 and "non-finite" in res.stderr
    assert not (tmp_path / "none").exists()


@pytest.mark.slow
def test_fit_cli_on_two_workers_writes_what_the_serial_run_writes(tmp_path):
    """`gyrojax fit --workers 2`: the same JSON, Kalibr files and plots, byte for byte, as
    the serial run, the bad file reported the same way."""
    paths = [*_logs(tmp_path, 3), tmp_path / "bad.csv"]
    paths[-1].write_text("gx\n1\nnan\n")
    serial = _fit_cli(paths, tmp_path / "serial")
    dask = _fit_cli(paths, tmp_path / "dask", "--workers", "2")
    assert serial.returncode == dask.returncode == 1, dask.stderr[-2000:]
    a, b = _tree(tmp_path / "serial"), _tree(tmp_path / "dask")
    assert sorted(a) == sorted(b) and len(a) == 1 + 3 + 6
    for name in a:
        if name.name == "fit.json":
            a[name], b[name] = (x.replace(str(tmp_path / d).encode(), b"")
                                for x, d in ((a[name], "serial"), (b[name], "dask")))
        assert a[name] == b[name], name
    assert "bad.csv: non-finite value nan" in dask.stderr
    for res in (serial, dask):  # a note for the whole command once, not once per file
        assert res.stderr.count("reading the rates as deg/s, the default") == 1, res.stderr
    res = _fit_cli(paths[:1], tmp_path / "x", "--scheduler", "tcp://127.0.0.1:9")
    assert res.returncode == 2 and "cannot reach the Dask scheduler" in res.stderr
    assert not (tmp_path / "x").exists()


def _sleep_long_on_four(x):
    import time

    time.sleep(60 if x == 4 else 0.2)
    return x


@pytest.mark.slow
def test_a_scheduler_that_goes_away_keeps_the_finished_and_lists_the_rest(tmp_path):
    """A running scheduler (its own process, as on a cluster) killed once four tasks are
    done: their results are kept, the fifth comes back not finished, at once."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the worker unpickles this module's task function: it needs the tests on its path
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(__file__), *filter(None, [os.environ.get("PYTHONPATH")])])}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                                  "--port", str(port), "--no-dashboard"], **quiet)
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker",
                               f"tcp://127.0.0.1:{port}", "--nthreads", "2",
                               "--no-dashboard"], **quiet)
    try:
        client = connect(f"tcp://127.0.0.1:{port}", timeout_seconds=30.0)
        client.wait_for_workers(1, timeout=60)

        ended = []

        def kill_after_four(i, outcome):
            ended.append(i)
            if len(ended) == 4:
                scheduler.kill()

        start = time.perf_counter()
        out = map_files(_sleep_long_on_four, [0, 1, 2, 3, 4], client=client,
                        on_done=kill_after_four)
        assert time.perf_counter() - start < 30  # not the fifth task's 60 s
        assert [o.value for o in out[:4]] == [0, 1, 2, 3]
        assert not out[4].finished and "not finished" in out[4].error
        client.close(timeout=5)
    finally:
        for p in (scheduler, worker):
            p.kill()
            p.wait()
