"""Every emulated drive is a device of its own (issue 22 item 2): an ODrive axis in closed loop, or a CiA 402 node
in OPERATION ENABLED, applies its own joint's torque whatever the other drive does, and one that disarms takes
only its own torque off. The frame-level surface the realtime loop calls (plant_emulator.drive_profiles); the
real-process proof against canopen's BaseNode402 is tests/test_cia402_master.py."""

from __future__ import annotations

import can
import pytest

from can_dbc import odrive as od
from hil_contracts.scenario import parse_scenario
from plant_emulator.drive_profiles import OFF, TORQUE
from plant_emulator.process import EmulatorProcess
from tests.helpers import virtual_bus_pair


def _msg(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


@pytest.mark.unit
def test_one_odrive_axis_in_closed_loop_alone_drives_its_joint():
    sc = parse_scenario({"name": "odrive-alone", "controller": {"rate_hz": 1000},  # (10 kHz: not on 1 Mbit/s)
                         "bus": {"profile": "odrive-cansimple"}})
    with virtual_bus_pair("odrive-alone") as (bus, _):
        prof = EmulatorProcess(sc, bus).profile
        n0, n1 = sc.bus.node_ids
        closed = od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL)
        torque_mode = od.encode_set_controller_mode(od.CONTROL_MODE_TORQUE, od.INPUT_MODE_PASSTHROUGH)
        prof.frame(_msg(od.arb_id(n0, od.SET_AXIS_STATE), closed), 0.0, 0.0)
        prof.frame(_msg(od.arb_id(n0, od.SET_CONTROLLER_MODE), torque_mode), 0.0, 0.0)
        assert prof.frame(_msg(od.arb_id(n0, od.SET_INPUT_TORQUE), od.encode_set_input_torque(0.5)), 0.0, 0.0) == TORQUE
        g = sc.bus.direction[0] * sc.bus.gear_ratio[0]
        assert prof.tau == pytest.approx((0.5 * g, 0.0)) and prof.start_ok  # axis 1 still IDLE: the plant starts
        prof.frame(_msg(od.arb_id(n1, od.SET_AXIS_STATE), closed), 0.0, 0.0)
        prof.frame(_msg(od.arb_id(n1, od.SET_CONTROLLER_MODE), torque_mode), 0.0, 0.0)
        prof.frame(_msg(od.arb_id(n1, od.SET_INPUT_TORQUE), od.encode_set_input_torque(0.25)), 0.0, 0.0)
        assert prof.frame(_msg(od.arb_id(n0, od.SET_AXIS_STATE), od.encode_set_axis_state(od.AXIS_STATE_IDLE)),
                          0.0, 0.0) == OFF
        g1 = sc.bus.direction[1] * sc.bus.gear_ratio[1]
        assert prof.torque_kept() == pytest.approx((0.0, 0.25 * g1))  # axis 0 off, axis 1 keeps its torque


@pytest.mark.unit
def test_a_drive_family_imports_nothing_above_it_and_plant_emulator_has_no_import_cycle():
    """issue 22 item 8: a profile gets the narrow DriveHost (plant, send, event log, counters, sample timeline),
    never the EmulatorProcess; no module of plant_emulator imports one that (indirectly) imports it back, counting
    TYPE_CHECKING and function-level imports too."""
    import ast
    from pathlib import Path

    pkg = Path(__file__).resolve().parents[1] / "plant_emulator"
    graph: dict[str, set[str]] = {}
    for f in pkg.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "plant_emulator":
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("plant_emulator."):
                deps.add(node.module.split(".")[1])
        graph[f.stem] = deps
    for family in ("drive_profiles", "odrive_drive", "cia402_drive"):
        assert not graph[family] & {"process", "realtime", "__main__"}, (family, graph[family])

    def reach(m: str, seen: set[str]) -> set[str]:
        for d in graph.get(m, ()):
            if d not in seen:
                seen.add(d)
                reach(d, seen)
        return seen

    cycles = [m for m in graph if m in reach(m, set())]
    assert cycles == [], {m: sorted(graph[m]) for m in cycles}


