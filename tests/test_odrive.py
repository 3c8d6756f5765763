"""ODrive CAN Simple (0.6.x) profile: codec vs. the protocol and cantools, the firmware's drive
profile, the emulated axes (watchdog, errors), dry-run, and the full HIL loop on this profile."""

from __future__ import annotations

import itertools
import json
import math
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from can_dbc import codec
from can_dbc import odrive as od
from firmware_py.profiles import FAULT_DRIVE, OdriveBusIO
from firmware_py.runtime import ENABLED, FAULT, WAITING_ENCODER, Firmware, FirmwareConfig
from hil_contracts.scenario import ConfigError, load_scenario, parse_scenario
from plant_emulator.odrive_axis import OdriveAxis
from plant_emulator.process import OdriveEmulatorProcess
from tests.helpers import CONFIG, ROOT, firmware_on_virtual_bus, virtual_bus_pair
from tools.hil.netns import probe

NETNS_OK, NETNS_WHY = probe()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")
ODRIVE_CFG = CONFIG / "odrive-two-axis.yaml"
_chan = itertools.count()


@pytest.fixture(scope="module")
def osc():
    return load_scenario(ODRIVE_CFG)


# --- codec: byte vectors from the public protocol description ------------------------------------
def test_ids_are_node_shifted_by_5_plus_cmd():
    assert od.arb_id(0, od.SET_INPUT_TORQUE) == 0x00E
    assert od.arb_id(1, od.SET_INPUT_TORQUE) == 0x02E
    assert od.arb_id(2, od.HEARTBEAT) == 0x041
    assert od.arb_id(3, od.GET_ENCODER_ESTIMATES) == 0x069
    assert od.arb_id(0x3F, od.CLEAR_ERRORS) == 0x7F8  # the largest 11-bit id this protocol uses
    assert od.split_id(0x069) == (3, od.GET_ENCODER_ESTIMATES)


def test_byte_vectors():
    # DLC 8 as ODrive's DBC declares them (bytes 4..7 zero); received at 4 or 8 bytes
    assert od.encode_set_input_torque(1.0) == bytes.fromhex("0000803f00000000")
    assert od.encode_set_input_torque(-2.5) == bytes.fromhex("000020c000000000")
    assert od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL) == bytes.fromhex("0800000000000000")
    assert od.encode_set_axis_state(od.AXIS_STATE_IDLE) == bytes.fromhex("0100000000000000")
    for short in (bytes.fromhex("0000803f"), bytes.fromhex("0000803f00000000")):
        assert od.decode_set_input_torque(short) == 1.0
    assert od.decode_set_axis_state(bytes.fromhex("08000000")) == 8
    assert od.encode_get_error(od.ERROR_ESTOP_REQUESTED, od.ERROR_WATCHDOG_TIMER_EXPIRED) == \
        bytes.fromhex("0000000200000001")
    assert od.encode_address(5, 0x0102_0304_0506) == bytes.fromhex("0506050403020100")
    assert od.decode_address(od.encode_address(5, 0x0102_0304_0506)) == (5, 0x0102_0304_0506)
    assert od.remote(2, od.GET_ERROR) == (0x043, 8)
    assert od.encode_set_controller_mode(1, 1) == bytes.fromhex("0100000001000000")
    assert od.encode_clear_errors() == b"\x00" and od.encode_estop() == b""
    assert od.encode_encoder_estimates(1.0, -0.5) == bytes.fromhex("0000803f000000bf")
    assert od.decode_encoder_estimates(bytes.fromhex("0000803f000000bf")) == (1.0, -0.5)
    # Heartbeat 0.6.x: Axis_Error u32, Axis_State u8, Procedure_Result u8, Trajectory_Done bit 48
    hb = bytes.fromhex("0000000108000100")
    assert od.decode_heartbeat(hb) == (od.ERROR_WATCHDOG_TIMER_EXPIRED, 8, 0, True)
    assert od.encode_heartbeat(od.ERROR_WATCHDOG_TIMER_EXPIRED, 8, 0, True) == hb
    assert od.decode_heartbeat(b"\x00" * 7) is None and od.decode_encoder_estimates(b"\x00" * 4) is None
    assert od.error_names(od.ERROR_WATCHDOG_TIMER_EXPIRED | 0x4) == ["TIMING_ERROR", "WATCHDOG_TIMER_EXPIRED"]
    assert od.error_names(0x8000_0080) == ["0x80000080"]  # bits 0.6.x does not name


