"""The recorder: every frame once, decoded like the codec, telemetry intact, a valid MCAP on stop,
a readable one after kill -9, and `recover` that makes it valid again."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from can_dbc import codec
from hil_contracts.telemetry import CTRL_FIELDS, CTRL_STRUCT, TRUTH_FIELDS, TelemetrySender, bind_receiver
from tests.helpers import ROOT
from tools import recording as ml
from tools.hil.netns import probe
from tools.recording.recorder import Recorder, run_metadata

NETNS_OK, NETNS_WHY = probe()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")


def bsm(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def read_all(path: Path) -> tuple[dict[str, list[tuple]], object]:
    """topic -> [(log_time, decoded JSON, schema)] with the mcap library's own reader, and the summary."""
    out: dict[str, list[tuple]] = {}
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        for schema, ch, m in r.iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data), schema))
    return out, summary


def sock_path(tmp_path: Path, name: str = "t.sock") -> str:
    p = tmp_path / name
    return str(p) if len(str(p)) < 100 else f"/tmp/bsm-{os.getpid()}-{name}"


def sent_frames() -> list[can.Message]:
    """A mix a bus analyser must keep apart: contract frames (one with a bad CRC, one short), a foreign
    29-bit frame, a remote frame, an error frame and a CAN FD frame."""
    frames = []
    for k in range(40):
        frames.append(can.Message(arbitration_id=codec.ENCODER_ID, data=codec.encode_encoder(1000 * k, -7 * k, k),
                                  is_extended_id=False))
        frames.append(can.Message(arbitration_id=codec.TORQUE_ID,
                                  data=codec.encode_torque(0.25 * k, -1.5, k, k, codec.FLAG_ENABLED),
                                  is_extended_id=False))
    frames.append(can.Message(arbitration_id=codec.CTRL_STATUS_ID,
                              data=codec.encode_ctrl_status(codec.STATE_ENABLED, 0, 3, 0, 1), is_extended_id=False))
    frames.append(can.Message(arbitration_id=codec.EMU_STATUS_ID,
                              data=codec.encode_emu_status(codec.WATCHDOG_OK, 0, 39, 1), is_extended_id=False))
    frames.append(can.Message(arbitration_id=codec.ENABLE_ID, data=codec.encode_enable(codec.REQUEST_ENABLE, 0),
                              is_extended_id=False))
    frames.append(can.Message(arbitration_id=codec.ESTOP_ID, data=codec.encode_estop(codec.SOURCE_LAUNCHER, 1, 0),
                              is_extended_id=False))
    bad = bytearray(codec.encode_torque(1.0, 2.0, 40, 40, 1))
    bad[7] ^= 0x55
    frames.append(can.Message(arbitration_id=codec.TORQUE_ID, data=bytes(bad), is_extended_id=False))
    frames.append(can.Message(arbitration_id=codec.ENCODER_ID, data=b"\x01\x02\x03", is_extended_id=False))
    frames.append(can.Message(arbitration_id=0x18FF1234, data=b"\xde\xad\xbe\xef", is_extended_id=True))
    frames.append(can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=6, is_extended_id=False))
    frames.append(can.Message(arbitration_id=0, is_error_frame=True, data=bytes(8), is_extended_id=False))
    frames.append(can.Message(arbitration_id=0x222, is_fd=True, bitrate_switch=True, data=bytes(range(20)),
                              is_extended_id=False))
    return frames


