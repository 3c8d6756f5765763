"""N-joint arms over the drive profiles, one node per joint (issue 24 item 4): ODrive CAN Simple (config/arm/
puma-odrive.yaml, 3 axes) and CiA 402 (config/arm/ur5-cia402.yaml, 6 nodes), driven by firmware_py.arm_drive_node
against plant_emulator.lockstep_n / .realtime_n. Lockstep is bit-identical to `bsm-hil sim`; the bus load is
refused before anything starts; a node that never enables is named in one line."""

from __future__ import annotations

import json
import threading
import time
import types
import uuid

import numpy as np
import pytest
import yaml

from tests.helpers import CONFIG
from tests.test_arm_bus import bsm, lockstep_and_sim, needs_netns

pytest.importorskip("pinocchio")
ARM = CONFIG / "arm"


@needs_netns
@pytest.mark.integration
@pytest.mark.parametrize("name,n,profile", [("puma-odrive", 3, "odrive-cansimple"), ("ur5-cia402", 6, "cia402")])
def test_lockstep_over_one_drive_node_per_joint_is_bit_identical_to_the_sim(tmp_path, name, n, profile):
    over_bus, in_process = lockstep_and_sim(tmp_path, name, n, 0.2, 2)
    assert over_bus.shape == in_process.shape == (101, 1 + 6 * n)
    assert np.array_equal(over_bus, in_process)  # bit for bit, every column, every tick
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["profile"].startswith(profile) and hil["verdict"] == "HELD"
    c = hil["controller"]
    assert c["fault"] is None and c["lost"] == 0 and c["nodes"] == list(range(2, 2 + n))
    texts = [t for _, t in c["events"]]
    nodes = ", ".join(str(i) for i in range(2, 2 + n))
    if profile == "cia402":
        assert any(t.startswith(f"cia402: start-up over SDO on nodes {nodes}") for t in texts)
        assert f"cia402: OPERATION ENABLED in CST on nodes {nodes}" in texts
        assert c["drive_io"]["drive_state"] == ["OPERATION ENABLED"] * n
    else:
        assert f"odrive: heartbeats show CLOSED_LOOP_CONTROL on nodes {nodes}" in texts
    assert any("shut-down (disable)" in t for t in texts)  # the launcher's Disable: zero torque, drives off


@pytest.mark.parametrize("name,load", [("puma-odrive", "81%"), ("ur5-cia402", "133%")])
def test_a_rate_the_drive_bus_cannot_carry_is_refused_in_one_line_with_the_ways_out(tmp_path, name, load):
    r = bsm("run", "--config", str(ARM / f"{name}.yaml"), "--timing", "realtime", "--ctrl-hz", "1000",
            "--bus", "udp-netns", "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and not (tmp_path / "out").exists()
    line = r.stderr.strip().splitlines()[-1]
    assert len(r.stderr.strip().splitlines()) == 1 and f"{load} of the 1 Mbit/s CAN bus" in line
    assert "ways out: a lower controller.rate_hz" in line and "a second bus" in line


@pytest.mark.parametrize("ids,why", [([2, 3, 3], "bus.node_ids: every joint needs its own node id"),
                                     ([2, 3], "bus.node_ids: one entry per joint, 3 (got 2)"),
                                     ([2, 3, 64], "bus.node_ids"),
                                     ([2, 1, 4], "bus.node_ids[1]: must be in [2, ")])
def test_node_ids_are_validated_in_one_line_naming_the_field(tmp_path, ids, why):
    from hil_contracts.scenario import load_scenario
    from hil_contracts.schema import ConfigError

    raw = yaml.safe_load((ARM / "puma-odrive.yaml").read_text())
    raw["model"]["urdf"] = str(ARM / raw["model"]["urdf"])
    raw["bus"]["node_ids"] = ids
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError) as e:
        load_scenario(path)
    assert why in str(e.value) and "\n" not in str(e.value)


class _Decoupled:
    """n unit inertias without gravity: the emulator's arm when only the bus is under test (no plant runs)."""

    def __init__(self, n: int) -> None:
        self.n, self.joint_names = n, tuple(f"j{i}" for i in range(n))

    def accel(self, q, dq, r):  # noqa: ANN001, ANN201, ARG002
        return list(r)

    def accel_array(self, q, dq, r):  # noqa: ANN001, ANN201, ARG002
        return np.asarray(r, dtype=float)


@pytest.mark.integration
@pytest.mark.parametrize("name,j,want", [
    ("ur5-cia402", 3, "cia402: not OPERATION ENABLED 1 s after start-up: node 5 SWITCH ON DISABLED"),
    ("puma-odrive", 1, "odrive: not in closed loop 1 s after start-up: node 3 IDLE")])
