"""`bsm-hil sweep --executor dask` against a 2-worker Dask LocalCluster started inside the test, on loopback only:
the rows equal the local executor's for the same seeds, and a worker killed under a run has that run retried
and reported (docs/sweep.md). Short runs; nothing is timed."""

from __future__ import annotations

import json

import pytest

from tests.helpers import CONFIG, run_cli
from tools.sim import sweep

pytestmark = pytest.mark.integration
distributed = pytest.importorskip("distributed", reason="the sweep extra (dask[distributed]) is not installed")

CONFIGS = [str(CONFIG / "digital-1k.yaml"), str(CONFIG / "digital-1k-naive.yaml")]


def _rows(out) -> list[dict]:
    return json.loads((out / "sweep.json").read_text())["rows"]


def test_dask_rows_equal_the_local_executors(tmp_path):
    argv = ["sweep", *(x for c in CONFIGS for x in ("--config", c)), "--seeds", "3", "--duration", "0.5",
            "--perturb", "m1=±20%,m2=±20%,payload=0:0.1", "--jobs", "2", "--quiet"]
    rc_l, out_l, err_l = run_cli(*argv, "--out", str(tmp_path / "local"))
    rc_d, out_d, err_d = run_cli(*argv, "--out", str(tmp_path / "dask"), "--executor", "dask")
    assert rc_l == rc_d == 0, (err_l, err_d)
    local, dask = _rows(tmp_path / "local"), _rows(tmp_path / "dask")
    assert len(local) == 6 and local == dask  # every field of every row, attempts included (1 each)
    assert out_d.splitlines()[:-1] == out_l.splitlines()[:-1]  # the same summary lines
    assert json.loads((tmp_path / "dask" / "sweep.json").read_text())["executor"] == "dask"


def test_the_local_cluster_listens_on_loopback_only_without_a_dashboard():
    import psutil
    from distributed import Client

    from tools.sim.sweep_dask import _local_cluster

    with _local_cluster(2) as cluster, Client(cluster) as client:
        info = client.scheduler_info()
        addresses = [cluster.scheduler_address, *info["workers"]]
        addresses += [w.get("nanny") for w in info["workers"].values() if w.get("nanny")]
        assert len(info["workers"]) == 2
        assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        # every socket listening in this process (scheduler, nannies) and in the worker processes
        me = psutil.Process()
        listening = [c.laddr for p in (me, *me.children(recursive=True)) for c in p.net_connections("inet")
                     if c.status == psutil.CONN_LISTEN]
        assert len(listening) >= 5 and all(a.ip == "127.0.0.1" for a in listening), listening


def test_a_dask_worker_killed_under_a_run_has_it_retried_and_reported(tmp_path):
    marks = str(tmp_path)

    def dies_once(job: dict) -> dict:
        # a closure, so cloudpickle sends it by value: the test hook is not in the product's path
        import os
        import signal
        from pathlib import Path

        from tools.sim.sweep import run_job

        mark = Path(marks) / f"run{job['run']}"
        if job["run"] == 1 and not mark.exists():
            mark.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)  # the worker process dies under its run
        return run_job(job)

    out = tmp_path / "s"
    res = sweep.run_sweep(CONFIGS[:1], 4, {}, 2, out, duration=0.3, quiet=True, executor="dask", run_fn=dies_once)
    rows = _rows(out)
    assert (tmp_path / "run1").exists() and res.done == 4 and not res.lost
    # run 1 died with its worker; a run waiting on that worker behind it is handed out again too
    attempts = [r["attempts"] for r in rows]
    assert attempts[1] == 2 and set(attempts) <= {1, 2} and res.retried == sum(a > 1 for a in attempts)
    assert json.loads((out / "sweep.json").read_text())["runs_retried"] == res.retried
    plain = tmp_path / "plain"
    sweep.run_sweep(CONFIGS[:1], 4, {}, 2, plain, duration=0.3, quiet=True)
    assert [{**r, "attempts": 1} for r in rows] == _rows(plain)  # the retried run's row is the same row


