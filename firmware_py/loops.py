"""The firmware's loop, read -> update -> write, and the tick sources that decide when a tick runs.

`run(fw, source)` is the whole loop (ros2_control's read/update/write); the policy of when to wake, what a late
wake-up means and when a silence is a fault lives in the source, apart:

- `WorldClockTicks` (emulation, the default for `bsm-hil run`): the emulator is the clock (ROS 2 use_sim_time:
  when the simulator stalls, everyone waits). A tick runs when a sample arrives (the law starts within tens of
  microseconds of its frame); a fallback tick 1.5 periods after the expected sample keeps commands and status
  going. Misses are counted in world time, from the samples' counters (a gap, or samples that queued while the
  controller itself was descheduled), never from a silence: a silent bus is a world that has paused. A silence
  the controller observed awake for longer than `dead_s` (50 ms) means the emulator is dead: FAULT
  ENCODER_TIMEOUT. Time the controller was itself descheduled is not counted (it could not observe it).
- `WallClockTicks` (a real drive, `--drive external`, the ODrive profile, or `--clock wall`): a fixed-rate clock
  phase-locked to the encoder stream (the first deadline 0.25 periods after the first frame, then nudged);
  a tick without a fresh sample is a miss; a host stall of `max_skipped` periods faults (OVERRUN_LIMIT).
  A SYNC master (cia402) is the bus's clock itself: in emulation (`world=True`) the world advances one period per
  SYNC (plant_emulator.realtime), so its own stall is a world pause, not a fault: no OVERRUN_LIMIT, a late SYNC's
  answer is used, the waits and watches count only the time it was awake; its stalls are listed (`stalls`).
- `LockstepTicks`: a tick on each accepted encoder frame (deterministic; bit-identical to the in-process sim).
"""

from __future__ import annotations

import sys
import time
from enum import Enum
from typing import TYPE_CHECKING

from can_dbc import codec
from hil_contracts.rt import FixedRateClock

if TYPE_CHECKING:
    from firmware_py.runtime import Firmware

PHASE_GAIN = 0.05       # wall clock: fraction of the phase error corrected per tick
PHASE_MAX_STEP = 0.02   # at most this fraction of a period per tick
OWN_STALL_S = 0.0005    # a wake-up later than this past its timeout is the controller's own stall


class ClockMode(Enum):
    WALL = "wall"
    WORLD = "world"


def run(fw: Firmware, source) -> None:  # noqa: ANN001 - a tick source below
    """read() -> update() -> write(), until stopped."""
    while not fw.stop:
        t = source.next()          # read(): wait as the source's policy says, drain the bus
        if t is None:
            if source.done:
                break
            continue
        deadline_ns, lateness_ns, now_epoch = t
        fw.tick(deadline_ns, lateness_ns, now_epoch)  # update() + write() (a native call, not a star-args one)


def _wait_first_frame(fw: Firmware) -> None:
    io = fw.io
    if getattr(io, "sync_master", False):
        return  # the controller produces SYNC (cia402): no frame comes before it, the loop is the bus's clock
    while not fw.stop and io.last_counter < 0:
        msg = io.bus.recv(0.05)
        if msg is not None:
            io.handle(msg)


