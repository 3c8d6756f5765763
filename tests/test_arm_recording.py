"""An N-joint arm run's recording (run.mcap) and its analysis: the arm frames decoded per joint, read back strictly
with the mcap library, equal to the run's own logs to the codec's resolution; `bsm-hil analyze` per joint.

Lockstep runs only (deterministic: the values compared are the processes' own, whatever the host's timing)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from can_dbc import arm_frames

pytest.importorskip("pinocchio")
from tests.test_arm_bus import ARM, NETNS_OK, NETNS_WHY, bsm, needs_netns  # noqa: E402 - the arm runs' helpers


def _info(name: str, fd: bool):  # noqa: ANN202
    from hil_contracts.scenario import load_scenario
    from tools.recording.arm_decoder import ArmInfo, arm_metadata

    return ArmInfo(arm_metadata(load_scenario(ARM / f"{name}.yaml"), fd))


@pytest.mark.parametrize("name,fd", [("puma560-3dof-1k", False), ("ur5-1k", True)])
def test_every_arm_message_matches_its_schema_and_a_bad_frame_is_marked_invalid(name, fd):
    """In-process: the schema of each message is derived from the layout, and a decode gives exactly its fields."""
    from tools.recording.arm_decoder import ArmFrameDecoder

    info = _info(name, fd)
    dec = ArmFrameDecoder(info)
    topics = dec.topics()
    counts = [1000 * (j + 1) - 3000 for j in range(info.n)]
    tau = [0.5 * (j + 1) for j in range(info.n)]
    frames = (info.layout.encode_samples(counts, 7)
              + info.layout.encode_torques(tau, info.torque_lsb, 9, 7, arm_frames.FLAG_ENABLED))
    assert {fid for fid, _ in frames} == set(dec.kinds)
    seen = {}
    for fid, data in frames:
        doc = json.loads(dec.decode(fid, data, 1))
        schema = topics[fid][1]
        assert set(doc) == set(schema["properties"]) and doc["valid"] is True
        seen.update({k: v for k, v in doc.items() if k.startswith(("Counts_", "Torque_", "q_"))})
        bad = bytearray(data)
        bad[0] ^= 0x01
        assert json.loads(dec.decode(fid, bytes(bad), 2)) == {"seq": 2, "valid": False, "crc_ok": False}
        assert json.loads(dec.decode(fid, data[:-1], 3))["valid"] is False  # a wrong length
    for j, name_j in enumerate(info.joints):  # every joint once, in its own field, none for a group's padding
        assert seen[f"Counts_{name_j}"] == counts[j]
        assert seen[f"q_{name_j}"] == counts[j] * 2 * math.pi / info.encoder_cpr
        assert abs(seen[f"Torque_{name_j}"] - tau[j]) <= info.torque_lsb / 2
    assert len([k for k in seen if k.startswith("Counts_")]) == info.n


@pytest.fixture(scope="module", params=[("puma560-3dof-1k", False), ("ur5-1k", True)],
                ids=["3dof-groups", "6dof-canfd"])
def arm_run(request, tmp_path_factory):  # noqa: ANN001, ANN201
    if not NETNS_OK:
        pytest.skip(f"no private network namespace here: {NETNS_WHY}")
    name, fd = request.param
    out = tmp_path_factory.mktemp(name)
    r = bsm("run", "--config", str(ARM / f"{name}.yaml"), "--bus", "udp-netns", "--timing", "lockstep",
            "--duration", "0.3", "--seed", "5", "--out", str(out), "--no-plots", "--quiet",
            *(["--can-fd"] if fd else []))
    assert r.returncode == 0, r.stdout + r.stderr
    return name, fd, out


def _read_strict(path):  # noqa: ANN001, ANN202
    """Every message through the mcap library's reader with CRC checks, each JSON-decoded and validated against
    its channel's schema."""
    import jsonschema
    from mcap.reader import make_reader

    by_topic: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        schemas = {}
        for schema, channel, msg in r.iter_messages(log_time_order=False):
            if schema.id not in schemas:  # one validator per schema (jsonschema.validate per message: ~10x slower)
                doc = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(doc)
                schemas[schema.id] = jsonschema.Draft202012Validator(doc)
            doc = json.loads(msg.data)
            schemas[schema.id].validate(doc)
            by_topic.setdefault(channel.topic, []).append(doc)
        count = r.get_summary().statistics.message_count
    assert count == sum(len(v) for v in by_topic.values())
    return by_topic, meta


