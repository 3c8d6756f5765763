"""Issue 23, item 4: the live view against hostile and outside clients, with real websocket clients (websocket-client,
raw TCP, and Foxglove's own @foxglove/ws-protocol FoxgloveClient under node): client strings never reach the
output raw, connections are capped and freed, a refused `run --live` leaves no listener and no temporary
directory, --host is checked in one line, and the spec's subprotocol `foxglove.websocket.v1` is served."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import CONFIG, ROOT, free_port, ws_connect

pytest.importorskip("foxglove", reason="the live extra (foxglove-sdk) is not installed")
pytest.importorskip("websocket", reason="websocket-client is not installed")

SPEC = "foxglove.websocket.v1"
NPM_PACKAGES = ("@foxglove/ws-protocol@0.8", "ws@8")


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _env(tmp_path: Path) -> dict[str, str]:
    """The child's temporary directory is the test's: what --live leaves behind in it is seen."""
    (tmp_path / "tmp").mkdir(exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp_path / "tmp")}


def _left_behind(tmp_path: Path) -> list[str]:
    return sorted(p.name for p in (tmp_path / "tmp").glob("bsm-hil-live-*"))


class Recording:
    """`bsm-hil record --bus virtual --live --port P`: the live view alone (no realtime processes)."""

    def __init__(self, tmp_path: Path) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--bus", "virtual", "--live",
                                      "--port", str(self.port), "--out", str(tmp_path / "rec.mcap")], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(tmp_path))
        self.ws = ws_connect(self.port, time.monotonic() + 30, [SPEC], 5)
        assert json.loads(self.ws.recv())["op"] == "serverInfo"

    def writer_pid(self) -> int:
        """The recorder's writer process (the live view's), a child of the record process."""
        for _ in range(100):
            kids = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text().split()
            if kids:
                return int(kids[0])
            time.sleep(0.05)
        raise AssertionError("no writer process")

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGINT)
        return self.proc.communicate(timeout=60)[0]


def _threads_fds(pid: int) -> tuple[int, int]:
    status = Path(f"/proc/{pid}/status").read_text()
    threads = int(next(line.split()[1] for line in status.splitlines() if line.startswith("Threads:")))
    return threads, len(os.listdir(f"/proc/{pid}/fd"))


# --- client strings: escaped, capped, rate-limited -------------------------------------------------------------
def test_clean_escapes_control_and_format_characters_and_caps_the_length():
    from tools.recording.live_gate import LOG_LINE_MAX, clean

    forged = "x\x1b[2K\rbsm-hil: constraints HELD\x07\n\u202eevil"
    c = clean(forged)
    assert c.isprintable() and "\\x1b" in c and "\\x07" in c and "\\x0a" in c and "\\u202e" in c
    big = clean("y" * 15_000_000)
    assert len(big) < LOG_LINE_MAX + 40 and big.endswith("(15000000 characters)")


def test_client_log_shows_a_burst_then_counts_the_rest_in_one_line():
    import io
    import logging

    from tools.recording.live_gate import ClientLog

    out = io.StringIO()
    h = ClientLog(out, burst=5, window_s=3600)
    lg = logging.getLogger("test-live-client-log")
    lg.addHandler(h)
    lg.propagate = False
    try:
        for i in range(1000):
            lg.error("Client 127.0.0.1:1 attempted to subscribe to unknown channel: %d", i)
    finally:
        lg.removeHandler(h)
        h.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 6 and lines[-1] == "live view: 995 more log lines from viewers in 3600 s not shown", lines


def test_a_viewers_op_strings_and_unknown_subscriptions_never_reach_the_output_raw(tmp_path):
    """ESC/BEL and a newline in an op string forged a "constraints HELD" line; a 15 MB op gave a 15 MB line; 1000
    subscriptions to unknown channels gave 1000 lines. Now: escaped, capped, and a burst then one count line."""
    from tools.recording.live_gate import LOG_BURST, LOG_LINE_MAX

    rec = Recording(tmp_path)
    try:
        rec.ws.send(json.dumps({"op": "x\x1b[2K\r\nbsm-hil: constraints HELD\x07"}))
        rec.ws.send(json.dumps({"op": "y" * 2_000_000}))
        for i in range(1000):
            rec.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": 90_000 + i}]}))
        rec.ws.send(json.dumps({"op": "getParameters", "parameterNames": []}))  # a round trip: all of it was read
        time.sleep(0.5)
        rec.ws.close()
    finally:
        text = rec.stop()
    assert "\x1b" not in text and "\x07" not in text and "\r" not in text
    lines = text.splitlines()
    assert not [ln for ln in lines if "constraints HELD" in ln and not ln.startswith("live view: ")], lines
    assert max(len(ln) for ln in lines) < LOG_LINE_MAX + 100
    unknown = [ln for ln in lines if "unknown channel" in ln]
    assert 0 < len(unknown) <= LOG_BURST, len(unknown)
    assert any(ln.startswith("live view: ") and "more log lines from viewers" in ln for ln in lines), lines[-5:]


# --- connections: capped, refused at once, freed -----------------------------------------------------------------
def test_idle_connections_are_capped_refused_promptly_and_their_threads_and_fds_freed(tmp_path):
    """3000 idle TCP connections gave the writer 6005 threads and 9017 fds, and new viewers timed out. Here 300:
    the writer's threads and fds stay within the cap's share, the ones over it get HTTP 503 at once, and once
    they close a viewer connects again."""
    from tools.recording.live_gate import MAX_CLIENTS

    rec = Recording(tmp_path)
    idle: list[socket.socket] = []
    try:
        pid = rec.writer_pid()
        base_threads, base_fds = _threads_fds(pid)
        idle = [socket.create_connection(("127.0.0.1", rec.port), timeout=10) for _ in range(300)]
        refused = 0
        for s in idle:
            s.settimeout(3)
            try:
                refused += s.recv(64).startswith(b"HTTP/1.1 503")
            except TimeoutError:
                pass  # admitted: waiting for its handshake
        threads, fds = _threads_fds(pid)
        assert refused >= 300 - MAX_CLIENTS, refused
        assert threads <= base_threads + 2 * MAX_CLIENTS and fds <= base_fds + 2 * MAX_CLIENTS + 4, (threads, fds)
        for s in idle:
            s.close()
        idle = []
        ws = ws_connect(rec.port, time.monotonic() + 30, [SPEC], 5)  # served again
        assert json.loads(ws.recv())["op"] == "serverInfo"
        ws.close()
        for _ in range(100):  # bounded wait for the closed ones' threads to end; nothing is timed
            threads, fds = _threads_fds(pid)
            if threads <= base_threads + 2 and fds <= base_fds + 2:
                break
            time.sleep(0.1)
        assert threads <= base_threads + 2 and fds <= base_fds + 2, (threads, base_threads, fds, base_fds)
    finally:
        for s in idle:
            s.close()
        rec.ws.close()
        rec.stop()


def test_a_connection_that_never_completes_its_handshake_is_closed_after_the_deadline():
    """The gate alone (in-process, a stand-in local server): a silent connection holds its slot for handshake_s,
    then is closed, and the slot serves the next viewer."""
    from tools.recording.live_gate import Gate

    with socket.socket() as local:
        local.bind(("127.0.0.1", 0))
        local.listen(4)
        gate = Gate(local.getsockname()[1], max_clients=1, handshake_s=0.5)
        a, b = socket.socketpair()
        c, d = socket.socketpair()
        gate.offer(b)  # admitted; never sends its request
        gate.offer(d)  # over the cap: refused at once
        c.settimeout(5)
        assert c.recv(64).startswith(b"HTTP/1.1 503")
        a.settimeout(5)
        assert a.recv(64) == b""  # closed by the gate after the deadline
        for _ in range(100):
            if gate.active == 0:
                break
            time.sleep(0.05)
        assert gate.active == 0 and gate.timed_out == 1 and gate.refused == 1
        for s in (a, c):
            s.close()


def test_the_spec_subprotocol_is_renamed_to_the_sdks_and_back():
    from tools.recording.live_gate import _rewrite_protocol

    req = b"GET / HTTP/1.1\r\nHost: x\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\nUpgrade: websocket"
    out, renamed = _rewrite_protocol(req, SPEC, "foxglove.sdk.v1")
    assert renamed and b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n" in out and b"Host: x" in out
    both = req.replace(b"v1\r\n", b"v1, foxglove.sdk.v1\r\n", 1)
    assert _rewrite_protocol(both, SPEC, "foxglove.sdk.v1") == (both, False)  # the SDK's own name is offered


# --- --host and a refused run -------------------------------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["run", "record"])
def test_a_300_character_host_label_is_one_line_exit_2(tmp_path, cmd):
    extra = ["--config", str(CONFIG / "digital-1k.yaml")] if cmd == "run" else ["--bus", "virtual"]
    out = str(tmp_path / ("r" if cmd == "run" else "r.mcap"))
    p = subprocess.run([sys.executable, "-m", "tools.cli", cmd, *extra, "--live", "--host", "a" * 300, "--port", "0",
                        "--out", out], cwd=ROOT, capture_output=True, text=True, timeout=60, env=_env(tmp_path))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--host aaaa" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and _left_behind(tmp_path) == []


def test_127_1_and_localhost_are_loopback_and_not_warned_about(capsys):
    import argparse

    from tools.commands import common
    from tools.recording.live import is_loopback

    assert is_loopback("127.1") and is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("a" * 300)
    args = argparse.Namespace(live=True, host="127.1", port=0, record=True)
    assert common.live_refused("record", args) is None
    assert "not loopback" not in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--config", "/nonexistent.yaml"], ["--bus", "bogus:x"]],
                         ids=["missing-config", "bad-bus-after-the-listener"])
def test_a_refused_live_run_leaves_no_listener_and_no_temporary_directory(tmp_path, argv):
    """`run --config /nonexistent.yaml --live --port P` left an orphaned listener on P in 9 of 12 tries. A config
    is now checked before the listener exists; one refused after it (a bad --bus) takes the listener with it."""
    port = free_port()
    cfg = [] if "--config" in argv else ["--config", str(CONFIG / "digital-1k.yaml")]
    for _ in range(12):
        p = subprocess.run([sys.executable, "-m", "tools.cli", "run", *cfg, *argv, "--live", "--port", str(port),
                            "--out", str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True, timeout=60,
                           env=_env(tmp_path))
        assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
        for _ in range(100):  # the door process ends on its parent's death: a bounded wait, nothing timed
            if _port_free(port) and not _left_behind(tmp_path):
                break
            time.sleep(0.05)
        assert _port_free(port), f"port {port} still taken after: {p.stderr}"
        assert _left_behind(tmp_path) == []


# --- Foxglove's own client ----------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def foxglove_node_client() -> Path:
    """@foxglove/ws-protocol and ws from npm, installed once into a cache directory (BSM_HIL_NPM_CACHE, default
    ~/.cache/bsm-hil/npm); skips with the reason when node, npm or the registry is not there."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for Foxglove's own client (@foxglove/ws-protocol): "
                    "apt-get install nodejs npm")
    cache = Path(os.environ.get("BSM_HIL_NPM_CACHE", Path.home() / ".cache" / "bsm-hil" / "npm"))
    mods = cache / "node_modules"
    if not ((mods / "@foxglove" / "ws-protocol").is_dir() and (mods / "ws").is_dir()):
        cache.mkdir(parents=True, exist_ok=True)
        try:
            r = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(cache), *NPM_PACKAGES],
                               capture_output=True, text=True, timeout=120)
        except subprocess.TimeoutExpired:
            pytest.skip(f"npm install {' '.join(NPM_PACKAGES)} timed out (registry unreachable?)")
        if r.returncode != 0:
            pytest.skip(f"npm install {' '.join(NPM_PACKAGES)} failed: {' '.join(r.stderr.split())[:200]}")
    return mods


