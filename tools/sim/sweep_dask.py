"""`bsm-hil sweep --executor dask`: the runs on a Dask distributed cluster (docs/sweep.md).

Why Dask distributed: it is a pure-Python wheel pair (dask + distributed, a few MB) whose LocalCluster starts
in about a second on loopback inside a test, and a real cluster is two commands (dask-scheduler,
dask-worker) on any host with bsm-hil installed; Ray's wheel is some 70 MB per platform and starts a
GCS server and a raylet per node. The measured comparison is in docs/sweep.md.

Without --address a LocalCluster of `workers` single-threaded worker processes is started on 127.0.0.1 with
a random port and no dashboard, and closed at the end. With --address the client connects to that
scheduler. What is submitted is tools.sim.sweep.run_job with one job of plain data (the scenario's YAML text,
the seed, the factors, the version): never a path or the checkout, so every worker needs bsm-hil, the
same version (run_job refuses another in one line).

A worker that dies under a run: the scheduler hands the run to another worker, and counts it on the task
(TaskState.suspicious); after allowed-failures more deaths it gives the run up as KilledWorker. The
LocalCluster's scheduler is started with allowed-failures = MAX_ATTEMPTS - 1; a real scheduler keeps its
own setting (Dask's default 3: up to 4 attempts). Each finished row's attempts are 1 + that count, read from
the scheduler before the result is released. The scheduler counts every run the dead worker held, the one
it was running and any waiting there behind it (up to WINDOW_PER_WORKER per thread are in flight): each of
them is handed out again, and so counts one attempt more.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterable, Iterator
from typing import Any
from urllib.parse import urlsplit

from hil_contracts.scenario import ConfigError
from tools.sim.sweep_exec import MAX_ATTEMPTS, WINDOW_PER_WORKER, Outcome, RunFn

SCHEMES = ("tcp", "tls")
CONNECT_TIMEOUT_S = 20


def check_address(address: str) -> None:
    """--address tcp://HOST:PORT (or tls://), refused in one line before anything starts."""
    try:
        parts = urlsplit(address if "://" in address else f"tcp://{address}")
        port = parts.port
    except ValueError:  # 'tcp://[::1': urlsplit's "Invalid IPv6 URL"; a port out of range
        raise ConfigError(f"--address: {address!r}: expected tcp://HOST:PORT (a dask-scheduler's address, "
                          "e.g. tcp://10.0.0.5:8786 or tcp://[::1]:8786)") from None
    if parts.scheme not in SCHEMES or not parts.hostname or port is None or parts.path not in ("", "/"):
        raise ConfigError(f"--address: {address!r}: expected tcp://HOST:PORT (a dask-scheduler's address, "
                          "e.g. tcp://10.0.0.5:8786)")


PROBE_TIMEOUT_S = 10.0


def probe_scheduler(address: str, timeout_s: float | None = None) -> None:
    """Ask the scheduler at `address` who it is, the whole exchange bounded by `timeout_s`: a Client alone waits
    without end for the handshake of a server that accepts and stays silent (distributed.comm.connect bounds
    only the TCP connect), and a server that answers garbage gives a traceback from deep in its close. One-line
    ConfigError for either, before a Client exists."""
    import asyncio
    import socket

    from distributed.comm import connect

    timeout_s = PROBE_TIMEOUT_S if timeout_s is None else timeout_s
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:  # a closed port is refused at once, not retried for timeout_s
        socket.create_connection((parts.hostname, parts.port), timeout=timeout_s).close()
    except OSError as e:
        raise ConfigError(f"--address {address}: cannot reach the scheduler ({e.strerror or e})") from None

    async def ask() -> Any:
        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    try:
        who = asyncio.run(asyncio.wait_for(ask(), timeout_s))
    except TimeoutError:
        raise ConfigError(f"--address {address}: no Dask scheduler answered within {timeout_s:g} s") from None
    except Exception as e:  # noqa: BLE001 - whatever a non-scheduler's bytes make the comm layer raise
        raise ConfigError(f"--address {address}: not a Dask scheduler ({type(e).__name__}: "
                          f"{' '.join(str(e).split())[:120]})") from None
    if not isinstance(who, dict) or who.get("type") != "Scheduler":
        raise ConfigError(f"--address {address}: not a Dask scheduler (it answered {str(who)[:80]!r})")


def _suspicious_reader():  # noqa: ANN202 - a function the scheduler runs
    # defined in a closure so that cloudpickle sends it by value: the scheduler needs no bsm-hil installed
    def suspicious(dask_scheduler: Any, keys: list[str]) -> dict[str, int]:
        tasks = dask_scheduler.tasks
        return {k: (tasks[k].suspicious if k in tasks else 0) for k in keys}

    return suspicious


# a worker preload (Dask runs a text with spaces as a script in each worker process): Ctrl-C in a terminal
# reaches the whole process group, and the client, not each worker with a traceback, handles it
IGNORE_SIGINT = "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)  # the client handles Ctrl-C\n"


def _local_cluster(workers: int) -> Any:
    import dask
    from distributed import LocalCluster

    # no statistical profiler in the workers (a stack sample every 10 ms: ~2 % of a run's CPU, measured); the
    # nannies hand the config they were made under to their worker processes
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            scheduler_port=0, dashboard_address=None, worker_dashboard_address=None,
                            silence_logs=logging.CRITICAL, preload=[IGNORE_SIGINT],
                            # the scheduler's HTTP server (health, metrics; no dashboard) on a free loopback port
                            scheduler_kwargs={"allowed_failures": MAX_ATTEMPTS - 1,
                                              "dashboard_address": "127.0.0.1:0"})


def dask_runs(jobs: Iterable[dict[str, Any]], workers: int, address: str | None, fn: RunFn
              ) -> Iterator[Outcome]:
    """The runs on a Dask cluster: a LocalCluster of `workers` processes, or the scheduler at `address`."""
    from distributed import Client, as_completed
    from distributed.scheduler import KilledWorker

    cluster = _local_cluster(workers) if address is None else None
    client = None
    futures: dict[str, tuple[Any, dict[str, Any]]] = {}
    try:
        try:
            client = Client(cluster if cluster is not None else address, timeout=CONNECT_TIMEOUT_S,
                            set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise ConfigError(f"--address {address}: cannot reach the scheduler ({type(e).__name__}: "
                              f"{' '.join(str(e).split())[:120]})") from None
        window = max(4, WINDOW_PER_WORKER * max(1, sum(client.nthreads().values())))
        token, source, reader = uuid.uuid4().hex[:12], iter(jobs), _suspicious_reader()
        ac = as_completed(loop=client.loop)

        def submit() -> bool:
            job = next(source, None)
            if job is None:
                return False
            key = f"bsm-hil-run-{token}-{job['run']}"
            futures[key] = (client.submit(fn, job, key=key, pure=False), job)
            ac.add(futures[key][0])
            return True

        while len(futures) < window and submit():
            pass
        for batch in ac.batches():
            counts = client.run_on_scheduler(reader, keys=[f.key for f in batch])
            for f in batch:
                _, job = futures.pop(f.key)
                attempts = 1 + counts.get(f.key, 0)
                if f.status == "error" and isinstance(f.exception(), KilledWorker):
                    yield job["run"], None, attempts, f"the Dask worker died on each of {attempts} attempts"
                elif f.status == "cancelled":
                    yield job["run"], None, attempts, "cancelled by the cluster"
                else:
                    yield job["run"], f.result(), attempts, None
                f.release()
                submit()
    finally:
        if client is not None:
            client.cancel([f for f, _ in futures.values()])
            client.close()
        if cluster is not None:
            cluster.close()