def test_in_process_recorder_keeps_every_frame_and_datagram(tmp_path, paper):
    path = sock_path(tmp_path)
    tel = bind_receiver(path)
    rx = can.Bus(interface="virtual", channel="rec-test")
    tx = can.Bus(interface="virtual", channel="rec-test")
    out = tmp_path / "r.mcap"
    meta = run_metadata("virtual:rec-test", str(ROOT / "config" / "paper.yaml"), {}, {"timing": "test"},
                        codec.DBC_PATH)
    rec = Recorder(out, rx, "virtual:rec-test", tel, encoder_cpr=paper.sensors.encoder_cpr, run_metadata=meta)
    rec.start()
    sender = TelemetrySender(path)
    sender.sock.setblocking(True)  # the host namespace's Unix datagram queue is 10 deep: wait, never drop here
    frames = sent_frames()
    ctrl_rows, truth_rows = [], []
    for i, msg in enumerate(frames):
        tx.send(msg)
        if i % 2 == 0:
            row = tuple(float(i + j) for j in range(len(CTRL_FIELDS)))
            if i == 10:
                row = (math.nan, *row[1:])  # a NaN must become JSON null, not invalid JSON
            ctrl_rows.append(row)
            sender.ctrl(row)
            truth_rows.append(tuple(float(-i - j) for j in range(len(TRUTH_FIELDS))))
            sender.truth(truth_rows[-1])
    sender.event("controller", "WAITING_ENCODER -> ENABLED: enabled on a fresh encoder sample")
    time.sleep(0.1)
    stats = rec.stop()
    rx.shutdown()
    tx.shutdown()
    tel.close()
    assert sender.dropped == 0 and stats["telemetry_malformed"] == 0
    topics, summary = read_all(out)

    # every frame exactly once, in order, with its flags and bytes
    raw = [d for _, d, _ in topics[ml.TOPIC_RAW]]
    assert len(raw) == len(frames) == stats["frames"]
    assert [d["seq"] for d in raw] == list(range(1, len(frames) + 1))
    for d, msg in zip(raw, frames, strict=True):
        assert (d["id"], d["is_extended"], d["is_rtr"], d["is_error"], d["is_fd"]) == (
            msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd)
        assert bytes(d["bytes"]) == bytes(msg.data) and d["len"] == len(msg.data)
        assert __import__("base64").b64decode(d["data"]) == bytes(msg.data)
    assert raw[-3]["dlc"] == 6 and raw[-1]["dlc"] == 11 and raw[-1]["brs"]  # RTR DLC; FD DLC code for 20 bytes

    # decoded topics = the codec's decode of the raw bytes; a bad CRC decoded but flagged; a short frame raw only
    by_seq = {d["seq"]: d for d in raw}
    n_decoded = 0
    for topic, items in topics.items():
        if not topic.startswith(ml.DECODED_PREFIX) or topic == ml.TOPIC_RAW:
            continue
        for _, d, _ in items:
            r = by_seq[d["seq"]]
            data = bytes(r["bytes"])
            status, value = codec.DECODERS_CHECKED[r["id"]](data)
            assert d["crc_ok"] == d["valid"] == (status == codec.FrameError.OK)
            if status != codec.FrameError.OK:
                status, value = codec.DECODERS_CHECKED[r["id"]](data[:7] + bytes((codec.crc8(data, r["id"]),)))
            assert [d[k] for k in codec.FIELDS[r["id"]]] == list(value)
            assert topic == "/can/" + ml.CONTRACT_NAMES[r["id"]]
            n_decoded += 1
    assert n_decoded == len(frames) - 5  # short Encoder, 29-bit, RTR, error and FD frames are raw only
    enc = topics["/can/Encoder"][1][1]
    assert enc["q1"] == pytest.approx(1000 * 2 * math.pi / paper.sensors.encoder_cpr)
    assert sum(1 for _, d, _ in topics["/can/Torque"] if not d["crc_ok"]) == 1

    # telemetry: /ctrl/state has every field, /ctrl/loop the timing subset, /plant/truth the truth
    state = [d for _, d, _ in topics[ml.TOPIC_STATE]]
    assert len(state) == len(ctrl_rows)
    for d, row in zip(state, ctrl_rows, strict=True):
        for f, v in zip(CTRL_FIELDS, row, strict=True):
            assert d[f] is None if math.isnan(v) else d[f] == v
    loop = [d for _, d, _ in topics[ml.TOPIC_LOOP]]
    assert list(loop[0]) == list(ml.LOOP_FIELDS) and loop[3]["lateness_ns"] == ctrl_rows[3][3]
    truth = [d for _, d, _ in topics[ml.TOPIC_TRUTH]]
    assert [[d[f] for f in TRUTH_FIELDS] for d in truth] == [list(r) for r in truth_rows]
    # /events is foxglove.Log (name SOURCE/KIND, message, timestamp, level); the reader gives the old columns
    ev = [d for _, d, _ in topics[ml.TOPIC_EVENTS]]
    assert {schema.name for _, _, schema in topics[ml.TOPIC_EVENTS]} == {"foxglove.Log"}
    assert any(e["name"] == "controller/state" and e["level"] == 2 for e in ev)
    assert any(e["name"] == "bus/estop" and e["level"] == 4 for e in ev)
    assert any(e["name"] == "bus/fault" and "bad CRC" in e["message"] for e in ev)
    assert all(set(e) == {"timestamp", "level", "message", "name", "file", "line"} for e in ev)
    back = ml.read_run(out, {ml.TOPIC_EVENTS}).table(ml.TOPIC_EVENTS)
    rows = list(zip(back["source"], back["kind"], back["text"], strict=True))
    assert ("bus", "estop") in {(s, k) for s, k, _ in rows} and len(rows) == len(ev)

    # schemas are valid JSON Schema and every message conforms; log_time never decreases in file order
    import jsonschema

    checked = set()
    for items in topics.values():
        for _, d, schema in items:
            doc = json.loads(schema.data)
            if schema.name not in checked:
                jsonschema.Draft202012Validator.check_schema(doc)
                checked.add(schema.name)
            jsonschema.validate(d, doc)
    with open(out, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert times == sorted(times)

    # the summary (finish() ran), header and metadata
    assert summary.statistics.message_count == sum(len(v) for v in topics.values())
    with open(out, "rb") as f:
        r = make_reader(f)
        assert r.get_header().library.startswith("bsm-hil recorder")
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    assert meta["dbc"]["sha256"] == hashlib.sha256(codec.DBC_PATH.read_bytes()).hexdigest()
    assert meta["dbc"]["file"] == codec.DBC_PATH.name and "text" not in meta["dbc"] and "path" not in meta["dbc"]
    with open(out, "rb") as f:  # the DBC is an attachment; every channel says where it comes from, with units
        r = make_reader(f)
        att = {a.name: a for a in r.iter_attachments()}
        channels = {c.topic: c.metadata for c in r.get_summary().channels.values()}
    assert att[codec.DBC_PATH.name].media_type == "text/plain"
    assert att[codec.DBC_PATH.name].data == codec.DBC_PATH.read_bytes()
    assert ml.read_run(out).attachments[codec.DBC_PATH.name].data == codec.DBC_PATH.read_bytes()
    assert channels[ml.TOPIC_STATE]["source"].startswith("controller")
    assert json.loads(channels[ml.TOPIC_STATE]["units"])["q1"] == "rad"
    assert json.loads(channels["/can/Torque"]["units"])["Torque1"] == "N.m"
    assert json.loads(meta["run"]["ks"]) == pytest.approx(list(paper.controller.ks))
    assert "controller:" in meta["config"]["text"] and meta["run"]["timing"] == "test"
    assert {"python", "python-can", "cantools", "mcap", "numpy"} <= set(meta["versions"])
    assert int(meta["clocks"]["realtime_minus_monotonic_ns_start"]) > 0
    assert json.loads(meta["recorder_stats"]["frames"]) == len(frames)

    # the fast columnar reader agrees with the mcap library
    log = ml.read_run(out)
    assert log.finished and not log.truncated
    assert {t: len(v) for t, v in topics.items()} == log.counts
    assert np.array_equal(log.table(ml.TOPIC_STATE)["lateness_ns"], [r[3] for r in ctrl_rows])


@needs_netns
def test_hil_run_records_every_frame_once(tmp_path):
    """`bsm-hil run` records OUT/run.mcap by default: frame counts match the nodes' own counters, decoded
    signals match the codec, /ctrl/state reproduces timeseries.csv, and the analysis agrees with metrics.json."""
    r = bsm("run", "--no-fail",
            "--bus", "udp-netns", "--timing", "lockstep", "--duration", "0.3", "--out", str(tmp_path),
            "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    topics, summary = read_all(tmp_path / "run.mcap")
    raw = [d for _, d, _ in topics[ml.TOPIC_RAW]]
    ids = [d["id"] for d in raw]
    assert ids.count(codec.ENCODER_ID) == hil["encoder_frames"]["sent"]
    assert ids.count(codec.TORQUE_ID) == hil["torque_frames"]["sent"]
    assert ids.count(codec.CTRL_STATUS_ID) == hil["status_frames"]["ctrl_sent"]
    assert ids.count(codec.EMU_STATUS_ID) == hil["status_frames"]["emu_sent"]
    assert ids.count(codec.ENABLE_ID) == hil["launcher_frames"]["enable"]
    assert ids.count(codec.ESTOP_ID) == hil["launcher_frames"]["estop"]
    assert len(raw) == sum(ids.count(i) for i in ml.CONTRACT_NAMES)  # nothing else on this bus
    # receive times are the kernel's ns (read from the udp socket by the recorder), not python-can's float
    # seconds converted, which land on multiples of 256 ns at today's epoch
    t_rx = np.array([d["t_rx_ns"] for d in raw], dtype=np.int64)
    assert (t_rx % 256 == 0).mean() < 0.05 and ml.read_run(tmp_path / "run.mcap").metadata["clocks"][
        "t_rx_ns_source"] == "kernel"
    # exactly once: every sender's rolling counter advances by one per frame, none repeated
    for fid, pos in ((codec.ENCODER_ID, 6), (codec.TORQUE_ID, 4), (codec.CTRL_STATUS_ID, 6),
                     (codec.EMU_STATUS_ID, 6)):
        c = np.array([d["bytes"][pos] for d in raw if d["id"] == fid])
        assert np.all((np.diff(c) & 0xFF) == 1), fid
    by_seq = {d["seq"]: d for d in raw}
    for topic in ("/can/Encoder", "/can/Torque", "/can/CtrlStatus", "/can/EmuStatus"):
        for _, d, _ in topics[topic]:
            fr = by_seq[d["seq"]]
            _, value = codec.DECODERS_CHECKED[fr["id"]](bytes(fr["bytes"]))
            assert d["valid"] and [d[k] for k in codec.FIELDS[fr["id"]]] == list(value)
    assert hil["recording"]["telemetry_dropped_by_senders"] == {"controller": 0, "emulator": 0}

    # /ctrl/state reproduces timeseries.csv on the ticks that ran the law
    log = ml.read_run(tmp_path / "run.mcap")
    st, tr = log.table(ml.TOPIC_STATE), log.table(ml.TOPIC_TRUTH)
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    sel = (st["sample_index"] >= 0) & np.isin(st["sample_index"], tr["index"])
    assert sel.sum() == len(ts) == hil["ticks_with_law"]
    for col in ("t", "dq1_hat", "dq2_hat", "s1", "s2", "tau1", "tau2", "qd1", "qd2"):
        np.testing.assert_allclose(st[col][sel], ts[col], rtol=2e-9, atol=1e-12, err_msg=col)

    # the analysis of the recording: margins as in metrics.json, no loss, no telemetry gap
    from tools.analysis import run_analysis

    rep = run_analysis([str(tmp_path / "run.mcap")], tmp_path / "analysis", plots=False)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for j in range(2):
        for key in ("margin_delta1", "margin_delta2", "margin_s", "margin_delta2_true", "margin_s_true"):
            assert rep["constraints"]["joints"][j][key] == pytest.approx(metrics["joints"][j][key], rel=1e-6), key
        tv = rep["torque"]["ctrl"][f"joint{j + 1}"]["total_variation"]
        assert tv == pytest.approx(metrics["joints"][j]["torque_total_variation"], rel=1e-6)
    assert rep["constraints"]["all_constraints_held"] == metrics["all_constraints_held"]
    assert all(d.get("lost", 0) == 0 and d.get("duplicate", 0) == 0 for d in rep["frames"]["per_id"].values())
    assert rep["telemetry"]["controller"]["lost_in_sequence"] == 0
    assert rep["telemetry"]["emulator"]["lost_in_sequence"] == 0


@needs_netns
def test_recording_and_controller_timing_printed(tmp_path):
    """The recorder must not change the controller's timing: print lateness with and without it (no assert
    on timing: this VM is noisy), and check --no-record leaves no file."""
    figures = {}
    for label, extra in (("with recorder", []), ("without recorder", ["--no-record"])):
        out = tmp_path / label.replace(" ", "_")
        r = bsm("run", "--no-fail",
                "--bus", "udp-netns", "--timing", "realtime", "--ctrl-hz", "1000", "--duration", "1.5",
                "--out", str(out), "--no-plots", "--quiet", *extra)
        assert r.returncode == 0, r.stdout + r.stderr
        hil = json.loads((out / "hil.json").read_text())
        figures[label] = (hil["wake_lateness_us"], hil["work_us"])
        assert (out / "run.mcap").exists() == (not extra)
    for label, (lat, work) in figures.items():
        print(f"{label}: wake-up lateness p50 {lat['p50']:.1f} p99 {lat['p99']:.1f} p99.9 {lat['p99.9']:.1f} "
              f"max {lat['max']:.1f} us; work p99 {work['p99']:.1f} us")


def _flooded_recorder(tmp_path: Path, name: str) -> tuple[subprocess.Popen, Path]:
    """`bsm-hil record` (receive + writer process, own process group) with its telemetry socket flooded."""
    path = sock_path(tmp_path, f"{name}.sock")
    out = tmp_path / f"{name}.mcap"
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--bus", f"virtual:{name}", "--telemetry",
                          path, "--out", str(out), "--chunk-size", "65536"], stdout=subprocess.PIPE, text=True,
                         cwd=ROOT, start_new_session=True)
    assert p.stdout.readline().strip() == "READY"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # blocking: flood as fast as the recorder takes it
    vals = tuple(float(i) for i in range(len(CTRL_FIELDS)))
    for i in range(20000):
        s.sendto(CTRL_STRUCT.pack(b"C", i + 1, *vals), path)
    s.close()
    deadline = time.monotonic() + 10
    while out.stat().st_size < 400_000 and time.monotonic() < deadline:
        time.sleep(0.05)
    return p, out


