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
import time
import types

import can
import pytest

from can_dbc import odrive as od
from tests.helpers import CONFIG

pytest.importorskip("pinocchio")

# the fake epoch is the real one's offset from CLOCK_MONOTONIC: plant_emulator.world_clock is compiled (its `time` is
# not patched) and turns a frame's epoch stamp into the monotonic arrival with the real offset, so this one keeps the
# scripted frames' arrivals where the script put them (with 1.7e9 every arrival was days early: each torque acted
# the instant it was read, and the arrival + delay_down rule was not under test)
EPOCH = time.time() - time.monotonic()
ANSWER_S = 300e-6  # the scripted controller's Set_Input_Torque, this long after each axis' estimate
LSB = 1.0 / 128  # puma-odrive.yaml's torque LSB: k x LSB is exact in f32
EXTRA_NM = 2.0  # the scripted second command (extra_at)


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
                 silent_at: int | None = None, numbered: bool = False, extra_at: int = -1) -> None:
        self.clock, self.stall_at, self.where, self.stall_s, self.silent_at = clock, stall_at, where, stall_s, silent_at
        self.numbered = numbered  # answer sample k with k x LSB N m (so the emulator's log names the tick acting)
        self.extra_at = extra_at  # after sample extra_at's answer, a second command to the first axis 1 ms on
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
                arbitration_id=od.arb_id(node, od.SET_INPUT_TORQUE),
                data=od.encode_set_input_torque((self.samples - 1) * LSB if self.numbered else 0.0),
                is_extended_id=False)))
            if self.samples - 1 == self.extra_at and node == self.first_node:
                self.queue.append((self.clock.now + 1e-3, can.Message(
                    arbitration_id=msg.arbitration_id - od.GET_ENCODER_ESTIMATES + od.SET_INPUT_TORQUE,
                    data=od.encode_set_input_torque(EXTRA_NM), is_extended_id=False)))
            self.queue.sort(key=lambda e: e[0])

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


def _run(monkeypatch: pytest.MonkeyPatch, step_s: float = 0.0, rows: list | None = None, **script: object) -> dict:
    """The loop for 0.2 s against the script; `step_s`: the fake time one RK4 step of the plant costs (the
    emulator's integration on a loaded host); `rows`: filled with the emulator's log."""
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
    if step_s:
        plant = emu.drive.plant
        rk4 = plant._rk4

        def costly(t: float, dt: float) -> None:
            clock.now += step_s
            rk4(t, dt)

        monkeypatch.setattr(plant, "_rk4", costly)
    for ax in emu.profile.axes:  # armed as the controller's start-up leaves them (its frames: test_arm_drives.py)
        ax.state, ax.control_mode, ax.last_feed = od.AXIS_STATE_CLOSED_LOOP_CONTROL, od.CONTROL_MODE_TORQUE, 0.0
    info = emu.run_realtime(lambda: False)
    info["trips"] = [a.trips for a in emu.profile.axes]
    if rows is not None:
        rows += emu.rows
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


def _ticks_acting(rows: list, n: int = 3) -> list[tuple[int, ...]]:
    """Per emulator row m (the truth at sample m and the torque acting after it): how many ticks before m-1 the
    acting torque of each axis was computed (0: tick m-1's, the answer to the sample before, as in the sim)."""
    return [tuple(round(m - 1 - tau / LSB) for tau in row[1 + 2 * n:]) for m, row in enumerate(rows) if m >= 2]


@pytest.mark.parametrize("step_us", [80, 95])
def test_every_answer_acts_before_the_next_sample_however_long_the_plant_takes(monkeypatch, step_us):
    """The VIOLATED runs' mechanism: the emulator integrated a period's plant only at the next sample's send, after
    the spin to it, so on a loaded host (20 RK4 steps a period at 80-95 us each: 1.6-1.9 ms of a 2 ms period) the
    controller's answer came in while the emulator was integrating the next period and acted a period late (80 us),
    or the answers queued faster than one frame a period was read and fell 67 periods behind in 0.2 s (95 us), with
    no world pause, no miss and no stale sample anywhere. Now the plant is integrated in the loop's idle wake-ups,
    up to what the frames already read decide, and every answer acts before the next sample is taken."""
    rows: list = []
    info = _run(monkeypatch, step_s=step_us * 1e-6, rows=rows, stall_at=-1, where="sends", numbered=True)
    assert len(rows) >= 100 and info["trips"] == [0, 0, 0], info
    late = [(m + 2, lag) for m, lag in enumerate(_ticks_acting(rows)) if lag != (0, 0, 0)]
    assert late == [], late[:5]
    assert info["torques_late"] == 0, info


def test_a_plant_slower_than_real_time_pauses_the_world_instead_of_delaying_the_answers(monkeypatch):
    """30 RK4 steps' cost a period (150 us each: 3 ms of work per 2 ms period): the emulator cannot keep real time;
    its late sends are world pauses (the world runs slower than the wall clock), and the answers still act on time."""
    rows: list = []
    info = _run(monkeypatch, step_s=150e-6, rows=rows, stall_at=-1, where="sends", numbered=True)
    assert info["world_pauses"] >= 10 and info["trips"] == [0, 0, 0], info
    assert all(lag == (0, 0, 0) for lag in _ticks_acting(rows)) and info["torques_late"] == 0, info


def test_a_command_after_the_period_was_integrated_rolls_it_back_and_acts_at_its_instant(monkeypatch):
    """The period to the next sample is integrated once the answer is in; a second command 1 ms into the period
    (after that) must still act from its own arrival + delay_down, not from the next sample: the plant is rolled
    back and the period integrated again. Seen in the truth: the first joint's velocity at the next sample differs
    from the same run without the command by what 2 N m (over the answer's 0.39) gives over the rest of the period
    (unit inertias), where acting from the next sample would leave it equal."""
    base: list = []
    _run(monkeypatch, rows=base, stall_at=-1, where="sends", numbered=True)
    rows: list = []
    info = _run(monkeypatch, rows=rows, stall_at=-1, where="sends", numbered=True, extra_at=50)
    assert info["rollbacks"] == 1 and info["torques_late"] == 0, info
    assert rows[50] == pytest.approx(base[50], abs=1e-6)  # (the same run up to it: the fake clock's 1 us a read)
    d_dq = rows[51][4] - base[51][4]  # joint 1's velocity at sample 51: q'' = tau - disturbance
    acting_s = d_dq / (EXTRA_NM - 50 * LSB)
    assert 0.4e-3 < acting_s < 0.8e-3, acting_s  # from ~1.15 ms after sample 50's send to sample 51's instant


def test_a_frames_world_arrival_counts_the_pauses_up_to_its_arrival_only():
    """A frame read after a world pause was judged keeps the world instant it arrived at (one that arrived in the
    pause is at its start), not its arrival moved back by the whole pause."""
    from plant_emulator.realtime_n import PauseMarks
    from plant_emulator.world_clock import WorldClock

    marks = PauseMarks(WorldClock(0.0, 0.0005))
    assert marks.check(10.0, 9.99)  # 10 ms late: a pause from 9.99 to 10.0 (monotonic)
    assert marks.world_at(9.98) == pytest.approx(9.98)  # before it: untouched
    assert marks.world_at(9.995) == pytest.approx(9.99)  # in it: the pause's start
    assert marks.world_at(10.02) == pytest.approx(10.01)  # after it: 10 ms less
    marks.pause(10.05, 0.002)
    assert marks.world_at(9.98) == pytest.approx(9.98) and marks.world_at(10.06) == pytest.approx(10.048)