def test_dbc_loads_and_dumps_clean():
    r = subprocess.run([sys.executable, "-m", "cantools", "dump", str(od.DBC_PATH)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    db = od.load_database()
    names = {m.name: m.frame_id for m in db.messages}
    assert names == {"Get_Version": od.GET_VERSION, "Heartbeat": od.HEARTBEAT, "Estop": od.ESTOP,
                     "Get_Error": od.GET_ERROR, "Address": od.ADDRESS, "Set_Axis_State": od.SET_AXIS_STATE,
                     "Get_Encoder_Estimates": od.GET_ENCODER_ESTIMATES,
                     "Set_Controller_Mode": od.SET_CONTROLLER_MODE, "Set_Input_Pos": od.SET_INPUT_POS,
                     "Set_Input_Vel": od.SET_INPUT_VEL,
                     "Set_Input_Torque": od.SET_INPUT_TORQUE, "Set_Limits": od.SET_LIMITS, "Reboot": od.REBOOT,
                     "Get_Bus_Voltage_Current": od.GET_BUS_VOLTAGE_CURRENT, "Clear_Errors": od.CLEAR_ERRORS,
                     "Set_Absolute_Position": od.SET_ABSOLUTE_POSITION, "Get_Torques": od.GET_TORQUES}
    for m in db.messages:  # the DLC the codec sends is the DBC's
        assert m.length == od.DLC_OF.get(m.frame_id, od.DLC), m.name


def test_names_have_one_source_the_dbc_agrees_and_odrive_enums_h_agrees():
    """can_dbc/odrive.py's tables are the one source; the DBC's VAL_ tables must equal them, and they must equal
    ODrive's published 0.6.10 DBC's and ODrive's own enums (tests/data/odrive_enums.h, odriverobotics/ros_odrive)."""
    import re

    db = od.load_database()
    def choices(msg, sig):
        return {int(k): str(v) for k, v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}
    assert choices("Heartbeat", "Axis_State") == od.AXIS_STATE_NAMES == choices("Set_Axis_State",
                                                                                "Axis_Requested_State")
    assert choices("Heartbeat", "Procedure_Result") == od.PROCEDURE_RESULT_NAMES
    assert choices("Heartbeat", "Axis_Error") == od.ERROR_NAMES == choices("Get_Error", "Disarm_Reason") == \
        choices("Get_Error", "Active_Errors")
    assert choices("Set_Controller_Mode", "Control_Mode") == od.CONTROL_MODE_NAMES
    assert choices("Set_Controller_Mode", "Input_Mode") == od.INPUT_MODE_NAMES
    assert choices("Reboot", "Action") == od.REBOOT_ACTION_NAMES
    # ODrive's published 0.6.10 DBC (tests/data): the same tables on every message they share (NONE = 0 aside)
    import cantools

    pub = cantools.database.load_file(str(ROOT / "tests" / "data" / "odrive-cansimple-0.6.10.dbc"))
    for m in db.messages:
        ref = pub.get_message_by_frame_id(m.frame_id)
        for sig in m.signals:
            theirs = {int(k): str(v) for k, v in (ref.get_signal_by_name(sig.name).choices or {}).items()}
            ours = {int(k): str(v) for k, v in (sig.choices or {}).items()}
            assert {k: v for k, v in theirs.items() if not (k == 0 and v == "NONE")} == ours, (m.name, sig.name)
    text = (ROOT / "tests" / "data" / "odrive_enums.h").read_text()

    def enum(name, prefix):
        body = re.search(r"enum " + name + r" \{(.*?)\};", text, re.S).group(1)
        return {int(v, 0): k[len(prefix):] for k, v in re.findall(r"(\w+)\s*=\s*(0x[0-9A-Fa-f]+|\d+)", body)
                if int(v, 0) or prefix != "ODRIVE_ERROR_"}
    assert enum("ODriveAxisState", "AXIS_STATE_") == {k: v for k, v in od.AXIS_STATE_NAMES.items() if k != 5}
    assert enum("ODriveControlMode", "CONTROL_MODE_") == od.CONTROL_MODE_NAMES
    assert enum("ODriveInputMode", "INPUT_MODE_") == od.INPUT_MODE_NAMES
    assert enum("ODriveProcedureResult", "PROCEDURE_RESULT_") == od.PROCEDURE_RESULT_NAMES
    assert enum("ODriveError", "ODRIVE_ERROR_") == od.ERROR_NAMES and len(od.ERROR_NAMES) == 22


def test_codec_agrees_with_cantools():
    db = od.load_database()
    rng = np.random.default_rng(7)
    f32 = lambda x: struct.unpack("<f", struct.pack("<f", x))[0]  # noqa: E731
    for _ in range(200):
        tau, pos, vel = (f32(float(x)) for x in rng.normal(0, 50, 3))
        err, state, res = int(rng.integers(0, 2**32)), int(rng.integers(0, 256)), int(rng.integers(0, 256))
        done = bool(rng.integers(0, 2))
        m = db.get_message_by_name("Set_Input_Torque")
        assert m.encode({"Input_Torque": tau}) == od.encode_set_input_torque(tau)
        assert m.decode(od.encode_set_input_torque(tau))["Input_Torque"] == od.decode_set_input_torque(
            od.encode_set_input_torque(tau))
        m = db.get_message_by_name("Get_Encoder_Estimates")
        data = m.encode({"Pos_Estimate": pos, "Vel_Estimate": vel})
        assert data == od.encode_encoder_estimates(pos, vel)
        assert od.decode_encoder_estimates(data) == (pos, vel)
        m = db.get_message_by_name("Heartbeat")
        data = m.encode({"Axis_Error": err, "Axis_State": state, "Procedure_Result": res,
                         "Trajectory_Done_Flag": int(done)}, strict=False)
        assert data == od.encode_heartbeat(err, state, res, done)
        d = m.decode(data, decode_choices=False)
        assert (d["Axis_Error"], d["Axis_State"], d["Procedure_Result"], bool(d["Trajectory_Done_Flag"])) == \
            od.decode_heartbeat(data)
    for st in (1, 8):
        assert db.get_message_by_name("Set_Axis_State").encode({"Axis_Requested_State": st}) == \
            od.encode_set_axis_state(st)
    assert db.get_message_by_name("Set_Controller_Mode").encode({"Control_Mode": 1, "Input_Mode": 1}) == \
        od.encode_set_controller_mode(1, 1)
    assert db.get_message_by_name("Clear_Errors").encode({"Identify": 0}) == od.encode_clear_errors()
    assert db.get_message_by_name("Estop").encode({}) == od.encode_estop()
    m = db.get_message_by_name("Set_Input_Pos")  # Vel_FF / Torque_FF in int16 steps of 0.001
    data = m.encode({"Input_Pos": 1.25, "Vel_FF": -0.5, "Torque_FF": 0.125})
    assert data == od.encode_set_input_pos(1.25, -0.5, 0.125)
    assert od.decode_set_input_pos(data) == pytest.approx((1.25, -0.5, 0.125))
    assert od.decode_set_input_pos(data[:4]) is None


# --- config --------------------------------------------------------------------------------------
def test_config_profile_keys(osc):
    assert osc.bus.profile == "odrive-cansimple" and osc.bus.node_ids == (2, 3)
    assert load_scenario(CONFIG / "digital-1k.yaml").bus.profile == "bsm-hil"  # the default: unchanged
    raw = {"bus": {"profile": "odrive-cansimple", "node_ids": [1, 3]}}
    with pytest.raises(ConfigError, match=r"^bus\.node_ids\[0\]: must be in \[2, 62\] for odrive-cansimple.*0x020"):
        parse_scenario(raw)
    for bus, msg in (({"profile": "canopen"}, r"^bus\.profile: must be one of bsm-hil, odrive-cansimple"),
                     ({"node_ids": [4, 4]}, r"^bus\.node_ids: the two axes need different node ids"),
                     ({"profile": "odrive-cansimple", "node_ids": [4, 63]}, r"^bus\.node_ids\[1\]: must be in \[2, 62"),
                     ({"direction": [1, 2]}, r"^bus\.direction\[1\]: must be 1 or -1"),
                     ({"gear_ratio": [0, 1]}, r"^bus\.gear_ratio\[0\]: must be >= 0\.01"),
                     ({"watchdog": 1}, r"^bus\.watchdog: unknown key")):
        with pytest.raises(ConfigError, match=msg):
            parse_scenario({"bus": bus})


# --- the firmware's ODrive profile ---------------------------------------------------------------
@pytest.fixture
def orig(osc):
    with firmware_on_virtual_bus(osc.controller, osc.sensors.encoder_cpr, profile=osc.bus) as r:
        yield r


def _tx(bus: can.BusABC, fid: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def _estimates(bus, pos=(0.01, 0.02), axes=(0, 1), nodes=(2, 3)):
    for j in axes:
        _tx(bus, od.arb_id(nodes[j], od.GET_ENCODER_ESTIMATES), od.encode_encoder_estimates(pos[j], 0.0))


def _heartbeats(bus, state=od.AXIS_STATE_CLOSED_LOOP_CONTROL, err=(0, 0), nodes=(2, 3)):
    for j in range(2):
        _tx(bus, od.arb_id(nodes[j], od.HEARTBEAT), od.encode_heartbeat(err[j], state))


def _enable(fw, peer, step) -> None:
    """The operator's Enable, the drives' heartbeats in closed loop, a complete pair of estimates: ENABLED."""
    _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
    step()
    _heartbeats(peer)
    _estimates(peer)
    step()
    assert fw.state == ENABLED


def test_enable_frame_0x020_is_the_operators_and_startup_order(orig):
    fw, peer, step = orig
    assert isinstance(fw.io, OdriveBusIO)
    _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))  # what `bsm-hil run` sends
    out = step()
    assert fw.counters.enable == 1 and fw.counters.unknown_id == 0
    ids = [(m.arbitration_id, bytes(m.data)) for m in out]
    assert ids == [(0x058, b"\x00"), (0x078, b"\x00"),                                    # Clear_Errors
                   (0x047, od.encode_set_axis_state(8)), (0x067, od.encode_set_axis_state(8)),  # closed loop
                   (0x04B, od.encode_set_controller_mode(1, 1)), (0x06B, od.encode_set_controller_mode(1, 1))]
    # estimates alone do not enable: the heartbeats must show closed loop first
    _estimates(peer)
    out = step()
    assert fw.state == WAITING_ENCODER and not fw.io.ready
    assert [m.arbitration_id for m in out] == [0x04E, 0x06E]  # zero torque keeps the drives' watchdogs fed
    _heartbeats(peer)
    _estimates(peer, pos=(0.25, -0.5))
    out = step()
    assert fw.state == ENABLED and fw.io.ready
    assert fw.io.q() == pytest.approx((0.25 * 2 * math.pi, -0.5 * 2 * math.pi))
    assert [m.arbitration_id for m in out] == [0x04E, 0x06E]
    # disable: zero torque, then IDLE
    _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1))
    out = step()
    assert fw.state == WAITING_ENCODER
    assert [(m.arbitration_id, bytes(m.data)) for m in out][:4] == [
        (0x04E, od.encode_set_input_torque(0.0)), (0x06E, od.encode_set_input_torque(0.0)),
        (0x047, od.encode_set_axis_state(1)), (0x067, od.encode_set_axis_state(1))]
    texts = [e[1] for e in fw.events]
    assert any("start-up sent" in t for t in texts) and any("shut-down (disable)" in t for t in texts)


