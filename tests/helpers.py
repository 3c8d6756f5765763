"""What several test modules share: paths and the firmware-on-a-virtual-bus rig (imported, not a fixture,
because the rig takes arguments per test)."""

from __future__ import annotations

import contextlib
import io
import itertools
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"

_rig_channels = itertools.count()


def run_cli(*argv: str) -> tuple[int, str, str]:
    """`bsm-hil ARGV...` in-process: (exit code, stdout, stderr stripped)."""
    from tools.cli import main as cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli(list(argv))
        except SystemExit as e:  # argparse
            rc = e.code
    return rc, out.getvalue(), err.getvalue().strip()


@contextmanager
def virtual_bus_pair(name: str):
    """Two python-can buses on a private virtual channel named after the test (one per call), shut down after."""
    import can

    ch = f"{name}-{next(_rig_channels)}"
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


@contextmanager
def firmware_on_virtual_bus(params, encoder_cpr: int, cfg=None, **firmware_kw):
    """(firmware, peer bus, step) on a private python-can virtual channel. step() is one tick, read() ->
    update() -> write(), and returns the frames the firmware sent. The sample's age is measured against the
    frame's own time (as lockstep does), so a host stall between a test's send and its step cannot make it
    stale (that failed 2 tests under a load of 4 on 2 vCPUs); step(frame_age=False) ages it on the wall
    clock, and a test of staleness passes its own time to fw.tick."""
    from firmware_py.runtime import Firmware, FirmwareConfig

    with virtual_bus_pair("fw-rig") as (fw_bus, peer):
        fw = Firmware(params, encoder_cpr, fw_bus, cfg or FirmwareConfig(max_missed=2), **firmware_kw)

        def step(frame_age: bool = True) -> list:
            fw.io.drain()
            fw.tick(time.monotonic_ns(), 0, fw.io.rx_time if frame_age and fw.io.fresh else time.time())
            out = []
            while (m := peer.recv(0.0)) is not None:
                out.append(m)
            return out

        yield fw, peer, step


def free_port() -> int:
    """A loopback TCP port free now (the live-view tests listen on it)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ws_connect(port: int, deadline: float, subprotocols: list[str], timeout_s: float = 2,  # noqa: ANN201
               proc: subprocess.Popen | None = None):
    """A websocket-client connection to ws://127.0.0.1:port, retried until the deadline (the server is still
    starting); its reads time out after timeout_s. With `proc` (the run serving it): a run that ended before
    serving fails with its own output (e.g. a capacity refusal), not with a bare "connection refused"."""
    import pytest

    websocket = pytest.importorskip("websocket")
    while True:
        try:
            ws = websocket.create_connection(f"ws://127.0.0.1:{port}", subprotocols=subprotocols, timeout=10)
            ws.settimeout(timeout_s)
            return ws
        except (OSError, websocket.WebSocketException):
            if proc is not None and proc.poll() is not None:
                out = proc.communicate()[0] if proc.stdout is not None else ""
                raise AssertionError(f"the run ended (exit {proc.returncode}) before serving: {out}") from None
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def ws_collect(ws, deadline: float, topic: str, count: int, sub_id: int = 1) -> tuple[dict, list[bytes]]:  # noqa: ANN001
    """Read a Foxglove WebSocket connection until `count` messages of `topic` came (or the deadline, or the run
    ended): subscribes to it once it is advertised. (channels by topic, the messages' payloads)."""
    import json
    import struct

    import pytest

    websocket = pytest.importorskip("websocket")
    channels: dict[str, dict] = {}
    got: list[bytes] = []
    sub = None
    while time.monotonic() < deadline and len(got) < count:
        try:
            op, data = ws.recv_data()
        except websocket.WebSocketTimeoutException:
            continue
        except (OSError, websocket.WebSocketException):
            break  # the run ended
        if op == websocket.ABNF.OPCODE_TEXT:
            msg = json.loads(data)
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
                if sub is None and topic in channels:
                    sub = sub_id
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": sub, "channelId": channels[topic]["id"]}]}))
        elif op == websocket.ABNF.OPCODE_BINARY and data[0] == 0x01:  # MessageData
            (sid,) = struct.unpack_from("<I", data, 1)
            assert sid == sub
            got.append(data[13:])
    return channels, got


RUNLOG_FIELDS = ("library", "profile", "metadata", "channels", "counts", "truncated", "finished", "records",
                 "stop_reason", "attachments")


def same_column(x, y) -> bool:  # noqa: ANN001 - numpy arrays
    """Two reader columns alike: dtype, shape and values (floats bit for bit, so -0.0 is not 0.0; NaN where NaN)."""
    import numpy as np

    if x.dtype != y.dtype or x.shape != y.shape:
        return False
    if x.dtype.kind == "O":
        return all(a == b or (a != a and b != b) for a, b in zip(x.tolist(), y.tolist(), strict=True))
    if x.dtype.kind == "f":
        return bool(np.array_equal(x, y, equal_nan=True) and np.array_equal(np.signbit(x), np.signbit(y)))
    return bool(np.array_equal(x, y))


def assert_same_runlog(a, b) -> None:  # noqa: ANN001 - tools.recording.reader.RunLog
    """Two reads of a file alike: every RunLog field, the tables in the same order with the same columns."""
    for f in RUNLOG_FIELDS:
        assert getattr(a, f) == getattr(b, f), f
    assert list(a.tables) == list(b.tables)
    for topic, t in a.tables.items():
        assert list(t.columns) == list(b.tables[topic].columns), topic
        for c in t.columns:
            assert same_column(t[c], b.tables[topic][c]), (topic, c)