def _n_joint_host(bus, sent: list):  # noqa: ANN001, ANN202 - an ArmBusConfig; a DriveHost
    """A profile's DriveHost for an N-joint bus (no plant: the frame-level surface only); frames into `sent`."""
    import types

    from hil_contracts.scenario import SensorConfig
    from plant_emulator.drive_host import DriveHost, EmuCounters

    sc = types.SimpleNamespace(bus=bus, sensors=SensorConfig(encoder_cpr=1 << 17),
                               controller=types.SimpleNamespace(rate_hz=500.0))
    return DriveHost(sc, 2e-3, None, EmuCounters(), lambda f, d: sent.append((f, d)), lambda t: None)


@pytest.mark.unit
def test_six_cia402_nodes_of_an_n_joint_bus_are_six_independent_drives(tmp_path):
    """issue 24 item 4: the CiA 402 profile with one node per joint of a 6-joint scenario's bus (hil_contracts.
    arm_bus): node 5 alone brought up (NMT start, CST over SDO, the enable sequence over RPDO1) applies its own
    joint's torque and nothing else; a SYNC is answered by the operational node alone, with its own joint's
    position; the lockstep cycle completes only once every node's RPDO1 is in."""
    import struct

    from can_dbc import cia402 as co
    from hil_contracts.arm_bus import parse_arm_bus
    from plant_emulator.cia402_drive import Cia402Drive

    sent: list[tuple[int, bytes]] = []
    bus = parse_arm_bus({"profile": "cia402", "gear_ratio": [2, 2, 2, 2, 3, 2]}, 6)
    prof = Cia402Drive(_n_joint_host(bus, sent))
    assert [n.id for n in prof.nodes] == [2, 3, 4, 5, 6, 7] and prof.tau == (0.0,) * 6
    node, j = 6, 4
    prof.frame(_msg(co.NMT_ID, bytes((co.NMT_START, node))), 0.0, 0.0)
    prof.frame(_msg(co.SDO_RX_BASE + node, struct.pack("<BHB4s", 0x2F, 0x6060, 0, bytes((co.MODE_CST, 0, 0, 0)))),
               0.0, 0.0)
    for cw in (co.CW_SHUTDOWN, co.CW_SWITCH_ON, co.CW_ENABLE_OPERATION):
        code = prof.frame(_msg(co.RPDO1_BASE + node, co.encode_rpdo1(cw, 0)), 0.0, 0.0)
    assert prof.enabled() == (False, False, False, False, True, False)
    code = prof.frame(_msg(co.RPDO1_BASE + node, co.encode_rpdo1(co.CW_ENABLE_OPERATION, 250)), 0.001, 0.0)
    rated = prof.nodes[j].rated_torque_nm
    assert code == TORQUE and prof.tau == pytest.approx((0, 0, 0, 0, 0.25 * rated * 3, 0))
    sent.clear()
    prof.frame(_msg(co.SYNC_ID, b""), 0.002, 0.0)
    prof.send_counts((0, 0, 0, 0, 1000, 0), 1)
    tpdo = [(f, co.decode_tpdo1(d)) for f, d in sent if co.TPDO1_BASE < f < co.TPDO1_BASE + 0x80]
    assert [f for f, _ in tpdo] == [co.TPDO1_BASE + node]          # only the operational node answers the SYNC
    assert tpdo[0][1][1] == round(1000 * 3 * bus.encoder_increments / (1 << 17))  # its own joint, its own gear
    got = [False] * 6
    from plant_emulator.drive_host import pair_complete

    assert [pair_complete(got, i, prof.c) for i in range(6)] == [False] * 5 + [True]