def test_fresh_sample_needs_both_axes(orig):
    fw, peer, step = orig
    _enable(fw, peer, step)
    _estimates(peer, axes=(0,))     # only axis 0 this tick: a miss, no torque
    assert step() == [] and fw.counters.misses == 1
    _estimates(peer, axes=(1,))     # the pair completes: fresh again
    assert len(step()) == 2 and fw.missed_in_row == 0
    _estimates(peer, axes=(0,))
    step()
    step()                          # two ticks without a complete pair: FAULT, drives shut down
    assert fw.state == FAULT


def test_axis_error_in_a_heartbeat_faults_and_idles(orig):
    fw, peer, step = orig
    _enable(fw, peer, step)
    _heartbeats(peer, state=od.AXIS_STATE_IDLE, err=(od.ERROR_WATCHDOG_TIMER_EXPIRED, 0))
    _estimates(peer)
    out = step()
    assert fw.state == FAULT and fw.fault_bits & FAULT_DRIVE
    assert (0x047, od.encode_set_axis_state(1)) in [(m.arbitration_id, bytes(m.data)) for m in out]
    assert any("WATCHDOG_TIMER_EXPIRED" in e[1] for e in fw.events)
    # the operator's CLEAR_FAULT_AND_ENABLE re-runs the start-up, which clears the drives' errors
    _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_CLEAR_FAULT_AND_ENABLE, 1))
    out = step()
    assert fw.state == WAITING_ENCODER and [m.arbitration_id for m in out][:2] == [0x058, 0x078]
    _heartbeats(peer)
    _estimates(peer)
    step()
    assert fw.state == ENABLED


