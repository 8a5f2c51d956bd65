"""Several JAX processes as one program (`jax.distributed`), for the Monte-Carlo over more than
one machine, and a local launcher of N such processes.

`initialize_processes` joins this process to the others: the coordinator (process 0's host and
a free port) hands out the global device list, and CPU collectives (gloo) carry the gathers
between processes. It must run before any JAX computation. After it, `jax.devices()` holds
every process's devices and `monte_carlo` shards its blocks of runs over all of them (see
`fitting._montecarlo`). On a cluster, run the same program on each machine with its own
`process_id`; `launch_local` does that with N processes on this machine, which is how the
multi-process path is tested here.
"""

import os
import socket
import subprocess
import sys
import tempfile
import time


def _check_address(address: str, name: str = "coordinator") -> tuple[str, int]:
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"`{name}` must be HOST:PORT (for example 10.0.0.1:12355), got "
                         f"{address!r}")
    return host, int(port)


def initialize_processes(coordinator: str, num_processes: int, process_id: int,
                         timeout_seconds: int = 120) -> None:
    """Join the `num_processes` JAX processes of one program; `process_id` 0 hosts the
    coordinator at `coordinator` (HOST:PORT, reachable from every process). Waits up to
    `timeout_seconds` for all of them, then raises a `RuntimeError` naming the address."""
    import jax

    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"`num_processes` must be a positive integer, got {num_processes!r}")
    if (isinstance(process_id, bool) or not isinstance(process_id, int)
            or not 0 <= process_id < num_processes):
        raise ValueError(f"`process_id` must be an integer in 0..{num_processes - 1}, got "
                         f"{process_id!r}")
    host, port = _check_address(coordinator)
    # the runtime aborts the process (a C++ fatal error, no exception) on a coordinator it
    # cannot reach or a port it cannot bind: both are checked here first, with a clear error
    if process_id == 0:
        _check_bindable(port, coordinator)
    else:
        _wait_reachable(host, port, coordinator, process_id, num_processes, timeout_seconds)
    if jax.config.jax_platforms in (None, "", "cpu"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator,
                                   num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=int(timeout_seconds))
    except Exception as e:  # the runtime's errors are long C++ status texts
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RuntimeError(f"process {process_id} of {num_processes}: jax.distributed could "
                           f"not start with the coordinator at {coordinator} "
                           f"({first[:300]})") from None


def _check_bindable(port: int, coordinator: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as the runtime binds: a port left in TIME_WAIT by an earlier run is free to it
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError as e:
            raise RuntimeError(f"process 0 cannot host the coordinator at {coordinator}: port "
                               f"{port} is not free on this machine ({e.strerror or e})") from None


def _wait_reachable(host, port, coordinator, process_id, num_processes, timeout_seconds):
    deadline = time.monotonic() + timeout_seconds
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0):
                return
        except OSError as e:
            if time.monotonic() > deadline:
                raise RuntimeError(f"process {process_id} of {num_processes}: the coordinator "
                                   f"at {coordinator} cannot be reached ({e.strerror or e}) "
                                   f"after {timeout_seconds:g} s; is process 0 running "
                                   "there?") from None
            time.sleep(0.5)


def free_port() -> int:
    """A TCP port free on this machine now (the coordinator's, for local processes)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_local(command: list[str], n: int,
                 poll_seconds: float = 0.2) -> list[tuple[int, str, bool]]:
    """Run `command` (argv, without the interpreter) as `n` local processes of one program,
    each given `--coordinator 127.0.0.1:PORT --num-processes n --process-id i`. Process 0's
    output is this one's; the others' is kept and returned for those that fail. When one
    fails, the rest are stopped (they would wait for it at the next gather). Returns
    (exit status, the last of its stderr, whether it was stopped here) per process."""
    address = f"127.0.0.1:{free_port()}"
    procs, logs = [], []
    for i in range(n):
        extra = ["--coordinator", address, "--num-processes", str(n), "--process-id", str(i)]
        log = None if i == 0 else tempfile.TemporaryFile(mode="w+")
        logs.append(log)
        procs.append(subprocess.Popen([sys.executable, *command, *extra],
                                      stdout=log, stderr=log if log else None,
                                      env=dict(os.environ)))
    try:
        while any(p.poll() is None for p in procs):
            if any(p.poll() not in (None, 0) for p in procs):
                break
            time.sleep(poll_seconds)
    finally:
        stopped = [p.poll() is None for p in procs]
        for p, stop in zip(procs, stopped):
            if stop:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    out = []
    for p, log, stop in zip(procs, logs, stopped):
        text = ""
        if log is not None:
            log.seek(0)
            text = log.read()[-2000:]
            log.close()
        out.append((p.returncode, text, stop))
    return out
