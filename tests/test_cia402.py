"""CiA 402 (CST) profile: the emulated drive's object dictionary, SDO server, NMT, state machine and SYNC
watch, proven against a master this project did not write (`canopen`'s BaseNode402 with the shipped EDS)."""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import pytest

from can_dbc import cia402 as co
from firmware_py.cia402_io import Cia402Error
from hil_contracts.scenario import parse_scenario
from plant_emulator.cia402_node import Cia402Node
from plant_emulator.drive_profiles import SYNC
from plant_emulator.process import EmulatorProcess

canopen = pytest.importorskip("canopen")


def _scenario(**bus):
    return parse_scenario({"name": "cia402-test", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402", **bus}})


class _Pump:
    """The emulated drives on a python-can virtual bus, served from a thread (the realtime loop's frame/watch
    calls, with the monotonic clock as world time; a SYNC is answered at once with the latched position)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        # SYNC loss after 20 cycles (200 ms at canopen's 10 ms SYNC), not the default few: canopen's SYNC thread,
        # this pump and the test share one GIL on a loaded host, and a 30 ms gap there is not a lost master
        self.emu = EmulatorProcess(_scenario(sync_loss_cycles=20), self.bus)
        self.prof = self.emu.profile
        self.stop = False
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop:
            msg = self.bus.recv(0.001)
            now = time.monotonic()
            with self.lock:
                if msg is not None and self.prof.frame(msg, now, now) == SYNC:
                    self.prof.answer_sync()  # the position as the test set it (the realtime loop samples the plant)
                self.prof.check_watchdog(now, True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join(2)
        self.bus.shutdown()


def test_eds_loads_in_canopen_and_ours():
    od = canopen.import_od(str(co.EDS_PATH), 2)
    ours = co.load_eds(2)
    for (index, sub), e in ours.items():
        obj = od[index] if isinstance(od[index], canopen.objectdictionary.ODVariable) else od[index][sub]
        assert obj.default == e.default, (hex(index), sub)
    assert ours[(0x1800, 1)].default == 0x182 and ours[(0x1A00, 2)].default == 0x60640020


def test_state_machine_and_faults_offline():
    sent = []
    n = Cia402Node(5, lambda fid, data: sent.append((fid, data)), sync_loss_cycles=3)
    n.boot(0.0)
    assert sent[0] == (0x705, b"\x00") and n.state == co.SWITCH_ON_DISABLED
    n.on_nmt(co.encode_nmt(co.NMT_START, 5), 0.0)
    n._write(0x6060, 0, 10)
    n._write(0x1006, 0, 1000)
    for cw, want in ((co.CW_SHUTDOWN, co.READY_TO_SWITCH_ON), (co.CW_SWITCH_ON, co.SWITCHED_ON),
                     (co.CW_ENABLE_OPERATION, co.OPERATION_ENABLED)):
        assert n.on_rpdo(co.encode_rpdo1(cw, 250))
        assert n.state == want and co.state_of(co.statusword(n.state)) == want
    assert n.torque_permille == 250
    n.on_sync(0.001)
    assert co.decode_tpdo1(sent[-1][1])[0] & 0x6F == 0x27
    assert not n.check(0.0035)
    assert n.check(0.0041) and n.state == co.FAULT and n.torque_permille == 0       # SYNC lost: fault
    assert sent[-1] == (0x85, co.encode_emcy(co.EMCY_SYNC, 0x11))
    n.on_rpdo(co.encode_rpdo1(co.CW_ENABLE_OPERATION, 250))
    assert n.state == co.FAULT                                                        # no way out but bit 7
    n.on_rpdo(co.encode_rpdo1(co.CW_FAULT_RESET, 0))
    assert n.state == co.SWITCH_ON_DISABLED and n.error_code == 0
    n.on_rpdo(b"\x06")                                                                # short RPDO: a fault
    assert n.state == co.FAULT and n.error_code == co.EMCY_PDO_LENGTH


def test_cia402_injections_on_the_nodes_offline():
    """The cia-* fault injections act on the emulated nodes as the safety rows need: a bad node id is one line."""
    from hil_contracts.injection_spec import InjectionError, parse
    from plant_emulator.cia402_inject import Cia402Injector

    sent, events = [], []
    nodes = tuple(Cia402Node(n, lambda fid, data: sent.append((fid, data))) for n in (2, 3))
    for n in nodes:
        n.boot(0.0)
        n.on_nmt(co.encode_nmt(co.NMT_START, n.id), 0.0)
    specs = [parse(x) for x in ("cia-sdo-abort:index=0x6076", "cia-emcy@0:node=2,code=0x2310",
                                "cia-heartbeat-stop@0:node=3", "cia-tpdo-short@0:n=1", "cia-rpdo-short@0:n=1")]
    inj = Cia402Injector(specs, nodes, events.append)
    assert (0x6076, 0) in nodes[1].sdo_abort and not nodes[0].sdo_abort
    inj.start(time.monotonic() - 1.0)
    assert inj.poll() and nodes[0].state == co.FAULT and nodes[0].error_code == 0x2310
    assert sent[-1] == (0x82, co.encode_emcy(0x2310, 0x01)) and nodes[1].heartbeat_silenced
    nodes[1].on_sync(0.0)
    assert sent[-1][0] == 0x183 and len(sent[-1][1]) == 5 and co.decode_tpdo1(sent[-1][1]) is None
    assert not nodes[1].on_rpdo(co.encode_rpdo1(co.CW_SHUTDOWN, 0)) and nodes[1].error_code == co.EMCY_PDO_LENGTH
    nodes[1].on_sdo(struct.pack("<BHB4s", 0x40, 0x6076, 0, bytes(4)))
    assert struct.unpack_from("<I", sent[-1][1], 4)[0] == co.ABORT_TRANSFER
    with pytest.raises(InjectionError, match=r"node 9 is not one of bus.node_ids \[2, 3\]"):
        Cia402Injector([parse("cia-emcy@0:node=9")], nodes, events.append)


def test_canopen_master_brings_the_emulated_drive_to_operation_enabled_in_cst():
    """canopen's BaseNode402 over SDO/NMT/PDO: pre-operational -> PDO config read -> CST -> OPERATIONAL ->
    OPERATION ENABLED; statusword and position over TPDO1 on SYNC; target torque over RPDO1; an SDO abort
    for an unknown object; SYNC stopped -> EMCY 0x8700 and FAULT; fault reset over the controlword."""
    channel = f"cia402-{uuid.uuid4().hex[:8]}"
    with _Pump(channel) as pump:
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = canopen.BaseNode402(2, str(co.EDS_PATH))
            net.add_node(node)
            node.nmt.state = "PRE-OPERATIONAL"
            assert node.sdo[0x1000].raw == 0x00020192
            with pytest.raises(canopen.SdoAbortedError) as e:
                node.sdo.upload(0x2000, 0)
            assert e.value.code == co.ABORT_NO_OBJECT
            with pytest.raises(canopen.SdoAbortedError) as e:
                node.sdo[0x6041].raw = 0
            assert e.value.code == co.ABORT_READ_ONLY
            node.sdo[0x1017].raw = 50
            node.sdo[0x1006].raw = 10_000
            node.sdo[0x6076].raw = 2500
            node.setup_402_state_machine()
            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
            node.nmt.state = "OPERATIONAL"
            net.sync.start(0.01)
            node.state = "SWITCH ON DISABLED"
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            drive = pump.prof.nodes[0]
            with pump.lock:
                drive.position = -123456
            node.tpdo[1].wait_for_reception(1.0)
            node.tpdo[1].wait_for_reception(1.0)
            assert node.tpdo_values[0x6064] == -123456
            node.rpdo[1]["Target torque"].raw = 300
            node.rpdo[1].transmit()
            deadline = time.monotonic() + 2.0
            while drive.torque_permille != 300 and time.monotonic() < deadline:
                time.sleep(0.005)
            assert drive.torque_permille == 300, drive.state
            assert pump.prof.joint_torques()[0] == pytest.approx(0.3 * 2.5)
            node.nmt.wait_for_heartbeat(1.0)
            assert node.nmt.state == "OPERATIONAL"
            net.sync.stop()
            deadline = time.monotonic() + 1.0
            while not node.emcy.active and time.monotonic() < deadline:
                time.sleep(0.005)  # (emcy.wait sees only EMCYs after it is called: the stop may outlast 30 ms)
            assert [e.code for e in node.emcy.active] == [co.EMCY_SYNC]
            assert drive.state == co.FAULT and drive.torque_permille == 0
            net.sync.start(0.01)
            node.check_statusword(1.0)
            node.check_statusword(1.0)
            assert node.is_faulted()
            node.controlword = co.CW_DISABLE_VOLTAGE
            node.controlword = co.CW_FAULT_RESET
            time.sleep(0.05)
            node.check_statusword(1.0)
            node.check_statusword(1.0)
            assert node.state == "SWITCH ON DISABLED"
            net.sync.stop()
            node.nmt.state = "PRE-OPERATIONAL"
        finally:
            net.sync.stop()
            net.disconnect()


# --- the controller side: firmware_py.cia402_io.Cia402BusIO ---------------------------------------------------
def _fw_ticks(fw, n, until=None):
    for _ in range(n):
        fw.io.cycle()
        fw.tick(time.monotonic_ns(), 0, time.time())
        if until is not None and until():
            return True
        time.sleep(0.001)
    return until is None


def test_firmware_master_starts_enables_faults_on_emcy_and_ignores_a_second_master():
    """The firmware's CiA 402 master against the emulated drives (virtual bus, in-process): start-up over SDO,
    NMT start, controlword sequence over RPDO1, ENABLED only once both axes show OPERATION ENABLED; an EMCY faults
    the controller with its code in the event log and shuts the drives down; CLEAR_FAULT_AND_ENABLE resets the
    drives' fault (controlword bit 7) and enables again; another master's NMT/controlword is counted, ignored."""
    from can_dbc import codec
    from firmware_py.cia402_io import Cia402BusIO
    from firmware_py.runtime import ENABLED, FAULT, Firmware, FirmwareConfig
    from hil_contracts.scenario import load_scenario
    from tests.helpers import CONFIG

    sc = load_scenario(CONFIG / "cia402-two-axis.yaml")
    channel = f"cia402-fw-{uuid.uuid4().hex[:8]}"
    with _Pump(channel) as pump:
        for n in pump.prof.nodes:
            n.sync_loss_cycles = 1000  # a loaded test host must not trip the SYNC watch between ticks
        fw_bus, peer = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
        try:
            fw = Firmware(sc.controller, sc.sensors.encoder_cpr, fw_bus, FirmwareConfig(max_missed=50, max_age_s=0.05),
                          profile=sc.bus)
            assert isinstance(fw.io, Cia402BusIO)
            peer.send(can.Message(arbitration_id=codec.ENABLE_ID, data=codec.encode_enable(codec.REQUEST_ENABLE, 0),
                                  is_extended_id=False))
            time.sleep(0.01)
            assert _fw_ticks(fw, 500, lambda: fw.state == ENABLED), fw.events
            texts = [t for _, t in fw.events]
            start = next(i for i, t in enumerate(texts) if "start-up over SDO" in t)
            ready = next(i for i, t in enumerate(texts) if "OPERATION ENABLED in CST" in t)
            assert start < ready < next(i for i, t in enumerate(texts) if "-> ENABLED" in t)
            for node in pump.prof.nodes:
                assert node.nmt == co.NMT_OPERATIONAL and node.state == co.OPERATION_ENABLED
                assert node.get(0x6061) == co.MODE_CST and node.get(0x1006) == 1000 and node.get(0x6076) == 1000
                assert node.get(0x6072) == (12001 if node.id == 2 else 5001)
                assert node.get(0x1016, 1) == (co.MASTER_ID << 16) | 100 and node.get(0x1017) == 50
            assert fw.io.ready and fw.counters.encoder_ok > 0 and pump.prof.c.torque_ok > 0
            # a second master's NMT and controlword: counted, ignored (the state machine never sees them)
            for fid, data in ((co.NMT_ID, co.encode_nmt(co.NMT_STOP, 0)), (0x202, co.encode_rpdo1(0, 0))):
                fw.io.handle(can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=time.time()))
            assert fw.io.other_master == 2 and any("another master" in t for _, t in fw.events)
            _fw_ticks(fw, 5)
            assert fw.state == ENABLED
            # an EMCY: the controller faults with the code in its event log and shuts the drives down
            with pump.lock:
                pump.prof.nodes[1].fault(co.EMCY_PDO_LENGTH)
            assert _fw_ticks(fw, 100, lambda: fw.state == FAULT)
            assert any("node 3 EMCY 0x8210" in t for _, t in fw.events), fw.events
            time.sleep(0.02)
            assert all(n.nmt == co.NMT_PRE_OPERATIONAL for n in pump.prof.nodes)
            assert all(n.torque_permille == 0 for n in pump.prof.nodes)
            # a plain Enable does not reset a drive's fault; CLEAR_FAULT_AND_ENABLE does (bit 7) and enables
            peer.send(can.Message(arbitration_id=codec.ENABLE_ID,
                                  data=codec.encode_enable(codec.REQUEST_CLEAR_FAULT_AND_ENABLE, 1),
                                  is_extended_id=False))
            time.sleep(0.01)
            assert _fw_ticks(fw, 500, lambda: fw.state == ENABLED), fw.events[-4:]
            assert any("node 3: fault reset" in t for _, t in fw.events)
        finally:
            fw_bus.shutdown()
            peer.shutdown()


def test_dry_run_follows_the_real_masters_sync_and_never_transmits():
    """--dry-run on cia402: another master runs the drives (NMT start, SYNC); our controller hears the TPDO1s its
    SYNC triggers, runs the law on them (sample m = that master's SYNC m) and puts nothing on the bus."""
    from firmware_py.runtime import ENABLED, Firmware, FirmwareConfig
    from hil_contracts.scenario import load_scenario
    from tests.helpers import CONFIG

    sc = load_scenario(CONFIG / "cia402-two-axis.yaml")
    channel = f"cia402-dry-{uuid.uuid4().hex[:8]}"
    with _Pump(channel) as pump:
        master, spy = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
        fw_bus = can.Bus(interface="virtual", channel=channel)
        try:
            fw = Firmware(sc.controller, sc.sensors.encoder_cpr, fw_bus, FirmwareConfig(max_missed=50, max_age_s=0.05),
                          profile=sc.bus, dry_run=True)
            assert fw.io.OWN_IDS == ()  # it hears the real master's SYNC (nothing of its own to drop)
            master.send(can.Message(arbitration_id=co.NMT_ID, data=co.encode_nmt(co.NMT_START, 0),
                                    is_extended_id=False))
            for _ in range(60):
                master.send(can.Message(arbitration_id=co.SYNC_ID, data=b"", is_extended_id=False))
                time.sleep(0.002)
                fw.io.drain()
                fw.tick(time.monotonic_ns(), 0, time.time())
            assert fw.state == ENABLED and fw.io.syncs == 60 and fw.io.sample_index >= 50
            c = fw.counters
            assert c.torque_sent > 40 and fw.bus.would_send == 2 * c.torque_sent + c.status_sent  # RPDO1 per axis
            assert fw.io.other_master == 0  # the master it listens to is not "another master"
            heard = []
            while (m := spy.recv(0.0)) is not None:
                heard.append(m.arbitration_id)
            assert not set(heard) & {co.RPDO1_BASE + 2, co.RPDO1_BASE + 3, co.SDO_RX_BASE + 2, 0x77F}, set(heard)
            assert all(n.state == co.SWITCH_ON_DISABLED for n in pump.prof.nodes)  # it enabled nothing
        finally:
            for b in (master, spy, fw_bus):
                b.shutdown()


def test_world_clock_master_pairs_the_answers_by_count():
    """World clock: the n-th TPDO1 of each drive since start-up answers the master's n-th SYNC. After a stall one
    drive's late answer to SYNC k may come after SYNC k + 1 went out, before the other drive's answer to k + 1: the
    pair published is (k, k) then (k + 1, k + 1), never a mixed one, and the late pair carries index k, not the
    newest SYNC's (that one would be taken as a sample one period newer than it is)."""
    from firmware_py.cia402_io import Cia402BusIO
    from firmware_py.runtime import Counters

    sc = parse_scenario({"name": "cia402-pair", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402"}})
    bus = can.Bus(interface="virtual", channel=f"cia402-pair-{uuid.uuid4().hex[:8]}")
    try:
        io = Cia402BusIO(bus, Counters(), sc.bus, period_s=0.001)
        io.world, io.started = True, True

        def answer(j: int, position: int) -> None:
            io._tpdo(j, co.encode_tpdo1(0x0237, position), time.time())

        io.syncs = 1                       # SYNC 0
        answer(0, 100)
        answer(1, 200)
        assert (io.sample_index, io.positions) == (0, (100, 200))
        io.fresh = False
        io.syncs = 2                       # SYNC 1: node 2 answers, node 3 is late
        answer(0, 101)
        assert not io.fresh
        io.syncs = 3                       # SYNC 2 goes out before node 3's answer to SYNC 1
        answer(0, 102)                     # node 2 answers SYNC 2 first
        assert not io.fresh
        answer(1, 201)                     # node 3's late answer to SYNC 1: the pair of SYNC 1, late
        assert io.fresh and (io.sample_index, io.positions) == (1, (101, 201))
        io.fresh = False
        answer(1, 202)
        assert io.fresh and (io.sample_index, io.positions) == (2, (102, 202))
        io.fresh = False
        io.syncs = 4                       # a rejected answer (bad length) is an answer without a sample
        io._tpdo(0, co.encode_tpdo1(0x0237, 103)[:-1], time.time())
        answer(1, 203)
        assert not io.fresh and io.tpdo_bad_length == 1
        io.syncs = 5
        answer(0, 104)
        answer(1, 204)
        assert io.fresh and (io.sample_index, io.positions) == (4, (104, 204))
    finally:
        bus.shutdown()


def test_start_up_maps_the_pdos_only_where_a_drive_differs():
    """A drive whose TPDO1 ships switched off and unmapped (a common factory default): the master re-maps it in
    CiA 301's order and says so; a drive that already has the mapping gets reads only; 0x60C2 = 1 x 10^-3 s."""
    from firmware_py.cia402_io import PDO_INVALID, Cia402BusIO, _interpolation_period
    from firmware_py.runtime import Counters

    assert _interpolation_period(1000) == (1, -3) and _interpolation_period(500) == (5, -4)
    assert _interpolation_period(250) == (25, -5)
    sc = parse_scenario({"name": "cia402-map", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402"}})
    channel = f"cia402-map-{uuid.uuid4().hex[:8]}"
    with _Pump(channel) as pump:
        a, b = pump.prof.nodes
        with pump.lock:
            b._set(0x1800, 1, b.get(0x1800, 1) | PDO_INVALID)
            b._set(0x1A00, 0, 0)
        bus = can.Bus(interface="virtual", channel=channel)
        events = []
        try:
            io = Cia402BusIO(bus, Counters(), sc.bus, events.append, period_s=0.001)
            sdo_a = a.counts["sdo"]
            io._map_pdos(0)
            io._map_pdos(1)
            assert a.counts["sdo"] - sdo_a == 10 and a.counts["sdo_abort"] == 0  # 2 x 5 reads, no write
            assert events == ["cia402: node 3: TPDO1 mapped (0x1A00: 0x6041, 0x6064; transmission type 1)"]
            assert b.get(0x1A00) == 2 and b.get(0x1800, 1) == 0x183 and b.counts["sdo_abort"] == 0
            with pytest.raises(Cia402Error, match=r"node 3: SDO write 7 to 0x1800:2 .*0x06090030"):
                io.sdo(1, 0x1800, 2, 7)  # this drive sends TPDO1 on every SYNC only
        finally:
            bus.shutdown()


def test_sdo_abort_at_start_up_is_one_line_naming_the_object():
    from firmware_py.cia402_io import Cia402BusIO, Cia402Error
    from firmware_py.runtime import Counters

    sc = parse_scenario({"name": "cia402-abort", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402"}})
    channel = f"cia402-abort-{uuid.uuid4().hex[:8]}"
    with _Pump(channel) as pump:
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            io = Cia402BusIO(bus, Counters(), sc.bus, period_s=0.001)
            assert io.sdo(0, 0x1000) == 0x00020192
            with pytest.raises(Cia402Error) as e:
                io.sdo(0, 0x6041, value=0)
            assert str(e.value) == ("cia402: node 2: SDO write 0 to 0x6041:0 (Statusword) aborted: 0x06010002 "
                                    "(read-only object)") and "\n" not in str(e.value)
            with pytest.raises(Cia402Error, match=r"0x6060:0 .*aborted: 0x06090030 \(value out of range\)"):
                io.sdo(1, 0x6060, value=3)
            assert pump.prof.nodes[1].get(0x6060) == 0
        finally:
            bus.shutdown()


@pytest.mark.integration
def test_hil_lockstep_on_the_cia402_profile_is_digital_1k(tmp_path):
    """`bsm-hil run` on cia402-two-axis in lockstep: the controller, the CANopen master, starts the drives and
    closes the loop; with 131072 increments/rev = encoder_cpr and 1 per mille = 1 mN m the run is bit-identical
    to digital-1k's in-process sim (controller and plant columns)."""
    import json

    import numpy as np

    from hil_contracts.scenario import load_scenario
    from tests.helpers import CONFIG
    from tests.test_odrive import bsm, needs_netns  # noqa: F401 - the same launcher helper
    from tools.hil.launcher import join_logs
    from tools.hil.netns import probe
    from tools.sim.simulator import simulate

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    cfg = CONFIG / "cia402-two-axis.yaml"
    r = bsm("run", "--no-fail", "--config", str(cfg), "--bus", "udp-netns", "--timing", "lockstep", "--duration", "0.5",
            "--out", str(tmp_path), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads((tmp_path / "metrics.json").read_text())["all_constraints_held"]
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["ticks_with_law"] == 501 and hil["controller"]["fault_bits"] == []
    emu_events = [t for _, t in hil["emulator"]["events"]]
    assert "every node OPERATION ENABLED in CST: lockstep starts" in emu_events
    sc = load_scenario(cfg).with_overrides(duration_s=0.5)
    over_bus = join_logs(sc, np.load(tmp_path / "controller" / "controller.npy"),
                         np.load(tmp_path / "emulator" / "emulator.npy"))
    ref = simulate(load_scenario(CONFIG / "digital-1k.yaml").with_overrides(duration_s=0.5)).series
    assert over_bus.shape == ref.shape and np.array_equal(over_bus, ref)
    # bus load per SYNC cycle from the recorded frames (tools/analysis/cia402_bus.py) is docs/deploy.md's figure:
    # SYNC (DLC 0) + 2 x TPDO1 (DLC 6) + 2 x RPDO1 (DLC 4) = 395 bits, 475 with worst-case stuffing (lockstep: the
    # cycles of irregular length, not real time, are left out)
    from tools.analysis.load import load
    from tools.analysis.run import analyze

    cia = analyze(load(tmp_path / "run.mcap")).report["cia402"]
    assert cia["bits_per_cycle_worst"]["p50"] == 475 and cia["bits_per_cycle_unstuffed"]["p50"] == 395
    assert cia["cycles"] > 100 and all(n["syncs_unanswered"] <= 1 for n in cia["nodes"].values())


def host_stall_evidence(hil: dict, out=None) -> list[str]:  # noqa: ANN001 - the run's directory (world clock)
    """What in a CiA 402 run shows a stall the clock cannot absorb (measured, not inferred from a miss). World clock:
    a one-process stall in the 10 ms before the controller's fault (emulator.json's pauses against controller.json's
    own stalls): the part of an emulator pause the controller was awake for, over the master's TPDO wait (0.75 T),
    or the part of a controller stall the emulator was awake for, over 1 ms (with the silence around it, the
    drives' 3 T SYNC watch). Wall clock: skipped deadlines, late wake-ups, SYNCs sent off the grid, samples the
    emulator sent late."""
    import json

    st, io = hil.get("host_stalls", {}), hil["controller"].get("drive_io", {})
    if hil.get("clock") == "world":
        faults = [t for t, x in hil["controller"]["events"] if "-> FAULT" in x]
        if not faults or out is None:
            return []
        tf = faults[0]
        emu = json.loads((out / "emulator" / "emulator.json").read_text())["world_clock"]["pause_list"]
        own = json.loads((out / "controller" / "controller.json").read_text())["own_stalls"]

        def near(x: list) -> list:
            return [(t, d) for t, d in x if t + d >= tf - 0.010 and t <= tf]

        def alone(a: tuple, others: list) -> float:
            merged: list[list[float]] = []  # the other's stalls as disjoint intervals (its lists overlap)
            for t, d in sorted(others):
                if merged and t <= merged[-1][1]:
                    merged[-1][1] = max(merged[-1][1], t + d)
                else:
                    merged.append([t, t + d])
            return a[1] - sum(max(0.0, min(a[0] + a[1], hi) - max(a[0], lo)) for lo, hi in merged)

        e, c = near(emu), near(own)
        found = [f"the emulator alone {1e3 * alone(x, c):.2f} ms ({1e3 * (tf - x[0]):.1f} ms before the fault)"
                 for x in e if alone(x, c) > 0.00075]
        found += [f"the controller alone {1e3 * alone(x, e):.2f} ms ({1e3 * (tf - x[0]):.1f} ms before the fault)"
                  for x in c if alone(x, e) > 0.001]
        return found
    found = {"controller deadlines skipped": hil.get("overruns", 0),
             "controller ticks woke > half a period late": st.get("late_ticks", 0),
             "SYNCs sent > 1/4 period late": io.get("syncs_late", 0),
             "emulator samples sent late": st.get("emulator_samples_late", 0)}
    return [f"{k} {v}" for k, v in found.items() if v]


@pytest.mark.integration
def test_hil_realtime_on_the_cia402_profile_holds_digital_1k(tmp_path):
    """Realtime, 2 s on the world clock (the default): the controller's SYNC is the cycle and the world advances
    one period per SYNC; the emulated drives sample the plant at its world instant (+ jitter) and answer with TPDO1
    delay_up later, the law runs and RPDO1 goes out before the next SYNC. A stall of the whole host is a world
    pause. The run holds digital-1k's constraints for its whole duration with no fault. XFAIL only with measured
    evidence of a stall the world clock cannot absorb: one process stalled alone (it faults, as on a real bus)."""
    import json

    from tests.helpers import CONFIG
    from tests.test_odrive import bsm
    from tools.hil.netns import probe

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    r = bsm("run", "--no-fail",
            "--config", str(CONFIG / "cia402-two-axis.yaml"), "--bus", "udp-netns", "--timing", "realtime",
            "--duration", "2", "--out", str(tmp_path), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["clock"] == "world"
    ctrl = [t for _, t in hil["controller"]["events"]]
    emu = [t for _, t in hil["emulator"]["events"]]
    assert any("start-up over SDO" in t for t in ctrl) and any("shut-down" in t for t in ctrl)
    assert "node 2: SWITCHED ON -> OPERATION ENABLED" in emu
    assert "node 2: NMT OPERATIONAL -> PRE-OPERATIONAL" in emu
    c = hil["controller"]
    stalled = host_stall_evidence(hil, tmp_path)
    if (c["fault_bits"] or hil["verdict"] != "HELD") and stalled:
        pytest.xfail(f"a stall the world clock cannot absorb ({'; '.join(stalled)}): {hil['verdict']} after "
                     f"{hil['ticks_with_law']} ticks, {c['final_state']} {c['fault_bits']} "
                     f"{[t for t in ctrl if 'FAULT' in t][:1]}")
    assert hil["verdict"] == "HELD" and c["fault_bits"] == [], (hil["verdict"], c, stalled, hil.get("world"))
    assert hil["duration_covered_s"] >= 2.0 - 1e-3
    assert hil["ticks_with_law"] >= 1990  # 2 s at 1 kHz, a few single misses at most
    assert hil["encoder_frames"]["accepted"] >= 2 * 1990 and hil["encoder_frames"]["controller_misses"] <= 10
    assert c["final_state"] == "WAITING_ENCODER" and c["drive_io"]["other_master_frames"] == 0  # disabled at the end
    assert c["drive_io"]["world_clock"] is True and "world" in hil


@pytest.mark.integration
def test_launcher_estop_on_the_cia402_profile(tmp_path):
    """SIGTERM (= Ctrl-C) of `bsm-hil run` on cia402: the launcher's E-stop frame, then to each node RPDO1 with
    zero torque and the quick stop command, then NMT pre-operational; every RPDO1 after the E-stop carries zero
    torque, the drives end PRE-OPERATIONAL with their power stage off; the controller (if still enabled: a host
    stall on the wall clock may have faulted it first, which shuts the drives down the same way) shuts down on
    the E-stop frame itself. Exit 128 + SIGTERM, the report written."""
    import json
    import re
    import signal
    import subprocess
    import sys

    from tests.helpers import CONFIG, ROOT
    from tools.hil.netns import probe

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--bus", "udp-netns",
                          "--config", str(CONFIG / "cia402-two-axis.yaml"), "--duration", "10", "--out", str(out),
                          "--no-plots"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    # into the enabled run: both processes up (the emulator's start-up line comes after the controller's), then
    # the drives' bring-up and the Enable (a fixed 2.5 s after the recorder's start raced a loaded host)
    for line in p.stdout:
        if "emulator: emulator: bus " in line:
            break
    time.sleep(1.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 128 + signal.SIGTERM, err
    log = tmp_path / "bus.log"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "export", str(out / "run.mcap"), "--format", "log",
                        "-o", str(log)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    frames = [(fid, data) for _, fid, data in re.findall(r"\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#([0-9A-F]*)",
                                                         log.read_text())]
    estop = frames.index(next(f for f in frames if f[0] == "010"))
    after = frames[estop:]
    quick = [i for i, (fid, data) in enumerate(after) if fid in ("202", "203") and data == "02000000"]
    preop = [i for i, (fid, data) in enumerate(after) if fid == "000" and data in ("8002", "8003")]
    assert len(quick) >= 2 and len(preop) >= 2 and max(quick) < max(preop), after[:12]
    for node in ("202", "203"):  # zero torque only, but for one RPDO1 the controller sent before it read the E-stop
        rp = [data for fid, data in after if fid == node]  # (in flight: recorded after the E-stop; once in CI)
        first_zero = next(i for i, data in enumerate(rp) if data[4:] == "0000")
        assert first_zero <= 1 and all(data[4:] == "0000" for data in rp[first_zero:]), (node, rp[:6])
    emu = json.loads((out / "emulator" / "emulator.json").read_text())
    assert all(n["nmt"] == "PRE-OPERATIONAL" and n["state"] != "OPERATION ENABLED" for n in emu["nodes"]), emu["nodes"]
    ctrl = json.loads((out / "controller" / "controller.json").read_text())
    texts = [t for _, t in ctrl["events"]]
    assert ctrl["final_state"] == "ESTOPPED" and texts[-1] == "FAULT -> ESTOPPED: e-stop frame" or \
        "ENABLED -> ESTOPPED: e-stop frame" in texts, texts[-4:]
    faulted = any("-> FAULT" in t for t in texts)  # a host stall on the wall clock faulted it first
    assert any(f"shut-down ({'fault' if faulted else 'e-stop'})" in t for t in texts), texts[-4:]


def test_world_clock_pause_for_a_late_sync_is_listed_as_the_masters():
    """A SYNC later than T + T/4: the world pauses by the excess (world time moves back onto the grid), counted in
    the pauses and listed apart as the master's (`sync_pauses`), not among the emulator's own stalls."""
    from plant_emulator.world_clock import WorldClock

    clock = WorldClock(100.0, 0.00025)
    arrival = clock.world(100.0105)             # the SYNC after the one at world 0.008: 2.5 ms late
    clock.pause_sync(arrival - 0.008 - 0.001, arrival)
    assert abs(clock.world(100.0105) - 0.009) < 1e-9
    r = clock.report(100.02)
    assert r["pauses"] == 1 and r["sync_pauses"] == 1 and abs(r["sync_paused_s"] - 0.0015) < 1e-9
    assert r["pause_list"] == [] and len(r["sync_pause_list"]) == 1
    start_epoch, length = r["sync_pause_list"][0]
    assert abs(start_epoch - (100.009 + clock.epoch_minus_mono)) < 1e-6 and abs(length - 0.0015) < 1e-9


class _ScriptedBus:
    """recv() hands out the scripted frames (each after `delay_s` of awake waiting, as a late answer would come);
    send() is kept."""

    def __init__(self, frames, delay_s: float) -> None:
        self.frames, self.delay_s, self.sent = list(frames), delay_s, []

    def send(self, msg, timeout=None) -> None:  # noqa: ANN001, ARG002
        self.sent.append(msg.arbitration_id)

    def recv(self, timeout=None):  # noqa: ANN001, ANN201
        if not self.frames or timeout == 0.0:
            if timeout:
                time.sleep(min(timeout, 0.002))
            return None
        time.sleep(self.delay_s)
        msg = self.frames.pop(0)
        msg.timestamp = time.time()  # its kernel arrival: it came late, the master was awake
        return msg


def _world_master(frames, delay_s: float):  # noqa: ANN001, ANN202
    from firmware_py.cia402_io import Cia402BusIO
    from firmware_py.runtime import Counters

    sc = parse_scenario({"name": "cia402-wait", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402"}})
    bus = _ScriptedBus(frames, delay_s)
    events = []
    io = Cia402BusIO(bus, Counters(), sc.bus, event=events.append, period_s=0.001)
    io.world, io.started, io.answer_wait_s = True, True, 0.02
    return io, bus, events


def _tpdo1(node: int, position: int) -> can.Message:
    return can.Message(arbitration_id=co.TPDO1_BASE + node, data=co.encode_tpdo1(0x0237, position),
                       is_extended_id=False)


def test_world_clock_master_waits_for_a_late_answer_and_uses_it():
    """World clock: the answers to a SYNC that come after the wall-clock budget (0.75 T; here 2 ms each, the
    emulator descheduled meanwhile, or the master itself) are the world's pause, not a miss: the pair is this
    cycle's sample, nothing is stale, and the tick source is told how far to move its grid (before: answers after
    the budget were counted encoder_stale, and two in a row faulted the master after its own 8-9 ms stall)."""
    io, bus, _ = _world_master([_tpdo1(2, 100), _tpdo1(3, 200)], delay_s=0.002)
    io.cycle()
    assert bus.sent == [co.SYNC_ID]
    assert io.fresh and io.sample_index == 0 and io.positions == (100, 200)
    assert io.c.encoder_stale == 0 and io.silent_cycles == 0
    assert io.world_wait_ns > 0  # the cycle ran past the budget: the next SYNC is one period after it


def test_world_clock_master_gives_up_after_the_dead_bound_awake():
    """No answer for answer_wait_s observed awake: no sample (a miss), told once; the next cycle's SYNC is sent and
    the late pair of the silent SYNC, when it comes, is not taken for the newer SYNC's sample."""
    io, bus, events = _world_master([], delay_s=0.0)
    io.cycle()
    assert not io.fresh and io.silent_cycles == 1
    assert events == ["cia402: no answer to SYNC for 20 ms observed awake (world clock: the emulator-dead bound)"]
    bus.frames = [_tpdo1(2, 100), _tpdo1(3, 200), _tpdo1(2, 101), _tpdo1(3, 201)]
    io.cycle()
    assert bus.sent == [co.SYNC_ID, co.SYNC_ID]
    assert io.fresh and io.sample_index == 1 and io.positions == (101, 201)  # the second SYNC's pair
