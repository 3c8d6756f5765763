"""The N-node ODrive emulator (plant_emulator.realtime_n) and host stalls, on a fake clock: deterministic.

Why: on this host 3 ODrive axes held 4 of 5 runs twice; once one axis' 20 ms watchdog expired in a 20 ms stall of
the whole host while the others stayed armed. The two-link emulator judges such a stall as a world pause (the
world does not advance while the emulator could not run: plant_emulator.world_clock), so a host stall never trips
a watchdog there; realtime_n now uses the same clock and rule. Here the loop runs against a scripted controller on
a fake monotonic clock (1 us per read, a receive's timeout elapses at once), a stall is 20 ms that pass at one
point of the loop, and the test checks: a stall of the host in the sample's sends, or in a frame's handling, is a
world pause and no axis' watchdog trips; a controller that really falls silent trips every axis' watchdog.
"""

from __future__ import annotations

import dataclasses
import types

import can
import pytest

from can_dbc import odrive as od
from tests.helpers import CONFIG

pytest.importorskip("pinocchio")

EPOCH = 1.7e9
ANSWER_S = 300e-6  # the scripted controller's Set_Input_Torque, this long after each axis' estimate


class FakeTime:
    """time.monotonic / time.time / time.perf_counter of the emulator's modules: 1 us passes per read."""

    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        self.now += 1e-6
        return self.now

    def time(self) -> float:
        return EPOCH + self.monotonic()

    perf_counter = monotonic


class ScriptedController:
    """The emulator's bus: every estimate is answered by a zero torque to its axis ANSWER_S later (until `silent_at`
    samples); the host stalls `stall_s` once, at sample `stall_at`, in the frame `where` says."""

    def __init__(self, clock: FakeTime, stall_at: int, where: str, stall_s: float = 0.020,
                 silent_at: int | None = None) -> None:
        self.clock, self.stall_at, self.where, self.stall_s, self.silent_at = clock, stall_at, where, stall_s, silent_at
        self.queue: list[tuple[float, can.Message]] = []
        self.samples = 0  # complete sets of estimates sent
        self.first_node: int | None = None
        self.channel_info = "scripted"

    def _stall(self) -> None:
        self.clock.now += self.stall_s
        self.stall_at = -1  # once

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002
        node, cmd = od.split_id(msg.arbitration_id)
        if cmd == od.HEARTBEAT and self.where == "heartbeat" and 0 < self.stall_at <= self.samples:
            self._stall()
        if cmd != od.GET_ENCODER_ESTIMATES:
            return
        if self.first_node is None or node == self.first_node:
            self.first_node = node
            self.samples += 1
            if self.where == "sends" and self.samples == self.stall_at:
                self._stall()  # after the first axis' estimate, before the others' (the sample's sends)
        if self.silent_at is None or self.samples < self.silent_at:
            self.queue.append((self.clock.now + ANSWER_S, can.Message(
                arbitration_id=od.arb_id(node, od.SET_INPUT_TORQUE), data=od.encode_set_input_torque(0.0),
                is_extended_id=False)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        c = self.clock
        timeout = 0.0 if timeout is None else timeout
        if self.queue and self.queue[0][0] <= c.now + timeout:
            at, msg = self.queue.pop(0)
            c.now = max(c.now, at)
            if self.where == "torque" and self.samples == self.stall_at:
                self._stall()  # read, then the host stops before this process handles it
            msg.timestamp = EPOCH + at
            return msg
        c.now += timeout
        return None


def _run(monkeypatch: pytest.MonkeyPatch, **script: object) -> dict:
    from hil_contracts.scenario import load_scenario
    from plant_emulator import realtime_n, world_clock
    from plant_emulator.realtime_n import RealtimeN
    from tests.test_arm_drives import _Decoupled

    clock = FakeTime()
    fake = types.SimpleNamespace(monotonic=clock.monotonic, time=clock.time, perf_counter=clock.perf_counter)
    monkeypatch.setattr(realtime_n, "time", fake)
    monkeypatch.setattr(world_clock, "time", fake)
    sc = load_scenario(CONFIG / "arm" / "puma-odrive.yaml")
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=0.2))
    bus = ScriptedController(clock, **script)
    emu = RealtimeN(sc, bus, arm=_Decoupled(sc.n))
    for ax in emu.profile.axes:  # armed as the controller's start-up leaves them (its frames: test_arm_drives.py)
        ax.state, ax.control_mode, ax.last_feed = od.AXIS_STATE_CLOSED_LOOP_CONTROL, od.CONTROL_MODE_TORQUE, 0.0
    info = emu.run_realtime(lambda: False)
    info["trips"] = [a.trips for a in emu.profile.axes]
    return info


@pytest.mark.parametrize("where,at", [("sends", 3), ("sends", 40), ("torque", 40), ("heartbeat", 40)])
def test_a_whole_host_stall_is_a_world_pause_and_trips_no_watchdog(monkeypatch, where, at):
    info = _run(monkeypatch, stall_at=at, where=where)
    assert info["trips"] == [0, 0, 0] and info["watchdog_trips"] == 0, info
    assert info["world_pauses"] >= 1 and 0.015 <= info["world_paused_s"] <= 0.025, info  # the stall, not more
    assert info["samples_sent"] >= 100  # the world covered its 0.2 s at 500 Hz after the stall


def test_without_a_stall_the_world_does_not_pause(monkeypatch):
    info = _run(monkeypatch, stall_at=-1, where="sends")
    assert info["world_pauses"] == 0 and info["trips"] == [0, 0, 0] and info["samples_sent"] >= 100, info


def test_a_controller_that_falls_silent_trips_every_axis_watchdog(monkeypatch):
    """A real silence is not a pause: the emulator sleeps until the deadline, on time, and every axis trips."""
    info = _run(monkeypatch, stall_at=-1, where="sends", silent_at=40)
    assert info["trips"] == [1, 1, 1] and info["world_pauses"] == 0, info