def test_a_node_that_never_enables_is_named_in_one_line(tmp_path, capsys, monkeypatch, name, j, want):
    """The controller (firmware_py.arm_drive_node) against the emulated nodes (plant_emulator.realtime_n), both in
    threads on a virtual bus: node j ignores every command (CiA 402: its controlwords; ODrive: every frame to its axis),
    so it never enables; the start-up timeout faults the controller in one line naming that node alone."""
    import can

    from can_dbc import codec
    from firmware_py import arm_drive_node
    from hil_contracts.scenario import load_scenario
    from plant_emulator.realtime_n import RealtimeN

    monkeypatch.setattr("firmware_py.cia402_drives.SDO_TIMEOUT_S", 5.0)  # one GIL for both sides: no SDO timeout
    sc = load_scenario(ARM / f"{name}.yaml")
    done = threading.Event()
    stop = types.SimpleNamespace(flag=False)
    channel = f"never-enables-{uuid.uuid4().hex[:8]}"
    ctl_bus, emu_bus, operator = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    try:
        emu = RealtimeN(sc, emu_bus, arm=_Decoupled(sc.n))
        if sc.bus.profile == "cia402":
            emu.profile.nodes[j].controlwords_ignored = True  # its state machine never moves
            for node in emu.profile.nodes:  # the two threads share one GIL: a gap there is not a lost master
                node.sync_loss_cycles = 1000
                node.master_watch = False  # (the SYNC and master-heartbeat watches are tests/test_cia402.py's)
        else:
            prof = emu.profile  # its frames reach no axis (counted unknown): it stays IDLE
            prof._axis_of = {fid: hit for fid, hit in prof._axis_of.items() if hit[0] != j}
            for ax in prof.axes:  # the two threads share one GIL: a 20 ms gap in the feed is not a lost controller
                ax.watchdog_s = 10.0  # (once in ~6 runs the armed axes' watchdogs expired and were named too)
        th_e = threading.Thread(target=emu.run_realtime, args=(done.is_set,), daemon=True)
        th_e.start()
        args = types.SimpleNamespace(timing="realtime", dry_run=False, out=str(tmp_path))
        th_c = threading.Thread(target=arm_drive_node.run, args=(args, sc, ctl_bus, stop, []), daemon=True)
        th_c.start()
        time.sleep(0.1)
        operator.send(can.Message(arbitration_id=codec.ENABLE_ID, data=codec.encode_enable(codec.REQUEST_ENABLE, 0),
                                  is_extended_id=False))
        err, t_end = "", time.monotonic() + 60.0
        while "firmware_py.arm_node: " not in err and time.monotonic() < t_end and th_c.is_alive():
            time.sleep(0.05)
            err += capsys.readouterr().err
        stop.flag = True
        done.set()
        th_c.join(10.0)
        th_e.join(10.0)
    finally:
        for b in (emu_bus, operator):
            b.shutdown()
    lines = [ln for ln in err.splitlines() if ln.startswith("firmware_py.arm_node: ")]
    assert len(lines) == 1, err
    assert want in lines[0]
    others = [f"node {i} " for i in sc.bus.node_ids if i != sc.bus.node_ids[j]]
    assert not any(o in lines[0] for o in others), lines[0]  # the one that never enabled, not the others
    info = json.loads((tmp_path / "controller.json").read_text())
    assert info["fault"] == lines[0].removeprefix("firmware_py.arm_node: ") and info["torque_sent"] == 0


@needs_netns
@pytest.mark.integration
def test_realtime_smoke_over_three_odrive_axes(tmp_path):
    """One short realtime run, asserting only what a host stall cannot flip: it ran, frames flowed both ways,
    both logs were finalised and the verdict was judged (the verdict itself: docs/arm.md's measured runs)."""
    r = bsm("run", "--no-fail", "--config", str(ARM / "puma-odrive.yaml"), "--bus", "udp-netns", "--timing",
            "realtime", "--duration", "1.0", "--out", str(tmp_path), "--no-plots", "--quiet")
    ctl = tmp_path / "controller" / "controller.json"
    fault = json.loads(ctl.read_text())["fault"] if ctl.exists() else None
    if r.returncode != 0 and fault and "after start-up" in fault:  # the heartbeats did not come in 1 s
        pytest.xfail(f"a host stall at start-up (the drives' heartbeats late beyond startup_timeout_s): {fault}")
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    c, e = hil["controller"], hil["emulator"]
    assert hil["timing"] == "realtime" and hil["verdict"] in ("HELD", "NOT HELD")
    assert e["samples_sent"] > 0 and c["counters"]["encoder_ok"] >= 3  # estimates in, at the controller
    assert c["torque_sent"] > 0 and e["counters"]["torque_ok"] > 0    # torques in, at the drives
    assert any("heartbeats show CLOSED_LOOP_CONTROL on nodes 2, 3, 4" in t for _, t in c["events"])
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "timeseries.csv").exists()


