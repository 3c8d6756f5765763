"""The emulator loop's wake-up rules, deterministic (issue 22 item 6: the emulator at a fraction of its CPU).

plant_emulator.realtime asks a profile's watchdog_due() only after a frame or a check, calls check_watchdog() only
once a watchdog can be due (or after a frame), and lets a T/4 watch wake-up that finds nothing due go back to
sleep at once. That is the same behaviour only if every profile keeps its side of the contract: check_watchdog(w)
does nothing and returns False for any w before watchdog_due() - 2 us, and acts once w passes it. Checked here on
each two-link profile with its dues driven by frames, on a fake world time; and the send's spin margin
(SpinMargin) on made-up timer latencies.
"""

from __future__ import annotations

import contextlib
import struct

import can
import pytest

from can_dbc import cia402 as co
from can_dbc import codec
from can_dbc import odrive as od
from hil_contracts.scenario import parse_scenario
from plant_emulator.process import EmulatorProcess
from plant_emulator.realtime import SPIN_ABOVE_S, SPIN_DECAY_S, SPIN_MIN_S, SpinMargin
from tests.helpers import virtual_bus_pair

MARGIN_S = 2e-6  # the loop's: check_watchdog is skipped only before watchdog_due() - MARGIN_S


def _msg(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _quiet_until_due(prof, sent: list, w0: float) -> float:  # noqa: ANN001
    """From world w0 to just before the profile's due: no check does anything; returns the due."""
    due = prof.watchdog_due()
    assert w0 < due < w0 + 1.0, "the profile was meant to have a watchdog running, due after w0"
    before = (len(sent), prof.c.as_dict(), prof.watchdog)
    for k in range(50):
        w = w0 + (due - MARGIN_S - w0) * k / 49
        assert prof.check_watchdog(w, True) is False, (w, due)
    assert (len(sent), prof.c.as_dict(), prof.watchdog) == before  # nothing sent, counted or changed
    assert prof.watchdog_due() == due
    return due


@contextlib.contextmanager
def _profile(sc_dict: dict):  # noqa: ANN202
    """The scenario's profile in an EmulatorProcess on a virtual bus, and the list of the frames it sends."""
    with virtual_bus_pair(sc_dict["name"]) as (bus, _):
        emu = EmulatorProcess(parse_scenario(sc_dict), bus)
        sent: list[tuple[int, bytes]] = []
        emu._send = lambda fid, data: sent.append((fid, data))  # every frame the profile sends, in order
        yield emu.profile, sent


@pytest.mark.unit
def test_bsm_hil_watchdog_does_nothing_before_its_due_and_trips_after():
    with _profile({"name": "wd-bsm", "controller": {"rate_hz": 1000}}) as (prof, sent):
        prof.host.started = True
        prof.host.m_last = 0
        prof.host.sample_world[0] = 0.0
        cmd = codec.encode_torque(0.1, 0.2, 0, 0, codec.FLAG_ENABLED)
        assert prof.frame(_msg(codec.TORQUE_ID, cmd), 0.0105, 0.0) != 0
        due = _quiet_until_due(prof, sent, 0.0105)
        assert prof.check_watchdog(due + 1e-6, True) is True and prof.watchdog == codec.WATCHDOG_TRIPPED


@pytest.mark.unit
def test_odrive_axes_watchdogs_do_nothing_before_their_due_and_trip_after():
    with _profile({"name": "wd-od", "controller": {"rate_hz": 1000}, "bus": {"profile": "odrive-cansimple"}}) as (
            prof, sent):
        n0, n1 = (ax.node_id for ax in prof.axes)
        closed = od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL)
        for n, t in ((n0, 0.001), (n1, 0.004)):  # axis 1 fed later: axis 0's watchdog is the due one
            prof.frame(_msg(od.arb_id(n, od.SET_AXIS_STATE), closed), t, t)
            prof.frame(_msg(od.arb_id(n, od.SET_INPUT_TORQUE), od.encode_set_input_torque(0.1)), t, t)
        due = _quiet_until_due(prof, sent, 0.004)
        assert prof.check_watchdog(due + 1e-6, True) is True
        assert [ax.closed_loop for ax in prof.axes] == [False, True]  # the one past its due, alone


@pytest.mark.unit
def test_cia402_watches_and_heartbeats_do_nothing_before_their_due_and_act_after():
    with _profile({"name": "wd-cia", "controller": {"rate_hz": 1000}, "bus": {"profile": "cia402"}}) as (prof, sent):
        node = prof.nodes[0]
        nid = node.id
        sdo = struct.pack("<BHB4s", 0x2F, 0x6060, 0, bytes((co.MODE_CST, 0, 0, 0)))
        prof.frame(_msg(co.SDO_RX_BASE + nid, sdo), 0.0, 0.0)
        prof.frame(_msg(co.SDO_RX_BASE + nid, struct.pack("<BHB4s", 0x2B, 0x1017, 0, (5).to_bytes(4, "little"))),
                   0.0, 0.0)  # heartbeat every 5 ms
        prof.frame(_msg(co.SDO_RX_BASE + nid, struct.pack("<BHB4s", 0x23, 0x1006, 0, (1000).to_bytes(4, "little"))),
                   0.0, 0.0)  # SYNC period 1 ms: the SYNC watch 3 ms
        prof.frame(_msg(co.NMT_ID, bytes((co.NMT_START, nid))), 0.0, 0.0)
        for cw in (co.CW_SHUTDOWN, co.CW_SWITCH_ON, co.CW_ENABLE_OPERATION):
            prof.frame(_msg(co.RPDO1_BASE + nid, co.encode_rpdo1(cw, 0)), 0.0001, 0.0001)
        assert prof.enabled()[0]
        w, tripped = 0.0002, False
        prof.check_watchdog(w, True)  # the nodes' first heartbeats, due at their boot
        for _ in range(10):  # heartbeats at their dues, then the SYNC watch's fault (no SYNC since the NMT start)
            due = _quiet_until_due(prof, sent, w)
            n_sent = len(sent)
            tripped = prof.check_watchdog(due + 1e-6, True)
            assert len(sent) > n_sent  # a heartbeat or the EMCY went out at its due
            w = due + 1e-6
            if tripped:
                break
        assert tripped and node.state == co.FAULT and node.error_code == co.EMCY_SYNC


@pytest.mark.unit
def test_the_spin_margin_follows_the_timer_latency_within_its_bounds():
    spin_max = 60e-6
    m = SpinMargin(spin_max)
    assert m.woke(15e-6) == pytest.approx(spin_max)  # at first the full margin, forgetting 20 ns a send
    for _ in range(5000):
        margin = m.woke(15e-6)
    assert margin == pytest.approx(15e-6 + SPIN_ABOVE_S)  # a timer 15 us late: woken 25 us early
    assert m.woke(30e-6) == pytest.approx(30e-6 + SPIN_ABOVE_S)  # a later wake-up raises it at once
    assert m.woke(0.0) == pytest.approx(30e-6 - SPIN_DECAY_S + SPIN_ABOVE_S)  # and it forgets it slowly
    assert m.woke(1e-3) == spin_max  # never more than spin_max
    for _ in range(10000):
        margin = m.woke(1e-6)
    assert margin == SPIN_MIN_S  # never less than 20 us