class WallClockTicks:
    """Fixed-rate ticks phase-locked to the encoder stream; a tick without a fresh sample is a miss."""

    def __init__(self, fw: Firmware, duration_s: float | None = None, phase: float = 0.25,
                 world: bool = False, dead_s: float = 0.05) -> None:
        self.fw, self.phase, self.done = fw, phase, False
        # world: a SYNC master in emulation (the world follows our SYNC; our own stall pauses it)
        self.world = world and getattr(fw.io, "sync_master", False)
        self.stalls: list[tuple[float, float]] = getattr(fw.io, "stalls", []) if self.world else []
        _wait_first_frame(fw)
        arrival = time.monotonic_ns()
        fw.io.fresh = False  # that sample is consumed by the alignment
        # the last 150 us before a deadline are spun for a precise wake-up; a SYNC master on the world clock needs
        # none (the world advances one period per SYNC received, whenever it comes), and the spin was about a third
        # of its CPU (0.15 core at 1 kHz)
        spin_s = 0.0 if self.world else 150e-6
        self.clock = fw.clock = FixedRateClock(fw.period, spin_s=spin_s,
                                               start_ns=arrival + int(phase * fw.period * 1e9))
        self.end_ns = None if duration_s is None else self.clock.start_ns + int(duration_s * 1e9)
        self.target = phase * fw.period
        self.max_step = int(fw.period * 1e9 * PHASE_MAX_STEP)
        fw.recheck = fw.recheck_none if self.world else fw.recheck_wall  # world: no sample is newer than our SYNC
        if self.world:
            fw.io.world = True
            fw.io.answer_wait_s = dead_s
        # a SYNC master (cia402) reads by SYNC and waits for the answer: its sample is as old as its own SYNC,
        # so there is nothing to phase-lock to (and it is told the deadline: a late SYNC latches off the grid)
        self.phase_lock = not getattr(fw.io, "sync_master", False)
        self.read = fw.io.drain if self.phase_lock else fw.io.cycle

    def next(self) -> tuple[int, int, float] | None:
        fw, clock, io = self.fw, self.clock, self.fw.io
        if self.world and io.reanchor:
            # a blocking step of the drive management (start-up over SDO) ran in the last tick: the grid restarts
            # from now, that time was no stall (no SYNC was due: the drives were not yet in the cycle)
            io.reanchor = False
            clock.next_ns = time.monotonic_ns() + clock.period_ns
        timing = clock.wait()
        if self.end_ns is not None and timing.deadline_ns >= self.end_ns:
            self.done = True
            return None
        if clock.overruns != fw.overruns:
            fw.overruns = clock.overruns
            if timing.deadline_ns - fw._warned_ns > 1_000_000_000:  # throttled: at most 1/s
                fw._warned_ns = timing.deadline_ns
                print(f"firmware: overrun: {timing.missed} cycle(s) skipped, {fw.overruns} in all",
                      file=sys.stderr, flush=True)
        # a stall shows either as skipped deadlines or, when it hit during the sleep, as this tick's lateness
        stalled = timing.missed + (timing.woke_ns - timing.deadline_ns) // clock.period_ns
        own_s = 0.0
        if self.world:
            # our own stall: woke this long after the first deadline we slept for (a world pause: the world waits
            # for our SYNC; the drives' SYNC watch faults if they were awake through it)
            late_ns = timing.woke_ns - timing.deadline_ns + timing.missed * clock.period_ns
            if late_ns > OWN_STALL_S * 1e9:
                own_s = late_ns * 1e-9
                fw.io.own_stall(own_s, timing.woke_ns * 1e-9)
                # the world paused with us: its grid restarts at this late SYNC (a wake-up late out of the sleep
                # skips nothing, so the next tick would skip to the old grid and list the same stall again)
                clock.next_ns = timing.woke_ns + clock.period_ns
        elif stalled >= fw.cfg.max_skipped and fw.state == codec.STATE_ENABLED:
            fw._fault(codec.FAULT_OVERRUN_LIMIT, f"host stall: {stalled} control periods lost")
        if self.phase_lock:
            self.read()
        else:
            stalled_before = getattr(fw.io, "own_stalled_s", 0.0)
            self.read(timing.deadline_ns)
            if self.world:
                own_s = fw.io.own_stalled_s - stalled_before  # a sample is as old as the world saw it
                # the answers came late (the world paused meanwhile): the grid moves with the pause, so the next
                # SYNC is one period on in world time, not late (and no stall of ours is read into it)
                clock.next_ns += io.world_wait_ns
        now_epoch = time.time() - own_s if self.world else time.time()
        if io.fresh and self.phase_lock:
            # phase lock: keep the newest sample `phase` periods old at the tick, so that transport latency
            # variation within that margin never costs a sample
            err_ns = int(PHASE_GAIN * (now_epoch - io.rx_time - self.target) * 1e9)
            clock.next_ns -= max(-self.max_step, min(self.max_step, err_ns))
        return timing.deadline_ns, timing.woke_ns - timing.deadline_ns, now_epoch