@needs_netns
@pytest.mark.parametrize("name,n,velocity", [("puma-odrive", 3, True), ("ur5-cia402", 6, False)])
def test_analyze_of_a_drive_bus_arm_recording_reports_every_joint_from_its_nodes_frames(tmp_path, name, n, velocity):
    """An arm over ODrive / CiA 402 nodes is recorded raw (every frame on /can/rx, its bus and units in the "arm"
    record); analyze decodes each node's frames into samples and answers per tick and reports every joint. In
    lockstep the bus carries what the law computed and the truth's encoder counts, so the per-joint figures are
    checked against the run's own logs: the torque peaks equal metrics.json's, D1 = q - q* from the bus equals the
    controller's own (its log's s - (q'-hat - q*'), over rho), and over ODrive |D2|/Kb2 from the drive's velocity
    estimate equals the true one but for f32 rounding."""
    from mcap.reader import make_reader

    from hil_contracts.scenario import load_scenario
    from tools.analysis.arm import arm_report
    from tools.analysis.load import load

    out = tmp_path / "run"
    r = bsm("run", "--config", str(ARM / f"{name}.yaml"), "--timing", "lockstep", "--duration", "0.1",
            "--out", str(out), "--no-plots")
    assert r.returncode == 0, r.stdout + r.stderr
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}
    assert json.loads(meta["arm"]["bus"])["node_ids"] == list(range(2, 2 + n))
    for j in load_scenario(ARM / f"{name}.yaml").joints:  # each node's frames decoded per joint (the live view's)
        assert counts[f"/can/{'Estimates' if velocity else 'TPDO1'}_{j.name}"] >= 51, counts
    a = bsm("analyze", str(out / "run.mcap"), "--out", str(tmp_path / "an"), *([] if velocity else ["--no-plots"]))
    assert a.returncode == 0, a.stdout + a.stderr
    rep = json.loads((tmp_path / "an" / "report.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())["joints"]
    c, ch = rep["constraints"], rep["latency_chain"]
    log = np.load(out / "controller" / "controller.npy")  # k, q*, q'-hat, s, tau per joint, fault, work
    assert ch["ticks_answered"] >= len(log) >= 51 and ch["samples_unanswered"] == 0  # (ODrive: one more sent)
    assert rep["arm"]["nodes"] == dict(zip(rep["arm"]["joints"], range(2, 2 + n), strict=True))
    assert (c["all_held"] if velocity else c["all_delta1_held"]) is True
    series: dict = {}
    arm_report(load(str(out / "run.mcap")), 1e6, series)  # the same analysis, its per-tick series
    k = log[:, 0].astype(int)
    assert np.array_equal(series["t_s"][: len(k)] * 500.0, k)  # sample k of the bus is the law's row k
    t = k / 500.0
    for i, (j, m, jp) in enumerate(zip(c["joints"], metrics, load_scenario(ARM / f"{name}.yaml").joints, strict=True)):
        assert j["torque_peak"] == pytest.approx(m["peak_torque"], abs=1e-9)
        assert np.allclose(series["tau_ratio"][: len(k), i] * jp.torque_limit, np.abs(log[:, 1 + 3 * n + i]),
                           rtol=0, atol=1e-9)  # every tick's torque on the bus is the law's
        dref = jp.ref_amp * jp.ref_omega * np.cos(jp.ref_omega * t + jp.ref_phase)
        d1 = (log[:, 1 + 2 * n + i] - (log[:, 1 + n + i] - dref)) / jp.rho  # the controller's own D1
        assert np.allclose(series["d1_ratio"][: len(k), i] * jp.kb1, np.abs(d1), rtol=0, atol=1e-9)
        if velocity:
            assert j["margin_delta2"] == pytest.approx(m["margin_delta2_true"], rel=1e-5)
        else:
            assert "margin_delta2" not in j
    assert c["from_run_logs"]["all_constraints_held"] is True  # the run's metrics.json beside the file
    assert ("odrive" if velocity else "cia402") in rep and rep["bus_load"]["bits_per_period"] > 0
    assert sum(f"(node {i})" in a.stdout for i in range(2, 2 + n)) == n  # one summary line per joint
    if velocity:  # (the figures and the export once: the same code for both profiles)
        assert {p.name for p in (tmp_path / "an").iterdir()} >= {"report.html", "arm_joints_bus.png"}
        e = bsm("export", str(out / "run.mcap"), "--format", "log", "-o", str(tmp_path / "bus.log"))
        assert e.returncode == 0 and (tmp_path / "bus.log").read_text().count("\n") > 100, e.stderr
