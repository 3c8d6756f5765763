"""Interchange: MCAP -> candump .log / .asc / .blf through python-can's writers, and python-can's own
tools reading and writing MCAP through the entry-point plugins."""

from __future__ import annotations

import datetime
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from can_dbc import codec
from tests.helpers import ROOT, run_cli
from tools import recording as ml
from tools.recording.can_io import MCAPReader, MCAPWriter
from tools.recording.export import export, mcap_messages

T0 = 1_797_000_000.0  # an epoch time with all its microseconds representable


def frames() -> list[can.Message]:
    """Every kind of frame a bus carries, with timestamps on a microsecond grid plus sub-us noise."""
    out = []
    for k in range(300):
        t = T0 + k * 0.000731 + 0.0000004
        out.append(can.Message(timestamp=t, arbitration_id=codec.ENCODER_ID, is_extended_id=False,
                               data=codec.encode_encoder(k * 11, -k, k)))
        out.append(can.Message(timestamp=t + 0.00021, arbitration_id=codec.TORQUE_ID, is_extended_id=False,
                               data=codec.encode_torque(0.01 * k, -0.02 * k, k, k, 1)))
    t = T0 + 1.0
    out += [
        can.Message(timestamp=t, arbitration_id=0x1ABCDE42 & 0x1FFFFFFF, is_extended_id=True, data=b"\x01\x02\x03"),
        can.Message(timestamp=t + 0.001, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(timestamp=t + 0.002, arbitration_id=0, is_extended_id=False, is_error_frame=True),
        can.Message(timestamp=t + 0.003, arbitration_id=0x321, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(12))),
        can.Message(timestamp=t + 0.004, arbitration_id=0x1F00, is_extended_id=True, is_fd=True,
                    error_state_indicator=True, data=bytes(range(64))),
        can.Message(timestamp=t + 0.005, arbitration_id=0x7FF, is_extended_id=False, data=b""),
    ]
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, list[can.Message]]:
    path = tmp_path_factory.mktemp("ex") / "frames.mcap"
    msgs = frames()
    with can.Logger(str(path)) as w:  # the .mcap writer plugin, found by suffix through the entry point
        assert isinstance(w, MCAPWriter)
        for m in msgs:
            w(m)
    return path, msgs


def _same_frame(a: can.Message, b: can.Message, fmt: str) -> list[str]:
    if a.is_error_frame:  # an error frame is its flag: ID and payload are the error class, format-specific
        return [] if b.is_error_frame else ["is_error_frame"]
    diff = [k for k in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame")
            if getattr(a, k) != getattr(b, k)]
    if fmt == "log" and a.is_remote_frame:
        return diff  # python-can's candump writer drops an RTR frame's DLC ("123#R")
    diff += [k for k in ("is_fd", "bitrate_switch", "error_state_indicator") if getattr(a, k) != getattr(b, k)]
    if bytes(a.data) != bytes(b.data) or a.dlc != b.dlc:
        diff.append("data/dlc")
    return diff


def test_mcap_plugin_round_trip(recorded):
    path, msgs = recorded
    back = list(can.LogReader(str(path)))
    assert isinstance(can.LogReader(str(path)), MCAPReader)
    assert len(back) == len(msgs)
    for a, b in zip(msgs, back, strict=True):  # exact but for the float seconds' ulp (0.24 us at this epoch)
        assert a.equals(b, timestamp_delta=3e-7, check_channel=False), (a, b)
    log = ml.read_run(path)
    assert log.finished and log.counts["/can/Encoder"] == 300 and log.counts["/can/Torque"] == 300
    # the DBC is in the file as an attachment, its metadata names the file, never the host's path
    assert log.attachments[codec.DBC_PATH.name].data == codec.DBC_PATH.read_bytes()
    assert log.metadata["dbc"]["file"] == codec.DBC_PATH.name and "/" not in str(log.metadata["dbc"])
    assert log.metadata["clocks"]["t_rx_ns_source"] == "python-can float"


@pytest.mark.parametrize("fmt", ["log", "asc", "blf"])
def test_export_then_import_keeps_every_frame(recorded, tmp_path, fmt):
    path, msgs = recorded
    dst = tmp_path / f"out.{fmt}"
    assert export(path, fmt, dst) == len(msgs)
    kw = {"relative_timestamp": False} if fmt == "asc" else {}
    back = list(can.LogReader(str(dst), **kw))
    assert len(back) == len(msgs)
    for a, b in zip(msgs, back, strict=True):
        assert not _same_frame(a, b, fmt), (fmt, a, b, _same_frame(a, b, fmt))
    t_a = [m.timestamp for m in msgs]
    t_b = [m.timestamp for m in back]
    rel = max(abs((x - t_a[0]) - (y - t_b[0])) for x, y in zip(t_a, t_b, strict=True))
    absolute = max(abs(x - y) for x, y in zip(t_a, t_b, strict=True))
    # resolution of each format (plus the float seconds' 0.24 us ulp): candump 1 us absolute; ASC 1 us relative
    # to a start time written to 1 ms, which the export makes the first frame's time rounded down to the ms, so
    # the absolute times read back to 1 us too (python-can's writer alone: up to 1 ms off, dated at the export);
    # BLF ns relative to its start (python-can keeps the start exactly)
    ulp = 2.4e-7
    assert rel <= 1e-6 + 2 * ulp
    assert absolute <= {"log": 0.5e-6 + ulp, "asc": 0.5e-6 + 2 * ulp, "blf": 1e-6}[fmt]


