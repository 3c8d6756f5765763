"""The live view (`--live`: a Foxglove WebSocket server in the recorder's writer process), the Foxglove layout,
the status line and the CLI conventions (examples in --help, no colour or escape codes)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import ROOT, free_port, ws_collect, ws_connect

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]  # the protocol's name before and since SDK 0.x


@pytest.mark.integration
def test_live_view_streams_a_realtime_run_to_a_foxglove_client(tmp_path):
    """A 5 s realtime run with --live on a free loopback port: a real client of the Foxglove WebSocket protocol
    reads the advertise message, subscribes to /ctrl/state and receives its messages, as JSON of its schema.
    (5 s, not 2: on a loaded host the viewer connected 4-11 s after the start, and once its connection ended
    after 7 messages, most likely with the run.)"""
    pytest.importorskip("foxglove")
    pytest.importorskip("websocket")
    port = free_port()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", str(ROOT / "config" / "digital-1k.yaml"),
           "--duration", "5", "--out", str(out), "--no-plots", "--quiet", "--live", "--port", str(port)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        ws = ws_connect(port, deadline, SUBPROTOCOLS, proc=proc)
        assert ws.getsubprotocol() in SUBPROTOCOLS
        channels, got = ws_collect(ws, deadline, "/ctrl/state", 200)
        ws.close()
    finally:
        text = proc.communicate(timeout=120)[0]
    assert proc.returncode in (0, 1), text
    assert len(got) >= 200, (len(got), sorted(channels), text)
    first = json.loads(got[0])
    assert {"seq", "t", "q1", "lateness_ns", "state"} <= set(first)
    assert channels["/ctrl/state"]["schemaName"] == "bsm_hil.CtrlState"
    assert channels["/events"]["schemaName"] == "foxglove.Log"
    assert {"/ctrl/loop", "/ctrl/margins", "/plant/truth", "/can/rx", "/can/Encoder", "/can/Torque"} <= set(channels)
    assert (out / "run.mcap").stat().st_size > 0  # it recorded all the same


def test_live_without_foxglove_sdk_is_one_line_exit_2(monkeypatch, capsys, tmp_path):
    import argparse

    from tools.commands import common
    from tools.recording import live

    monkeypatch.setattr(live, "live_missing", lambda: live.LIVE_MISSING)
    args = argparse.Namespace(live=True, host="127.0.0.1", port=8765, record=True)
    assert common.live_refused("record", args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'bsm-hil[live]'" in err
    args.live = False
    assert common.live_refused("record", args) is None


def test_live_host_beyond_loopback_warns(capsys):
    import argparse

    from tools.commands import common
    from tools.recording.live import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0")
    pytest.importorskip("foxglove")
    args = argparse.Namespace(live=True, host="0.0.0.0", port=0, record=True)  # bound only to check, never served
    assert common.live_refused("record", args) is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no authentication" in err


def test_layout_is_generated_and_names_recorded_fields():
    """docs/foxglove/bsm-hil-layout.json is what scripts/foxglove_layout.py writes, and every series path is a
    field of a topic the recorder writes."""
    pytest.importorskip("foxglove.layouts")
    r = subprocess.run([sys.executable, "scripts/foxglove_layout.py", "--check"], cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    from tools import recording as ml

    schemas = {ml.TOPIC_MARGINS: ml.MARGIN_SCHEMA, ml.TOPIC_STATE: ml.STATE_SCHEMA, ml.TOPIC_LOOP: ml.LOOP_SCHEMA}
    text = (ROOT / "docs" / "foxglove" / "bsm-hil-layout.json").read_text(encoding="utf-8")
    paths = re.findall(r'"value": "([^"]+)"', text)
    assert len(paths) >= 20
    for p in paths:
        topic, _, fld = p.rpartition(".")
        assert fld in schemas[topic]["properties"], p
    assert '"topicToRender": "/events"' in text


@pytest.mark.parametrize("clock,figure", [(None, "lateness p99 1 µs"), ("wall", "lateness p99 1 µs"),
                                          ("world", "arrival->law p99 120 µs")])
def test_status_line_on_a_terminal(clock, figure):
    """The figure of promptness: wake-up lateness, or on the world clock (where it is 0 by construction) the
    sample's age at the law's start; a tick without a sample (age -1 or inf) counts in neither."""
    from can_dbc import codec
    from hil_contracts.telemetry import CTRL_FIELDS
    from tools.recording.live import StatusLine

    master, slave = os.openpty()
    meta = {"kb1": "[0.1, 0.1]", "kb2": "[1.0, 1.0]", "ks": "[2.0, 2.0]", **({"clock": clock} if clock else {})}
    try:
        st = StatusLine(os.ttyname(slave), meta, period_s=0.0)
        row = dict.fromkeys(CTRL_FIELDS, 0.0)
        for k in range(100):
            row.update(t=k / 1000, state=float(codec.STATE_ENABLED), sample_index=float(k if k != 50 else 49),
                       lateness_ns=float(3000 if k == 99 else 1000), dq2_hat=0.5, s1=-1.0,
                       rx_age_s={98: -1.0, 99: float("inf")}.get(k, 120.5e-6))
            st.ctrl(tuple(row[f] for f in CTRL_FIELDS))
        st.maybe_show()
        st.close()
        out = os.read(master, 4096).decode()
    finally:
        os.close(master)
        os.close(slave)
    assert out.startswith("\r") and "ENABLED" in out and "0.50 of its bound" in out and figure in out, out
    assert "\x1b" not in out


def test_every_command_help_shows_an_example():
    from tools.commands import COMMANDS

    for name in COMMANDS:
        r = subprocess.run([sys.executable, "-m", "tools.cli", name, "--help"], cwd=ROOT, capture_output=True,
                           text=True, env={**os.environ, "COLUMNS": "120"})
        assert r.returncode == 0, name
        assert re.search(r"^examples?:\n  bsm-hil " + name, r.stdout, re.M), (name, r.stdout[-400:])


def test_no_colour_or_escape_codes_in_tools():
    """Nothing in tools/ writes ANSI colour or cursor codes (NO_COLOR holds trivially); progress uses \\r only."""
    pat = re.compile(r"\\x1b|\\033|\\u001b|\\e\[|\x1b")
    hits = [str(p.relative_to(ROOT)) for d in ("tools", "firmware_py", "plant_emulator", "hil_contracts")
            for p in Path(ROOT, d).rglob("*.py") if pat.search(p.read_text(encoding="utf-8"))]
    assert hits == []