def test_an_existing_cluster_by_address_as_docs_sweep_md_starts_one(tmp_path):
    """`dask scheduler` and `dask worker` (the docs' commands, here on 127.0.0.1 with no dashboard), then
    `bsm-hil sweep --executor dask --address tcp://...`: the same rows as the local executor."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    dask = str(Path(sys.executable).with_name("dask"))
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for _ in range(600):  # bounded wait for the scheduler to write its address; nothing is timed
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", "2", "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        argv = ["sweep", "--config", CONFIGS[0], "--seeds", "3", "--duration", "0.3", "--quiet"]
        rc, out, err = run_cli(*argv, "--executor", "dask", "--address", address, "--out", str(tmp_path / "d"))
        assert rc == 0, err
        rc, _, err = run_cli(*argv, "--jobs", "2", "--out", str(tmp_path / "l"))
        assert rc == 0 and _rows(tmp_path / "d") == _rows(tmp_path / "l")
        assert "digital-1k: 3/3 runs held all constraints" in out
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=60)


def test_an_unreachable_scheduler_is_one_line(tmp_path, monkeypatch):
    import socket

    from tools.sim import sweep_dask

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(sweep_dask, "CONNECT_TIMEOUT_S", 2)
    rc, _, err = run_cli("sweep", "--config", CONFIGS[0], "--seeds", "1", "--duration", "0.3", "--quiet",
                         "--executor", "dask", "--address", f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "s"))
    assert rc == 2 and "\n" not in err and "cannot reach the scheduler" in err, err


@pytest.fixture
def hostile_server():
    """A loopback TCP server that accepts and then either stays silent or sends garbage (not a scheduler)."""
    import socket
    import threading

    servers = []

    def start(garbage: bool) -> int:
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        servers.append(srv)

        def serve() -> None:
            conns = []
            while True:
                try:
                    c, _ = srv.accept()
                except OSError:
                    return
                conns.append(c)
                if garbage:
                    try:
                        c.sendall(b"\xff\x00not a dask frame" * 64)
                    except OSError:
                        pass

        threading.Thread(target=serve, daemon=True).start()
        return srv.getsockname()[1]

    yield start
    for s in servers:
        s.close()


@pytest.mark.parametrize("garbage", [False, True], ids=["silent", "garbage"])
def test_a_scheduler_address_that_is_silent_or_sends_garbage_is_one_line_and_bounded(tmp_path, monkeypatch,
                                                                                   hostile_server, garbage):
    """A server that accepts and never answers (the Client alone waits for its handshake without end) or answers
    garbage (a 56-line traceback after 40 s): one line, exit 2, within the probe's timeout (2 s here; 10 s by
    default, which the test only reads, never times)."""
    from tools.sim import sweep_dask

    assert sweep_dask.PROBE_TIMEOUT_S <= 15
    monkeypatch.setattr(sweep_dask, "PROBE_TIMEOUT_S", 2)
    port = hostile_server(garbage)
    rc, _, err = run_cli("sweep", "--config", CONFIGS[0], "--seeds", "1", "--duration", "0.3", "--quiet",
                         "--executor", "dask", "--address", f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "s"))
    assert rc == 2 and err.count("\n") <= 1, err
    assert ("not a Dask scheduler" if garbage else "no Dask scheduler answered within 2 s") in err, err
    assert not (tmp_path / "s" / "rows.jsonl").exists()  # refused before any run


@pytest.mark.parametrize("address", ["tcp://[::1", "tcp://[::1]:99999", "tcp://host:port"])
def test_a_malformed_scheduler_address_is_one_line_at_parse_time(tmp_path, address):
    rc, _, err = run_cli("sweep", "--config", CONFIGS[0], "--seeds", "1", "--quiet", "--executor", "dask",
                         "--address", address, "--out", str(tmp_path / "s"))
    assert rc == 2 and err.count("\n") <= 1 and "--address" in err and "expected tcp://HOST:PORT" in err, err