def test_kill9_leaves_a_file_readable_to_its_last_chunk_and_recover_fixes_it(tmp_path):
    p, out = _flooded_recorder(tmp_path, "k9")
    os.killpg(p.pid, signal.SIGKILL)  # the whole recorder, receive and writer process, mid-recording
    p.wait()
    # the mcap library's sequential reader gets every message up to the last complete chunk, then stops
    got = 0
    with open(out, "rb") as f, pytest.raises(McapError):
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            got += 1
    assert got > 1000
    log = ml.read_run(out)
    assert log.truncated and not log.finished and log.records == got
    # recover writes a valid file (summary, indexes) with exactly those messages
    r = bsm("recover", str(out), "-o", str(tmp_path / "fixed.mcap"))
    assert r.returncode == 0, r.stderr
    assert f"recovered {got} messages" in r.stdout
    with open(tmp_path / "fixed.mcap", "rb") as f:
        rd = make_reader(f)
        assert rd.get_summary().statistics.message_count == got
        assert sum(1 for _ in rd.iter_messages()) == got
        assert rd.get_header().library.startswith("bsm-hil recorder")
        assert "dbc" in {m.name for m in rd.iter_metadata()}
    fixed = ml.read_run(tmp_path / "fixed.mcap")
    assert fixed.finished and not fixed.truncated
    seq = fixed.table(ml.TOPIC_STATE)["seq"]
    assert np.array_equal(seq, np.arange(1, len(seq) + 1))  # a prefix of what was sent, in order