@needs_netns
def test_an_arm_lockstep_run_records_every_joint_equal_to_its_own_logs(arm_run):
    name, fd, out = arm_run
    info = _info(name, fd)
    n = info.n
    topics, meta = _read_strict(out / "run.mcap")
    assert json.loads(meta["arm"]["joints"]) == info.joints
    ctl = np.load(out / "controller" / "controller.npy")
    emu = np.load(out / "emulator" / "emulator.npy")
    per_tick = 2 * info.layout.parts()
    assert len(topics["/can/rx"]) == per_tick * len(emu) + 2  # every frame raw: the groups, Enable and Disable
    enc = {m: topics[f"/can/{m}"] for m in (["EncoderFD"] if fd else [f"EncoderGroup{g}" for g in range(2)])}
    trq = {m: topics[f"/can/{m}"] for m in (["TorqueFD"] if fd else [f"TorqueGroup{g}" for g in range(2)])}
    q_bus = np.full((len(emu), n), np.nan)
    tau_bus = np.full((len(ctl), n), np.nan)
    for docs in enc.values():
        for k, d in enumerate(docs):  # lockstep: one sample per tick, in order (its counter is k mod 256)
            assert d["valid"] and d["SampleCounter"] == k & 0xFF
            for j, jn in enumerate(info.joints):
                if f"q_{jn}" in d:
                    assert d[f"q_{jn}"] == d[f"Counts_{jn}"] * info.rad_per_count
                    q_bus[k, j] = d[f"q_{jn}"]
    for docs in trq.values():
        for k, d in enumerate(docs):
            assert d["valid"] and d["EncoderEcho"] == k & 0xFF and d["Enabled"] == 1
            for j, jn in enumerate(info.joints):
                if f"Torque_{jn}" in d:
                    tau_bus[k, j] = d[f"Torque_{jn}"]
    assert not np.isnan(q_bus).any() and not np.isnan(tau_bus).any()  # every joint, every tick
    # the position: emulator.npy (t, q, dq, tau) holds the truth at the tick k T, the encoder sampled it delay_up
    # (+- jitter) earlier: within one count plus the sample's age x the joint's speed (a tick off is ~4x that);
    # the torque the controller logged (controller.npy: k, q*, q'-hat, s, tau, ...) within half the bus' LSB
    from hil_contracts.scenario import load_scenario

    sens = load_scenario(ARM / f"{name}.yaml").sensors
    q_true, dq_true = emu[:, 1: 1 + n], emu[:, 1 + n: 1 + 2 * n]
    bound = info.rad_per_count + np.max(np.abs(dq_true), axis=0) * (sens.delay_up_s + sens.jitter_s) + 1e-12
    assert np.all(np.abs(q_bus - q_true) <= bound)
    assert np.any(np.abs(q_bus[1:] - q_true[:-1]) > bound)  # (the comparison sees a sample one tick off)
    assert np.max(np.abs(tau_bus - ctl[:, 1 + 3 * n: 1 + 4 * n])) <= info.torque_lsb / 2 + 1e-12


def _analyze(capsys, *argv: str, plots: bool = False) -> tuple[int, str, str]:  # noqa: ANN001
    """`bsm-hil analyze` in-process (its entry point; no interpreter start per call)."""
    from tools.analysis.run import main

    rc = main([*argv, *([] if plots else ["--no-plots"])])
    got = capsys.readouterr()
    return rc, got.out, got.err