def test_estop_frame_forwards_odrive_estop(orig):
    fw, peer, step = orig
    _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
    step()
    _tx(peer, codec.ESTOP_ID, codec.encode_estop(codec.SOURCE_LAUNCHER, 1, 0))
    out = step()
    assert [m.arbitration_id for m in out][:2] == [0x042, 0x062]  # Estop to both axes first


def test_dry_run_never_transmits(osc):
    ch = f"od-dry-{next(_chan)}"
    fw_bus, feeder, spy = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    try:
        fw = Firmware(osc.controller, osc.sensors.encoder_cpr, fw_bus, FirmwareConfig(), profile=osc.bus,
                      dry_run=True)
        for k in range(300):  # past the plausibility monitor's settle time (0.1 s)
            _estimates(feeder, pos=(0.0048 + 1e-4 * k, 0.0024 + 1e-4 * k))
            fw.io.drain()
            fw.tick(time.monotonic_ns(), 0, fw.io.rx_time)
        # nothing is sent, so the arm cannot follow the torque: the model residual is logged, never a fault
        assert fw.state == ENABLED and fw.logged == 300, fw.events
        assert max(fw.monitor.st.residual_max) > min(fw.monitor.lim)
        heard = []
        while (m := spy.recv(0.0)) is not None:
            heard.append(m.arbitration_id)
        assert set(heard) == {0x049, 0x069}  # only the feeder's frames: nothing from the firmware
        assert fw.bus.would_send == 600 and set(fw.bus.last) == {0x04E, 0x06E}
        tau = fw.tick_rows()[:, 15:17]
        assert np.all(np.isfinite(tau)) and np.any(tau != 0.0)  # the law ran; its torque is logged
    finally:
        for b in (fw_bus, feeder, spy):
            b.shutdown()