def test_kill9_of_the_receive_process_alone_still_finishes_the_file(tmp_path):
    p, out = _flooded_recorder(tmp_path, "k9r")
    p.kill()  # only the receive process: the writer sees its pipe close and finishes the file
    p.wait()
    deadline = time.monotonic() + 20
    while not ml.read_run(out).finished and time.monotonic() < deadline:
        time.sleep(0.1)
    log = ml.read_run(out)
    assert log.finished and not log.truncated and log.counts[ml.TOPIC_STATE] > 1000
    stats = {k: json.loads(v) for k, v in log.metadata["recorder_stats"].items()}
    assert "vanished" in stats["receive_process"]


def test_record_cli_finishes_the_file_on_sigterm_and_on_duration(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--bus", "virtual:t", "--out",
                          str(tmp_path / "a.mcap"), "--config", str(ROOT / "config" / "paper.yaml")],
                         stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "READY"
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=20) == 0
    r = bsm("record", "--bus", "virtual:t", "--out", str(tmp_path / "b.mcap"), "--duration", "0.2", "--quiet")
    assert r.returncode == 0, r.stderr
    for name in ("a.mcap", "b.mcap"):
        with open(tmp_path / name, "rb") as f:
            rd = make_reader(f)
            assert rd.get_summary() is not None  # finish() wrote the summary
            assert {"run", "dbc", "versions", "clocks", "recorder_stats"} <= {m.name for m in rd.iter_metadata()}
    r = bsm("record", "--bus", "carrier-pigeon", "--out", str(tmp_path / "c.mcap"))
    assert r.returncode == 2 and "unknown bus" in r.stderr


