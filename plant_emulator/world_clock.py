"""The emulated arm's own time (world time), and what happens to it when the emulator is descheduled.

The emulated arm is the world. When the emulator (or the whole host) was not running, the world was not
simulated: that time must not be integrated as if the drive had held its torque through it. In the world
clock, world time is CLOCK_MONOTONIC since the start minus every pause: whenever the emulator finds itself
later than `threshold_s` past the instant something had to happen (a sample, a send, a torque frame that
waited in the socket), the excess is a world pause; every later event moves by it, nothing is skipped or
sent in a burst. The controller follows this clock (firmware_py.loops.WorldClockTicks), as ROS 2 nodes follow
/clock with use_sim_time when Gazebo's real-time factor drops.

On a SYNC-triggered profile (CiA 402: the controller's SYNC is the cycle) the world advances one period per SYNC
the drives receive: a SYNC later than a period plus the threshold after the previous one (in world time, the
emulator's own pauses already taken out) means the master was stalled (alone, or with the emulator in a host
stall): the excess is a world pause too (`pause_sync`), listed apart (`sync_pauses`), since it is the master's.

A sample's frame that reached the bus off its instant by less than the threshold (the emulator's own send path: the
timer's wake-up, the code, the system call, a preemption in between) moves the world by that much, a `slip`
(`send_slips`, `send_slipped_s` net; late: the world waits, early: it steps on), counted apart and never listed:
the frame is then on the bus `delay_up` after its sampling instant in world time, as on a real bus, instead of
carrying the emulator's lateness into the loop's latency (plant_emulator.realtime keeps the slips' sum near zero).

`WallClock` (threshold infinite) is the strict mode: the world runs on through a stall; the emulator then skips
the samples it could not take (counted) and the plant integrates the elapsed time.
"""

from __future__ import annotations

import math
import time

MAX_LISTED = 5000  # pauses kept with their times (all are counted; CiA 402 has many short ones)


class WorldClock:
    __slots__ = ("t0", "paused", "threshold", "pauses", "count", "longest", "epoch_minus_mono", "sync_pauses",
                 "sync_count", "sync_paused", "slips", "slipped")

    def __init__(self, t0: float, threshold_s: float) -> None:
        self.t0 = t0
        self.paused = 0.0         # total world pause [s]
        self.threshold = threshold_s
        self.pauses: list[tuple[float, float]] = []   # (epoch at the pause's start, length s)
        self.count = 0
        self.longest = 0.0
        self.epoch_minus_mono = time.time() - time.monotonic()
        self.sync_pauses: list[tuple[float, float]] = []  # the master's SYNC late: (epoch at its start, s)
        self.sync_count = 0
        self.sync_paused = 0.0
        self.slips = 0            # sends the world waited for (slip): counted, never listed
        self.slipped = 0.0

    @property
    def pauses_world(self) -> bool:
        return math.isfinite(self.threshold)

    def world(self, mono: float) -> float:
        return mono - self.t0 - self.paused

    def mono(self, world: float) -> float:
        return world + self.t0 + self.paused

    def check(self, now: float, due: float) -> bool:
        """`now` is later than `due` (monotonic) by more than the threshold: the world pauses by the excess."""
        late = now - due
        if late <= self.threshold:
            return False
        self.pause(due, late)
        return True

    def pause(self, start: float, length: float) -> None:
        """A world pause of `length` s from monotonic `start` (check()'s, or a caller's own judgement of a stall)."""
        self.paused += length
        self.count += 1
        self.longest = max(self.longest, length)
        if len(self.pauses) < MAX_LISTED:
            self.pauses.append((start + self.epoch_minus_mono, length))

    def slip(self, length: float) -> None:
        """A send of the emulator's reached the bus `length` s after its instant (< the threshold; negative: before
        it): the world waits that long (or steps on)."""
        self.paused += length
        self.slips += 1
        self.slipped += length

    def anchor(self, mono: float, world: float) -> None:
        """World instant `world` is monotonic `mono` from now on (a SYNC read: the master's grid), the pauses
        counted so far unchanged: the origin moves, not the pause total."""
        self.t0 = mono - self.paused - world

    def pause_sync(self, length: float, world_at: float) -> None:
        """The world waited `length` for a late SYNC whose world arrival was `world_at` (before this pause)."""
        start_epoch = self.mono(world_at) - length + self.epoch_minus_mono
        self.paused += length
        self.count += 1
        self.sync_count += 1
        self.sync_paused += length
        self.longest = max(self.longest, length)
        if len(self.sync_pauses) < MAX_LISTED:
            self.sync_pauses.append((start_epoch, length))

    def arrival_mono(self, epoch_s: float, now: float) -> float:
        """A frame's kernel receive time on CLOCK_MONOTONIC (now if unknown or in the future)."""
        if not epoch_s:
            return now
        return min(now, epoch_s - self.epoch_minus_mono)

    def report(self, now: float) -> dict:
        wall = now - self.t0
        return {"mode": "world" if self.pauses_world else "wall",
                "pause_threshold_s": self.threshold if self.pauses_world else None,
                "pauses": self.count, "paused_s": self.paused - self.slipped, "longest_pause_s": self.longest,
                "real_time_factor": (wall - self.paused) / wall if wall > 0 else None,
                "pause_list": self.pauses, "send_slips": self.slips, "send_slipped_s": self.slipped,
                **({"sync_pauses": self.sync_count, "sync_paused_s": self.sync_paused,
                    "sync_pause_list": self.sync_pauses} if self.sync_count else {})}


def wall_clock(t0: float) -> WorldClock:
    return WorldClock(t0, math.inf)