# --- the emulated drive -----------------------------------------------------------------------------
def test_emulated_axis_watchdog_and_errors():
    ax = OdriveAxis(2, watchdog_s=0.02)
    assert ax.on_frame(od.SET_AXIS_STATE, od.encode_set_axis_state(8), now=0.0) is not None
    ax.on_frame(od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(1, 1), now=0.0)
    ax.on_frame(od.SET_INPUT_TORQUE, od.encode_set_input_torque(1.5), now=0.001)
    assert ax.closed_loop and ax.torque() == 1.5
    assert ax.check_watchdog(0.015) is None
    assert "WATCHDOG_TIMER_EXPIRED" in ax.check_watchdog(0.030)     # torque stopped: watchdog
    assert ax.state == od.AXIS_STATE_IDLE and ax.error == od.ERROR_WATCHDOG_TIMER_EXPIRED and ax.torque() == 0.0
    assert od.decode_heartbeat(ax.heartbeat())[:2] == (od.ERROR_WATCHDOG_TIMER_EXPIRED, od.AXIS_STATE_IDLE)
    assert "refused" in ax.on_frame(od.SET_AXIS_STATE, od.encode_set_axis_state(8), now=0.04)
    assert not ax.closed_loop
    assert "cleared" in ax.on_frame(od.CLEAR_ERRORS, od.encode_clear_errors(), now=0.05)
    ax.on_frame(od.SET_AXIS_STATE, od.encode_set_axis_state(8), now=0.05)
    ax.on_frame(od.SET_INPUT_TORQUE, od.encode_set_input_torque(-0.5), now=0.051)
    assert ax.closed_loop and ax.error == 0 and ax.torque() == -0.5
    ax.on_frame(od.ESTOP, b"", now=0.06)
    assert not ax.closed_loop and ax.error & od.ERROR_ESTOP_REQUESTED and ax.torque() == 0.0