def test_recover_rejects_garbage_and_keeps_a_complete_file(tmp_path):
    from tools.recording.synth import Synthetic, write_synthetic_run

    write_synthetic_run(tmp_path / "ok.mcap", Synthetic(200))
    res = ml.recover(tmp_path / "ok.mcap", tmp_path / "ok2.mcap")
    assert res.complete and res.messages == ml.read_run(tmp_path / "ok.mcap").records
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    r = bsm("recover", str(tmp_path / "junk.mcap"))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr


@pytest.mark.guest
def test_socketcan_recording_in_the_vcan_guest(tmp_path):
    """On real SocketCAN (vcan0 on the host or in the User-Mode Linux guest: tests/socketcan_tier.py, docs/vcan.md)
    the recorder's own raw socket sees every frame of both nodes; skipped, with the reason, where neither exists."""
    from tests.socketcan_tier import tier

    if not tier().ok:
        pytest.skip(f"no SocketCAN vcan0: {tier().reason}")
    out = tmp_path / "run"
    r = tier().run([sys.executable, "-m", "tools.cli", "run", "--no-fail",
                    "--bus", "socketcan:vcan0", "--timing", "lockstep",
                    "--duration", "0.2", "--out", str(out), "--no-plots", "--quiet"],
                   cwd=ROOT, rw=[tmp_path], timeout=240, guest_timeout_s=150)
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((out / "hil.json").read_text())
    rec = hil["recording"]["frames_by_id"]
    assert rec["0x100"] == hil["encoder_frames"]["sent"] and rec["0x110"] == hil["torque_frames"]["sent"]
    assert rec["0x180"] == hil["status_frames"]["ctrl_sent"] and rec["0x190"] == hil["status_frames"]["emu_sent"]
    log = ml.read_run(out / "run.mcap")
    assert log.finished and log.counts[ml.TOPIC_STATE] == hil["recording"]["telemetry"]["ctrl"]
    # the recorder read its raw CAN socket itself: the kernel's ns receive times, every frame parsed
    assert log.metadata["clocks"]["t_rx_ns_source"] == "kernel" and "SocketCAN" in log.metadata["clocks"]["t_rx_ns"]
    t_rx = log.table(ml.TOPIC_RAW).columns["t_rx_ns"].astype(np.int64)
    assert (t_rx % 256 == 0).mean() < 0.05 and log.metadata["recorder_stats"]["bus_errors"] == "0"