class WorldClockTicks:
    """Ticks on samples (the emulator is the clock); a fallback tick when none came; a bounded silence."""

    def __init__(self, fw: Firmware, dead_s: float = 0.05, duration_s: float | None = None) -> None:
        self.fw, self.dead_ns, self.done = fw, int(dead_s * 1e9), False
        self.period_ns = int(round(fw.period * 1e9))
        _wait_first_frame(fw)
        now = time.monotonic_ns()
        fw.io.fresh = False  # as in the wall clock: the first frame only starts the clock
        self.fallback_ns = now + self.period_ns * 3 // 2
        self.prev_end_ns = now      # when the last call returned (a tick ran after it)
        self.silence_ns = 0         # silence observed awake since the last sample
        self.silence_from_ns = now
        self.end_ns = None if duration_s is None else now + int(duration_s * 1e9)
        self.stalls: list[tuple[float, float]] = []   # the controller's own stalls: (epoch, seconds)
        self.stalled_ns = 0
        fw.recheck = fw.recheck_world
        fw.world = True
        if hasattr(fw.io, "burst_s"):
            fw.io.burst_s = 0.5 * fw.period

    def next(self) -> tuple[int, int, float] | None:
        fw, io = self.fw, self.fw.io
        t_wait = time.monotonic_ns()
        # own stall while working: the last tick took far longer than a tick's work (descheduled in it)
        busy = t_wait - self.prev_end_ns
        own_busy = busy if busy > OWN_STALL_S * 1e9 else 0
        timeout_ns = max(0, self.fallback_ns - t_wait)
        msg = io.recv(timeout_ns * 1e-9)
        now = time.monotonic_ns()
        # own stall while waiting: woke later than the earlier of the frame and the timeout (a stopped select()
        # restarts with its remaining timeout, so a frame sent after the stall may be what wakes us)
        arrival = now if msg is None else _mono_ns(msg.timestamp, now)
        late = now - max(t_wait, min(arrival, t_wait + timeout_ns))
        own_wait = late if late > OWN_STALL_S * 1e9 else 0
        if own_busy:
            self._stalled(now, t_wait, own_busy)
        if own_wait:
            self._stalled(now, now, own_wait)
        # the part of our own stalls that a frame spent waiting for us is not its age in the world
        own = min(own_busy + own_wait, now - arrival)
        if msg is not None:
            io.handle(msg)
            io.drain()
        self.prev_end_ns = time.monotonic_ns()
        if self.end_ns is not None and now >= self.end_ns:
            self.done = True
            return None
        now_epoch = time.time() - own * 1e-9  # a sample is as old as the world saw it: not our own stall
        if io.fresh:
            self.silence_ns = 0
            self.fallback_ns = now + self.period_ns * 3 // 2
            return now, 0, now_epoch
        self.silence_ns += max(0, (now - t_wait) - own_wait)
        if self.silence_ns > self.dead_ns and fw.state == codec.STATE_ENABLED:
            fw._fault(codec.FAULT_ENCODER_TIMEOUT, f"emulator silent for {self.silence_ns / 1e6:.1f} ms observed "
                      f"awake (world clock: the bound is {self.dead_ns / 1e6:g} ms)")
        if now >= self.fallback_ns:
            deadline = self.fallback_ns
            self.fallback_ns = max(self.fallback_ns + self.period_ns, now + self.period_ns // 2)
            return deadline, now - deadline, now_epoch
        if io.enable_request >= 0 or io.estop:
            return now, 0, now_epoch
        return None


    def _stalled(self, now: int, t_end: int, d: int) -> None:
        """Our own stall of d ns that ended at t_end (monotonic ns): listed (epoch, s) and summed."""
        self.stalls.append((time.time() - (now - t_end + d) * 1e-9, d * 1e-9))
        self.stalled_ns += d


def _mono_ns(epoch_s: float, now_ns: int) -> int:
    """A frame's kernel receive time (epoch s) on CLOCK_MONOTONIC (now_ns if unknown or in the future)."""
    if not epoch_s:
        return now_ns
    t = now_ns - int((time.time() - epoch_s) * 1e9)
    return min(t, now_ns)


class LockstepTicks:
    """A tick on each accepted encoder frame; an idle bus is waited on, never ticked on."""

    def __init__(self, fw: Firmware, idle_timeout_s: float = 0.05) -> None:
        self.fw, self.idle, self.done = fw, idle_timeout_s, False
        fw.io.period_s = None  # lockstep has no time: samples are never indexed by their receive times
        if getattr(fw.io, "sync_master", False):
            fw.io.lockstep = True  # SYNC right after the torque: the emulator advances, then answers it

    def next(self) -> tuple[int, int, float] | None:
        io = self.fw.io
        msg = io.bus.recv(self.idle)
        if msg is None:
            return None
        io.handle(msg)
        io.drain()
        if io.fresh or io.enable_request >= 0 or io.estop:
            # lockstep has no deadline: age is measured against the frame's own time
            return time.monotonic_ns(), 0, io.rx_time if io.fresh else time.time()
        return None