def test_emulator_process_watchdog_reports_in_heartbeats(osc):
    with virtual_bus_pair("od-emu") as (emu_bus, host):
        emu = OdriveEmulatorProcess(osc, emu_bus, max_rows=10)
        for n in (2, 3):
            _tx(host, od.arb_id(n, od.CLEAR_ERRORS), od.encode_clear_errors())
            _tx(host, od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(8))
            _tx(host, od.arb_id(n, od.SET_CONTROLLER_MODE), od.encode_set_controller_mode(1, 1))
            _tx(host, od.arb_id(n, od.SET_INPUT_TORQUE), od.encode_set_input_torque(2.0))
        while (m := emu_bus.recv(0.0)) is not None:
            emu.profile.handle(m, now=100.0)
        assert emu.profile.both_closed_loop() and emu.profile.joint_torques() == (2.0, 2.0)
        while host.recv(0.0) is not None:
            pass
        assert not emu.profile.check_watchdog(100.01, True)
        assert emu.profile.check_watchdog(100.05, True)           # no torque for > 20 ms: both axes trip
        assert emu.profile.joint_torques() == (0.0, 0.0) and emu.c.watchdog_trips == 2
        hbs = {}
        while (m := host.recv(0.0)) is not None:
            if m.arbitration_id & od.CMD_MASK == od.HEARTBEAT:
                hbs[m.arbitration_id >> 5] = od.decode_heartbeat(m.data)
        assert hbs[2][:2] == hbs[3][:2] == (od.ERROR_WATCHDOG_TIMER_EXPIRED, od.AXIS_STATE_IDLE)
        for n in (2, 3):                             # the controller's start-up brings them back
            _tx(host, od.arb_id(n, od.CLEAR_ERRORS), od.encode_clear_errors())
            _tx(host, od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(8))
        while (m := emu_bus.recv(0.0)) is not None:
            emu.profile.handle(m, now=100.1)
        assert emu.profile.both_closed_loop() and all(a.error == 0 for a in emu.profile.axes)
        assert any("watchdog expired" in e[1] for e in emu.events)