def test_node_addressed_dbc_is_decoded_per_node():
    """ODrive CANSimple's DBC describes node 0 (id = node << 5 | cmd): with node ids, each node's frames get
    their own decoded topic; other frames stay raw only."""
    dbc = codec.DBC_PATH.with_name("odrive_cansimple.dbc")
    dec = ml.FrameDecoder(dbc, node_ids=(2, 3))
    data = codec_db(dbc).encode_message(0x00E, {"Input_Torque": 1.5})
    topics = dec.topics()
    assert topics[(3 << 5) | 0x00E][0] == "/can/Set_Input_Torque_node3"
    doc = json.loads(dec.decode((3 << 5) | 0x00E, data, 7))
    assert doc["valid"] and doc["seq"] == 7 and doc["Input_Torque"] == pytest.approx(1.5)
    assert dec.decode(0x00E, data, 8) is None  # node 0 is not one of ours


def codec_db(path: Path):  # noqa: ANN201 - a cantools database
    import cantools

    return cantools.database.load_file(str(path))


def test_the_writers_fast_paths_write_what_the_slow_ones_wrote():
    """The recorder's writer formats numbers with orjson and decodes ODrive frames with compiled decoders
    (benchmarks/bench_record_writer.py): the messages parse to the values json.dumps and cantools give, NaN and
    inf as null, integer fields as integers, a short frame marked invalid."""
    import random

    from tools.recording.format import _INT_FIELDS

    rng = random.Random(3)
    fmt = ml.NumericFormatter(ml.STATE_FIELDS)
    for special in (None, math.nan, math.inf, -math.inf):
        vals = [float(rng.randrange(1000)) for _ in ml.STATE_FIELDS]
        vals[5] = rng.uniform(-1, 1) * 1e-7
        if special is not None:
            vals[3] = vals[9] = special
        got = json.loads(fmt(tuple(vals)))
        for f, v in zip(ml.STATE_FIELDS, vals, strict=True):
            want = None if not math.isfinite(v) else int(v) if f in _INT_FIELDS else v
            assert got[f] == want and type(got[f]) is type(want), (f, got[f], v)
    dec = ml.FrameDecoder(codec.DBC_PATH.with_name("odrive_cansimple.dbc"), None, (2, 3))
    assert dec._fast  # every CANSimple message is compiled
    for fid in dec.names:
        for n in (8, 8, 8, 2):
            data = rng.randbytes(n)
            fast = json.loads(dec.decode(fid, data, 7))
            compiled, dec._fast = dec._fast, {}
            slow = json.loads(dec.decode(fid, data, 7))
            dec._fast = compiled
            assert fast.keys() == slow.keys() and all(
                fast[k] == slow[k] and type(fast[k]) is type(slow[k]) for k in slow), (fid, data, fast, slow)