def test_exports_keep_the_recorded_channel_name_and_the_asc_start(tmp_path):
    """candump .log names the recorded bus when it is an interface name (never python-can's default vcan0), else
    can0; .asc is dated at the recording."""
    t0 = T0 + 0.0123456
    path = tmp_path / "c.mcap"
    with can.Logger(str(path), channel="socketcan:can1") as w:
        for k in range(5):
            w(can.Message(timestamp=t0 + k * 1e-3, arbitration_id=0x049, is_extended_id=False, data=bytes(8)))
    export(path, "log", tmp_path / "c.log")
    lines = (tmp_path / "c.log").read_text().splitlines()
    assert len(lines) == 5 and all(line.split()[1] == "can1" for line in lines), lines
    export(path, "asc", tmp_path / "c.asc")
    head = (tmp_path / "c.asc").read_text().splitlines()[:4]
    stamp = datetime.datetime.fromtimestamp(T0 + 0.012).strftime("%H:%M:%S.012")
    assert stamp in head[0] and "Begin Triggerblock" in head[3] and stamp in head[3], head
    back = list(can.LogReader(str(tmp_path / "c.asc"), relative_timestamp=False))
    assert abs(back[0].timestamp - t0) < 1e-6 and abs(back[4].timestamp - (t0 + 4e-3)) < 1e-6
    with can.Logger(str(tmp_path / "u.mcap"), channel="udp-netns:239.74.163.2") as w:
        w(can.Message(timestamp=t0, arbitration_id=0x049, is_extended_id=False, data=bytes(8)))
    export(tmp_path / "u.mcap", "log", tmp_path / "u.log")  # no interface name (22 characters, a ':'): can0
    assert (tmp_path / "u.log").read_text().split()[1] == "can0"


def test_export_cli_default_name(recorded, tmp_path):
    path, msgs = recorded
    src = tmp_path / "run.mcap"
    src.write_bytes(path.read_bytes())
    r = subprocess.run([sys.executable, "-m", "tools.cli", "export", str(src), "--format", "log"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"wrote {len(msgs)} frames" in r.stdout and (tmp_path / "run.log").exists()


def test_can_logconvert_reads_and_writes_mcap(recorded, tmp_path):
    path, msgs = recorded
    exe = Path(sys.executable).with_name("can_logconvert")
    r = subprocess.run([str(exe), str(path), str(tmp_path / "a.log")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(exe), str(tmp_path / "a.log"), str(tmp_path / "b.mcap")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    back = list(mcap_messages(tmp_path / "b.mcap"))
    assert len(back) == len(msgs)
    assert all(not _same_frame(a, b, "log") for a, b in zip(msgs, back, strict=True))


def test_can_logger_records_mcap_and_finishes_on_ctrl_c(tmp_path):
    out = tmp_path / "logger.mcap"
    exe = Path(sys.executable).with_name("can_logger")
    p = subprocess.Popen([str(exe), "-i", "virtual", "-c", "plug", "-f", str(out)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=20)
    log = ml.read_run(out)
    assert log.finished, err  # stop() ran finish(): the summary is there
    assert log.library.startswith("bsm-hil python-can plugin")


# --- issue 23, item 9: can-utils replays a .log export ----------------------------------------------------------
def _udp_netns_run(tmp_path, n=20):
    path = tmp_path / "u.mcap"
    with can.Logger(str(path), channel="udp-netns:239.74.163.2") as w:
        for k in range(n):
            w(can.Message(timestamp=T0 + k * 1e-3, arbitration_id=0x100 + (k % 2) * 0x10, is_extended_id=False,
                          data=bytes([k]) * 8))
    return path


@pytest.mark.parametrize("argv,name", [([], "can0"), (["--interface", "vcan3"], "vcan3"),
                                       (["--interface", "x" * 15], "x" * 15)])
def test_a_log_export_of_a_udp_netns_run_names_an_interface_can_utils_log2asc_replays(tmp_path, argv, name):
    """canplayer refused the export ("log interface name 'udp-netns:239.74.163.2' too long!"): the .log now names
    `can0` or --interface NAME, and can-utils' own .log parser (log2asc, which needs no CAN socket, unlike canplayer
    here) converts every frame of it for that interface."""
    log2asc = shutil.which("log2asc")
    if log2asc is None:
        pytest.skip("can-utils is not installed (apt-get install can-utils): log2asc parses the .log like canplayer")
    src = _udp_netns_run(tmp_path)
    rc, out, err = run_cli("export", str(src), "--format", "log", "-o", str(tmp_path / "u.log"), *argv)
    assert rc == 0, err
    fields = [line.split() for line in (tmp_path / "u.log").read_text().splitlines()]
    assert len(fields) == 20 and {f[1] for f in fields} == {name}
    r = subprocess.run([log2asc, "-I", str(tmp_path / "u.log"), "-O", str(tmp_path / "u.asc"), name],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in (tmp_path / "u.asc").read_text().splitlines() if " Rx " in line]
    assert len(rows) == 20 and {r[2] for r in rows} == {"100", "110"} and rows[3][6:] == ["03"] * 8, rows[:4]


@pytest.mark.parametrize("argv,word", [(["--interface", "x" * 16], "1 to 15 characters"),
                                       (["--interface", "udp:1"], "no '/', ':'"),
                                       (["--interface", ""], "1 to 15 characters"),
                                       (["--interface", "a b"], "blank"),
                                       (["--interface", "can0", "--format", "asc"], "--interface: names")])
def test_a_bad_export_interface_is_one_line_exit_2(tmp_path, argv, word):
    src = _udp_netns_run(tmp_path, 2)
    fmt = [] if "--format" in argv else ["--format", "log"]
    rc, _, err = run_cli("export", str(src), *fmt, "-o", str(tmp_path / "u.out"), *argv)
    assert rc == 2 and err and "\n" not in err and word in err, err
    assert not (tmp_path / "u.out").exists()