@pytest.mark.unit
def test_six_odrive_axes_of_an_n_joint_bus_are_six_independent_drives():
    """issue 24 item 4: ODrive, one axis per joint of a 6-joint bus: axis 3 alone in closed loop applies its own
    joint's torque; each axis' estimates are its own joint's counts and velocity; disarming it takes only its
    torque off."""
    from hil_contracts.arm_bus import parse_arm_bus
    from plant_emulator.odrive_drive import OdriveDrive

    sent: list[tuple[int, bytes]] = []
    bus = parse_arm_bus({"profile": "odrive-cansimple", "node_ids": [10, 11, 12, 13, 14, 15],
                         "direction": [1, 1, 1, -1, 1, 1]}, 6)
    prof = OdriveDrive(_n_joint_host(bus, sent))
    assert [a.node_id for a in prof.axes] == [10, 11, 12, 13, 14, 15]
    n = 13  # joint 3, its motor reversed
    prof.frame(_msg(od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL)),
               0.0, 0.0)
    prof.frame(_msg(od.arb_id(n, od.SET_CONTROLLER_MODE),
                    od.encode_set_controller_mode(od.CONTROL_MODE_TORQUE, od.INPUT_MODE_PASSTHROUGH)), 0.0, 0.0)
    assert prof.frame(_msg(od.arb_id(n, od.SET_INPUT_TORQUE), od.encode_set_input_torque(0.5)), 0.0, 0.0) == TORQUE
    assert prof.tau == pytest.approx((0, 0, 0, -0.5, 0, 0)) and prof.start_ok and not prof.both_closed_loop()
    sent.clear()
    prof.send_counts((0, 0, 0, 1 << 16, 0, 0), 0, (0, 0, 0, 2.0, 0, 0))
    est = {fid: od.decode_encoder_estimates(d) for fid, d in sent}
    assert len(est) == 6 and est[od.arb_id(n, od.GET_ENCODER_ESTIMATES)] == pytest.approx((-0.5, -2.0 / od.TWO_PI))
    assert est[od.arb_id(10, od.GET_ENCODER_ESTIMATES)] == (0.0, 0.0)
    assert prof.frame(_msg(od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(od.AXIS_STATE_IDLE)),
                      0.0, 0.0) == OFF
    assert prof.torque_kept() == (0.0,) * 6


class _Decoupled:
    """A test arm of n independent unit inertias without gravity (q'' = tau - xi): no Pinocchio needed."""

    def __init__(self, n: int) -> None:
        import numpy as np

        self.n, self.joint_names, self._np = n, tuple(f"j{i}" for i in range(n)), np

    def accel(self, q, dq, r):  # noqa: ANN001, ANN201, ARG002
        return list(r)

    def accel_array(self, q, dq, r):  # noqa: ANN001, ANN201, ARG002
        return self._np.asarray(r, dtype=float)


@pytest.mark.integration
def test_six_odrive_axes_in_lockstep_around_the_n_joint_plant(tmp_path):
    """plant_emulator.lockstep_n: the 6-joint UR5 scenario's bus as six ODrive axes (250 Hz: 41 % of 1 Mbit/s),
    a minimal master on a virtual bus (closed loop and torque mode per axis, then per tick: the six estimates in,
    six Set_Input_Torque out); each cycle advances the plant one period and each joint moves with its own torque."""
    import threading

    from hil_contracts.scenario import load_scenario
    from plant_emulator.lockstep_n import LockstepN
    from tests.helpers import ROOT

    text = (ROOT / "config" / "arm" / "ur5-1k.yaml").read_text().replace("  rate_hz: 1000\n  xi0",
                                                                        "  rate_hz: 250\n  xi0")
    (tmp_path / "urdf").symlink_to(ROOT / "config" / "arm" / "urdf")
    path = tmp_path / "six.yaml"
    assert "plant:\n  rate_hz: 10000\n" in text
    path.write_text(text.replace("plant:\n  rate_hz: 10000\n", "plant:\n  rate_hz: 10000\n  disturbance_scale: 0.0\n")
                    + "bus: {profile: odrive-cansimple}\n")
    sc = load_scenario(path)
    want = (1.0, -1.0, 0.5, -0.5, 2.0, -2.0)
    ticks = 4
    with virtual_bus_pair("lockstep-n") as (emu_bus, master):
        emu = LockstepN(sc, emu_bus, arm=_Decoupled(6))
        done: list[bool] = []
        th = threading.Thread(target=lambda: done.append(emu.run(ticks, stall_timeout_s=10.0)), daemon=True)
        th.start()
        nodes = sc.bus.node_ids
        for n in nodes:
            master.send(_msg(od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(
                od.AXIS_STATE_CLOSED_LOOP_CONTROL)))
            master.send(_msg(od.arb_id(n, od.SET_CONTROLLER_MODE), od.encode_set_controller_mode(
                od.CONTROL_MODE_TORQUE, od.INPUT_MODE_PASSTHROUGH)))
        est_ids = {od.arb_id(n, od.GET_ENCODER_ESTIMATES) for n in nodes}
        for _ in range(ticks):
            seen: set[int] = set()
            while seen != est_ids:
                m = master.recv(10.0)
                assert m is not None, "no estimates from the emulated axes"
                if m.arbitration_id in est_ids:
                    seen.add(m.arbitration_id)
            for n, t in zip(nodes, want, strict=True):
                master.send(_msg(od.arb_id(n, od.SET_INPUT_TORQUE), od.encode_set_input_torque(t)))
        th.join(10.0)
    assert done == [True] and len(emu.torques) == ticks
    assert all(t == pytest.approx(want) for t in emu.torques)   # gear 1, direction +1: joint torque = motor torque
    gained = emu.drive.plant.dq - [p.dq0 for p in sc.joint_plant]  # unit inertias, no gravity, no disturbance
    assert all((v > 0) == (w > 0) and v != 0 for v, w in zip(gained, want, strict=True)), gained