def _first_chunk_end(path) -> int:  # noqa: ANN001
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        ci = min(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return ci.chunk_start_offset + ci.chunk_length


@needs_netns
def test_analyze_of_an_arm_recording_names_every_joint_and_a_truncated_one_is_still_read(arm_run, tmp_path,
                                                                                         capsys):
    name, fd, out = arm_run
    info = _info(name, fd)
    rc, said, err = _analyze(capsys, str(out / "run.mcap"), "--out", str(tmp_path / "a"), plots=fd)
    assert rc == 0, err
    from tools.optional import plotting_missing

    if fd and plotting_missing() is None:  # (the figures once: matplotlib's import is most of their cost)
        page = (tmp_path / "a" / "report.html").read_text()
        for png in ("arm_joints_bus", "arm_latency_chain"):
            assert (tmp_path / "a" / f"{png}.png").stat().st_size > 0 and f"alt='{png}'" in page
    for jn in info.joints:
        assert f"  {jn}: " in said
    assert "lateness" not in said and "CRC fail" not in said  # no two-link section on an arm file
    rep = json.loads((tmp_path / "a" / "report.json").read_text())
    ticks = len(np.load(out / "emulator" / "emulator.npy"))
    assert [j["name"] for j in rep["constraints"]["joints"]] == info.joints
    assert rep["latency_chain"]["ticks_sampled"] == rep["latency_chain"]["ticks_answered"] == ticks
    groups = [d for d in rep["frames"]["per_id"].values() if "direction" in d]
    assert len(groups) == 2 * info.layout.parts() and all(
        d["count"] == ticks and d["lost"] == d["duplicate"] == d["out_of_window"] == d["crc_or_length_fail"] == 0
        for d in groups)
    assert all(j["samples"] == ticks and 0.0 < j["margin_delta1"] < 1.0 for j in rep["constraints"]["joints"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert rep["constraints"]["all_delta1_held"] == metrics["all_constraints_held"]
    if not fd:  # the groups' bits per period are the profile's own (Enable/Disable apart)
        assert abs(rep["bus_load"]["load_at_control_rate"] - info.layout.bus_load(info.rate_hz)) < 0.01
    # killed while writing: the first chunk and a cut record after it is analysed with a one-line warning; a file
    # cut inside its first chunk has nothing readable: refused in one line (exit 2), as the two-link file is
    data = (out / "run.mcap").read_bytes()
    for size, want in ((_first_chunk_end(out / "run.mcap") + 12, 0), (len(data) // 50, 2)):
        cut = tmp_path / f"cut{size}.mcap"
        cut.write_bytes(data[:size])
        rc, _, err = _analyze(capsys, str(cut), "--out", str(tmp_path / f"c{size}"))
        assert rc == want and len(err.strip().splitlines()) == 1 and "truncated" in err, err
        if want == 0:
            rep = json.loads((tmp_path / f"c{size}" / "report.json").read_text())
            assert rep["truncated"] and 0 < rep["latency_chain"]["ticks_sampled"] <= ticks


@needs_netns
def test_an_arm_run_with_no_record_writes_no_recording(tmp_path, capsys):
    r = bsm("run", "--config", str(ARM / "puma560-3dof-1k.yaml"), "--bus", "udp-netns", "--timing", "lockstep",
            "--duration", "0.05", "--out", str(tmp_path), "--no-plots", "--quiet", "--no-record")
    assert r.returncode == 0, r.stdout + r.stderr
    assert not (tmp_path / "run.mcap").exists() and (tmp_path / "hil.json").exists()
    assert json.loads((tmp_path / "hil.json").read_text())["recorder"] is None
    from tools.cli import main

    rc = main(["run", "--config", str(ARM / "puma560-3dof-1k.yaml"), "--timing", "lockstep", "--out",
               str(tmp_path / "l"), "--no-record", "--live"])  # the live view streams what the recorder writes
    assert rc == 2 and capsys.readouterr().err.strip().splitlines() == [
        "bsm-hil run: --live streams what the recorder writes: it cannot go with --no-record"]


@needs_netns
def test_live_view_of_an_arm_run_advertises_and_streams_per_joint_channels(tmp_path):
    """`run --live` of the 3-DOF arm in lockstep: a Foxglove WebSocket client sees one channel per frame group
    (their schemas naming the joints) and receives decoded group messages; then SIGINT ends the run, whose
    recording is still finished. Lockstep, and the run is stopped by the test: no outcome depends on the host's
    speed but the 60 s deadline."""
    import signal
    import subprocess
    import sys
    import time

    pytest.importorskip("foxglove")
    pytest.importorskip("websocket")
    from tests.helpers import ROOT, free_port, ws_collect, ws_connect

    info = _info("puma560-3dof-1k", False)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config",
                             str(ARM / "puma560-3dof-1k.yaml"), "--bus", "udp-netns", "--timing", "lockstep",
                             "--duration", "60", "--out", str(tmp_path), "--no-plots", "--quiet", "--live", "--port",
                             str(port)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        ws = ws_connect(port, deadline, ["foxglove.websocket.v1", "foxglove.sdk.v1"])
        channels, raw = ws_collect(ws, deadline, "/can/EncoderGroup1", 20, sub_id=7)
        ws.close()
    finally:
        proc.send_signal(signal.SIGINT)
        text = proc.communicate(timeout=120)[0]
    assert {"/can/rx", "/can/EncoderGroup0", "/can/EncoderGroup1", "/can/TorqueGroup0", "/can/TorqueGroup1"} \
        <= set(channels), (sorted(channels), text)
    assert "Torque_" + info.joints[2] in channels["/can/TorqueGroup1"]["schema"]
    got = [json.loads(m) for m in raw]
    assert len(got) == 20 and all(set(d) >= {"valid", f"q_{info.joints[2]}", "SampleCounter"} for d in got)
    assert "Counts_" + info.joints[0] not in got[0]  # group 1 carries the third joint only
    _read_strict(tmp_path / "run.mcap")  # stopped by SIGINT: the recording is finished all the same


@needs_netns
def test_an_arm_recording_exports_every_frame_and_is_not_compared_with_another(arm_run, tmp_path, capsys):
    import can

    from tools.cli import main

    name, fd, out = arm_run
    log = tmp_path / "run.log"
    assert main(["export", str(out / "run.mcap"), "--format", "log", "--out", str(log)]) == 0
    with can.LogReader(str(log)) as r:
        frames = list(r)
    topics, _ = _read_strict(out / "run.mcap")
    raw = topics["/can/rx"]
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in frames] == [
        (d["id"], bytes(d["bytes"]), d["is_fd"]) for d in raw]
    assert any(m.is_fd for m in frames) == fd
    capsys.readouterr()
    rc = main(["analyze", str(out / "run.mcap"), str(out / "run.mcap"), "--out", str(tmp_path / "a"), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "analysed on its own" in err[0]


def test_a_recording_whose_arm_description_is_broken_is_refused_in_one_line(tmp_path, capsys):
    """A hostile or damaged "arm" metadata record: exit 2, one line naming the record (never a traceback)."""
    from tools import recording as ml
    from tools.analysis.run import main

    path = tmp_path / "bad.mcap"
    sink = ml.McapSink(path, library="test")
    frames = ml.FrameTopics(sink)
    frames.write_fields(0x120, False, False, False, False, False, False, 8, bytes(8), 1_000_000_000, 1)
    sink.metadata("arm", {"joints": '["a", "b"]', "torque_lsb": "0.005", "encoder_cpr": "4096", "rate_hz": "1000",
                          "kb1": "[0.1]", "kb2": "[1, 1]", "ks": "[1, 1]", "torque_limit": "[1, 1]",
                          "reference": "[[0, 1, 0, 0], [0, 1, 0, 0]]"})
    sink.finish()
    rc = main([str(path), "--out", str(tmp_path / "a"), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "metadata arm" in err[0], err


def test_the_writer_logs_a_bad_arm_frame_as_a_bus_fault_event_and_decodes_the_good_one(tmp_path):
    """The recorder's writer process, in-process: an arm recording's frame of a bad CRC is an /events fault line
    naming its group (as a two-link frame's is) and {"valid": false} on its topic; a good one is decoded."""
    from hil_contracts.scenario import load_scenario
    from tools import recording as ml
    from tools.recording.arm_decoder import ArmFrameDecoder, arm_metadata
    from tools.recording.pipe import PIPE_FRAME
    from tools.recording.record_writer import RecordWriter

    meta = {"arm": arm_metadata(load_scenario(ARM / "puma560-3dof-1k.yaml"), False)}
    info = _info("puma560-3dof-1k", False)
    out = tmp_path / "w.mcap"
    w = RecordWriter(out, ArmFrameDecoder(info), "can0", ml.CHUNK_SIZE, meta)
    (fid, good), = info.layout.encode_samples([5, 6, 7], 0)[1:]
    bad = good[:3] + bytes((good[3] ^ 0x40,)) + good[4:]
    for i, data in enumerate((good, bad)):
        w._frame(PIPE_FRAME.pack(i, fid, 0, 8) + data, 1_000_000_000 + i)
    w.close(None)
    topics, _ = _read_strict(out)
    dec = topics["/can/EncoderGroup1"]
    assert dec[0]["valid"] and dec[0][f"Counts_{info.joints[2]}"] == 7 and dec[1] == {
        "seq": 2, "valid": False, "crc_ok": False}
    assert [e["message"] for e in topics["/events"] if e["name"] == "bus/fault"] == [
        "bad CRC or length on 0x121 EncoderGroup1"]


def test_analyze_counts_a_lost_and_a_corrupt_arm_frame_per_group(tmp_path, capsys):
    """A synthetic 3-DOF recording (the writer's own sink and topics, the arm decoder): 20 samples and answers,
    sample 5's group 1 lost on the bus, answer 9's group 0 corrupted. Counted per group; those two ticks are
    incomplete (no margin from a sample that is not whole, no torque from half an answer); every other tick is in
    the chain."""
    from hil_contracts.scenario import load_scenario
    from tools import recording as ml
    from tools.recording.arm_decoder import ArmFrameDecoder, arm_metadata

    meta = arm_metadata(load_scenario(ARM / "puma560-3dof-1k.yaml"), False)
    info = _info("puma560-3dof-1k", False)
    path = tmp_path / "syn.mcap"
    sink = ml.McapSink(path, library="test")
    sink.metadata("arm", meta)
    topics = ml.FrameTopics(sink, ArmFrameDecoder(info))
    t = 1_000_000_000
    for k in range(20):
        for fid, data in info.layout.encode_samples([k, -k, 2 * k], k):
            if not (k == 5 and fid == 0x121):
                t += 50_000
                topics.write_fields(fid, False, False, False, False, False, False, 8, data, t, t)
        for fid, data in info.layout.encode_torques([0.1, 0.2, 0.3], info.torque_lsb, k, k, 1):
            bad = k == 9 and fid == 0x130
            t += 100_000
            topics.write_fields(fid, False, False, False, False, False, False, 8, data[:7] + bytes((
                data[7] ^ 0xFF,)) if bad else data, t, t)
    sink.finish()
    from tools.analysis.run import main

    assert main([str(path), "--out", str(tmp_path / "a"), "--no-plots"]) == 0
    # (the corrupt frame is rejected, so its group's counter sequence misses it too: as the two-link check counts)
    assert "CRC/length rejected 1, counter steps lost 2, repeated 0" in capsys.readouterr().out
    rep = json.loads((tmp_path / "a" / "report.json").read_text())
    per = rep["frames"]["per_id"]
    assert (per["0x121"]["count"], per["0x121"]["lost"], per["0x120"]["lost"]) == (19, 1, 0)
    assert (per["0x130"]["crc_or_length_fail"], per["0x130"]["lost"], per["0x131"]["crc_or_length_fail"]) == (1, 1, 0)
    ch = rep["latency_chain"]
    assert (ch["ticks_sampled"], ch["ticks_answered"], ch["samples_unanswered"]) == (19, 18, 1)
    assert [j["samples"] for j in rep["constraints"]["joints"]] == [19, 19, 19]
    assert [j["answers"] for j in rep["constraints"]["joints"]] == [19, 19, 19]