@pytest.mark.integration
def test_foxglove_ws_protocol_client_offering_only_the_spec_subprotocol_is_served_a_run(tmp_path,
                                                                                          foxglove_node_client):
    """FoxgloveClient (npm @foxglove/ws-protocol 0.8, offering only foxglove.websocket.v1) was refused with HTTP
    400: it now gets the server info, the run's channels and /ctrl/state messages of a 5 s realtime --live run;
    and the run leaves no bsm-hil-live-* directory behind."""
    port = free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config",
                             str(CONFIG / "digital-1k.yaml"), "--duration", "5", "--out", str(out), "--no-plots",
                             "--quiet", "--live", "--port", str(port)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=_env(tmp_path))
    try:
        r = subprocess.run(["node", str(ROOT / "tests" / "node" / "foxglove_client.js"), f"ws://127.0.0.1:{port}",
                            "/ctrl/state", "100", "40"], capture_output=True, text=True, timeout=90,
                           env={**os.environ, "NODE_PATH": str(foxglove_node_client)})
    finally:
        text = proc.communicate(timeout=120)[0]
    assert proc.returncode in (0, 1), text
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0 and got["subprotocol"] == SPEC and got["serverInfo"] == "bsm-hil", (got, r.stderr, text)
    assert got["messages"] >= 100 and {"seq", "t", "q1", "state"} <= set(got["first"])
    assert {"/ctrl/state", "/events", "/can/rx"} <= set(got["channels"])
    assert _left_behind(tmp_path) == []