# --- the full loop on the ODrive profile ----------------------------------------------------------
def bsm(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@needs_netns
@pytest.mark.integration
def test_hil_lockstep_on_the_odrive_profile(tmp_path, osc):
    from tools.hil.launcher import join_logs
    from tools.sim.simulator import simulate

    r = bsm("run", "--no-fail",
            "--config", str(ODRIVE_CFG), "--bus", "udp-netns", "--timing", "lockstep", "--duration", "0.5",
            "--out", str(tmp_path), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["all_constraints_held"]
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["ticks_with_law"] == 501 and hil["controller"]["fault_bits"] == []
    e = hil["encoder_frames"]
    assert e["sent"] == e["accepted"] == 2 * 502 and e["controller_misses"] == 0
    ctrl_events = [t for _, t in json.loads((tmp_path / "controller" / "controller.json").read_text())["events"]]
    emu_events = [t for _, t in json.loads((tmp_path / "emulator" / "emulator.json").read_text())["events"]]
    start = next(i for i, t in enumerate(ctrl_events) if "start-up sent" in t)
    ready = next(i for i, t in enumerate(ctrl_events) if "heartbeats show CLOSED_LOOP_CONTROL" in t)
    enabled = next(i for i, t in enumerate(ctrl_events) if "-> ENABLED" in t)
    stop = next(i for i, t in enumerate(ctrl_events) if "shut-down (disable)" in t)
    assert start < ready < enabled < stop
    assert "node 2: IDLE -> CLOSED_LOOP_CONTROL (requested)" in emu_events
    assert "node 3: controller mode 1, input mode 1" in emu_events
    # the controller sees the same encoder counts as digital-1k's in-process sim: its columns agree
    # bit for bit; the plant differs only by the f32 torque (vs. the project bus' 1 mN m LSB)
    sc = osc.with_overrides(duration_s=0.5)
    over_bus = join_logs(sc, np.load(tmp_path / "controller" / "controller.npy"),
                         np.load(tmp_path / "emulator" / "emulator.npy"))
    ref = simulate(load_scenario(CONFIG / "digital-1k.yaml").with_overrides(duration_s=0.5)).series
    assert over_bus.shape == ref.shape
    assert np.array_equal(over_bus[:, 5:11], ref[:, 5:11])         # qd, dq_hat, s: the controller's side
    assert np.max(np.abs(over_bus - ref)) < 1e-4


@needs_netns
@pytest.mark.integration
def test_hil_realtime_on_the_odrive_profile(tmp_path):
    r = bsm("run", "--no-fail",
            "--config", str(ODRIVE_CFG), "--bus", "udp-netns", "--timing", "realtime", "--duration", "1.0",
            "--out", str(tmp_path), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    c = hil["controller"]
    ctrl_events = [t for _, t in c["events"]]
    emu_events = [t for _, t in hil["emulator"]["events"]]
    # the mechanics hold whatever the host does: start-up out, closed loop and IDLE (a disable, a fault's
    # shut-down or the drive's watchdog) reached the drive
    assert any("start-up sent" in t for t in ctrl_events), ctrl_events
    assert "node 2: IDLE -> CLOSED_LOOP_CONTROL (requested)" in emu_events, emu_events
    assert any("CLOSED_LOOP_CONTROL -> IDLE" in t for t in emu_events), emu_events
    if hil["ticks_with_law"] <= 50 and c["final_state"] == "FAULT":
        # a host stall that faults it (the wall clock, or one the world clock does not cover), as designed. XFAIL
        # only with evidence of one: the launcher's stall finder puts a stall just before the fault, the emulator
        # skipped samples (its wall clock ran through a stall), the fault names lost periods, or a drive's
        # watchdog saw 20 ms without a frame. Without it the assertion below fails as before.
        st = hil.get("host_stalls", {})
        evidence = [why for why, seen in (
            ("fault_followed_a_stall", st.get("fault_followed_a_stall")),
            (f"emulator_samples_skipped {st.get('emulator_samples_skipped')}", st.get("emulator_samples_skipped")),
            ("the fault names lost periods", any("host stall" in t or "periods" in t for t in ctrl_events)),
            ("a drive's watchdog expired", any("watchdog expired" in t for t in emu_events))) if seen]
        if evidence:
            pytest.xfail(f"a host stall faulted the wall-clock ODrive run after {hil['ticks_with_law']} ticks "
                         f"({c['fault_bits']}; {', '.join(evidence)})")
    assert hil["ticks_with_law"] > 50 and hil["encoder_frames"]["accepted"] > 100, (c["final_state"], ctrl_events,
                                                                                   hil.get("host_stalls"))
    assert any("shut-down" in t for t in ctrl_events)       # disable at the end (or a fault on a loaded host)


@pytest.mark.integration
def test_emulator_realtime_loop_trips_the_watchdog_when_torque_stops(osc):
    """The realtime event loop: estimates stream from the start; start-up arms the axes; silence trips them."""
    import threading

    with virtual_bus_pair("od-emu-rt") as (emu_bus, host):
        emu = OdriveEmulatorProcess(osc, emu_bus, max_rows=2000)
        t = threading.Thread(target=emu.run_realtime, kwargs={"duration_s": 0.4}, daemon=True)
        t.start()
        while host.recv(1.0).arbitration_id != od.arb_id(2, od.GET_ENCODER_ESTIMATES):
            pass
        for n in (2, 3):
            _tx(host, od.arb_id(n, od.CLEAR_ERRORS), od.encode_clear_errors())
            _tx(host, od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(8))
            _tx(host, od.arb_id(n, od.SET_CONTROLLER_MODE), od.encode_set_controller_mode(1, 1))
            _tx(host, od.arb_id(n, od.SET_INPUT_TORQUE), od.encode_set_input_torque(0.1))
        t.join(5.0)  # then nothing more is sent: the watchdogs expire inside the 0.4 s
        assert not t.is_alive()
        texts = [e[1] for e in emu.events]
        assert "node 2: IDLE -> CLOSED_LOOP_CONTROL (requested)" in texts
        assert any(x.startswith("node 2: watchdog expired") for x in texts)
        assert any(x.startswith("node 3: watchdog expired") for x in texts)
        assert all(a.state == od.AXIS_STATE_IDLE and a.error & od.ERROR_WATCHDOG_TIMER_EXPIRED
                   for a in emu.profile.axes)
        assert emu.profile.joint_torques() == (0.0, 0.0) and emu.c.encoder_sent > 0


def test_random_frames_never_escape_and_are_counted_once(osc):
    """20k random frames (ids around the two nodes and the operator's, random lengths) into OdriveBusIO."""
    from firmware_py.runtime import Counters

    c = Counters()
    bus = can.Bus(interface="virtual", channel=f"od-fuzz-{next(_chan)}")
    try:
        io = OdriveBusIO(bus, c, osc.bus)
        rng = np.random.default_rng(3)
        ids = [od.arb_id(n, cmd) for n in (2, 3, 4) for cmd in range(32)] + [codec.ENABLE_ID, codec.ESTOP_ID]
        n = 20_000
        for _ in range(n):
            fid = int(rng.choice(ids)) if rng.random() < 0.9 else int(rng.integers(0, 0x800))
            data = rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
            io.handle(can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=time.time()))
        d = c.as_dict()
        per_frame = ("encoder_ok", "encoder_bad_length", "unknown_id", "own_or_ignored", "enable", "estop",
                     "heartbeat", "drive_status")
        assert sum(d[k] for k in per_frame) == n, d
        assert d["encoder_ok"] > 0 and d["heartbeat"] > 0 and d["unknown_id"] > 0
    finally:
        bus.shutdown()


def test_project_profile_is_the_unchanged_busio(paper):
    from firmware_py.runtime import BusIO
    from hil_contracts.scenario import BusProfileConfig

    bus = can.Bus(interface="virtual", channel=f"od-bsm-{next(_chan)}")
    try:
        for prof in (None, BusProfileConfig()):
            fw = Firmware(paper.controller, paper.sensors.encoder_cpr, bus, profile=prof)
            assert type(fw.io) is BusIO and fw.io.ready and fw.io.service(fw.state) is None
    finally:
        bus.shutdown()


def test_estimate_pairs_are_indexed_by_receive_time_and_gaps_counted(osc):
    """CAN Simple has no counter: a missing pair shows only in the receive times, which index the samples (the
    plausibility monitor needs the periods between them) and count the gap as lost."""
    from firmware_py.runtime import Counters

    c = Counters()
    bus = can.Bus(interface="virtual", channel=f"od-index-{next(_chan)}")
    try:
        io = OdriveBusIO(bus, c, osc.bus, period_s=0.001)
        seen = []
        for t in (10.0, 10.00105, 10.0030, 10.0041):  # the pair at ~10.002 never came; jitter < T/2
            for n in osc.bus.node_ids:
                io.handle(can.Message(arbitration_id=od.arb_id(n, od.GET_ENCODER_ESTIMATES),
                                      data=od.encode_encoder_estimates(0.1, 0.0), is_extended_id=False, timestamp=t))
            seen.append(io.sample_index)
        assert seen == [0, 1, 3, 4] and c.encoder_lost == 1
    finally:
        bus.shutdown()


@pytest.mark.integration
def test_launcher_estop_reaches_odrive_axes_itself():
    """When the launcher stops with an E-stop (a process died, Ctrl-C), ODrive axes get their own CAN Simple Estop
    from it: they do not know the project's E-stop frame, and the controller that forwards it may be dead."""
    from tools.hil.launcher import _stop

    with virtual_bus_pair("od-estop") as (tx, rx):
        _stop([], tx, estop=True, odrive_nodes=(2, 3))
        ids = []
        while (m := rx.recv(0.0)) is not None:
            ids.append(m.arbitration_id)
        assert ids[:3] == [codec.ESTOP_ID, od.arb_id(2, od.ESTOP), od.arb_id(3, od.ESTOP)]
        assert ids[-1] == codec.ENABLE_ID  # then Disable, as always
        _stop([], tx, estop=False, odrive_nodes=(2, 3))
        ids = []
        while (m := rx.recv(0.0)) is not None:
            ids.append(m.arbitration_id)
        assert ids == [codec.ENABLE_ID]  # a clean stop sends no Estop


def test_emulated_can_simple_start_repeating_the_start_sample_restarts_the_law(osc):
    """World clock in emulation (count_pairs): the plant starts on the first torque, so a pair latched before it
    arrived repeats the start sample bit for bit. The law restarts on it (k = 0 again: the same first torque)
    instead of reading a stopped arm (measured beside a CPU hog: the observer's velocity fell 0.90 -> 0.24 rad/s
    and the torque saturated 2 ms in). On the strict wall clock (a real drive) nothing is restarted."""
    def torques(fw, out):  # noqa: ANN001, ANN202
        return [od.decode_set_input_torque(bytes(m.data)) for m in out if m.arbitration_id in fw.io._torque_id]

    for world in (True, False):
        with firmware_on_virtual_bus(osc.controller, osc.sensors.encoder_cpr, profile=osc.bus) as (fw, peer, step):
            if world:
                fw.io.use_world_clock()
            _tx(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
            step()
            _heartbeats(peer)
            _estimates(peer)
            first = torques(fw, step())            # the law's first tick, on (0.01, 0.02) rev
            assert fw.state == ENABLED and len(first) == 2
            _estimates(peer)                       # the same pair again: the plant had not started
            again = torques(fw, step())
            assert any("the law restarted" in t for _, t in fw.events) == world, fw.events
            assert fw.k == (1 if world else 2) and fw.state == ENABLED
            assert (again == first) == world       # restarted: the same first torque; else the law's second
            _estimates(peer, pos=(0.0102, 0.0203))  # the plant moves: never restarted again
            step()
            assert sum("the law restarted" in t for _, t in fw.events) == (1 if world else 0)