@pytest.mark.integration
def test_six_cia402_nodes_in_lockstep_around_the_n_joint_plant(tmp_path):
    """plant_emulator.lockstep_n with six CiA 402 nodes (the UR5 scenario at 500 Hz: 67 % of 1 Mbit/s): a minimal
    master (NMT start, CST over SDO, the enable sequence over RPDO1 per node; then per tick SYNC, the six TPDO1s
    in, six RPDO1s out); each cycle's torques are the nodes' own, and each joint moves with its own."""
    import struct
    import threading

    from can_dbc import cia402 as co
    from hil_contracts.scenario import load_scenario
    from plant_emulator.lockstep_n import LockstepN
    from tests.helpers import ROOT

    text = (ROOT / "config" / "arm" / "ur5-1k.yaml").read_text().replace("  rate_hz: 1000\n  xi0",
                                                                        "  rate_hz: 500\n  xi0")
    (tmp_path / "urdf").symlink_to(ROOT / "config" / "arm" / "urdf")
    path = tmp_path / "six.yaml"
    path.write_text(text.replace("plant:\n  rate_hz: 10000\n", "plant:\n  rate_hz: 10000\n  disturbance_scale: 0.0\n")
                    + "bus: {profile: cia402, gear_ratio: [100, 100, 100, 100, 100, 100]}\n")
    sc = load_scenario(path)
    permille = (100, -100, 50, -50, 200, -200)
    ticks = 4
    with virtual_bus_pair("lockstep-n-cia") as (emu_bus, master):
        emu = LockstepN(sc, emu_bus, arm=_Decoupled(6))
        done: list[bool] = []
        th = threading.Thread(target=lambda: done.append(emu.run(ticks, stall_timeout_s=10.0)), daemon=True)
        th.start()
        nodes = sc.bus.node_ids
        for n in nodes:  # the nodes one after the other, as a master may
            master.send(_msg(co.NMT_ID, bytes((co.NMT_START, n))))
            master.send(_msg(co.SDO_RX_BASE + n, struct.pack("<BHB4s", 0x2F, 0x6060, 0,
                                                             bytes((co.MODE_CST, 0, 0, 0)))))
            for cw in (co.CW_SHUTDOWN, co.CW_SWITCH_ON, co.CW_ENABLE_OPERATION):
                master.send(_msg(co.RPDO1_BASE + n, co.encode_rpdo1(cw, 0)))
        tpdo_ids = {co.TPDO1_BASE + n for n in nodes}
        for _ in range(ticks):
            master.send(_msg(co.SYNC_ID, b""))
            seen: set[int] = set()
            while seen != tpdo_ids:
                m = master.recv(10.0)
                assert m is not None, "no TPDO1 from the emulated nodes"
                if m.arbitration_id in tpdo_ids:
                    seen.add(m.arbitration_id)
            for n, t in zip(nodes, permille, strict=True):
                master.send(_msg(co.RPDO1_BASE + n, co.encode_rpdo1(co.CW_ENABLE_OPERATION, t)))
        th.join(10.0)
    assert done == [True] and len(emu.torques) == ticks
    rated = emu.profile.nodes[0].rated_torque_nm  # 0x6076 as the EDS gives it (the node's own, not the scenario's)
    assert all(t == pytest.approx([p * rated * 100 / 1000.0 for p in permille]) for t in emu.torques)  # gear 100
    gained = emu.drive.plant.dq - [p.dq0 for p in sc.joint_plant]
    assert all((v > 0) == (w > 0) and v != 0 for v, w in zip(gained, permille, strict=True)), gained
