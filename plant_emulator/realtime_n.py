"""The emulated drive bus of an N-joint arm in realtime: one ODrive axis or one CiA 402 node per joint (the two-link
drive families, plant_emulator.odrive_drive / .cia402_drive, through their frame-level surface) around the N-joint
plant, on the world clock.

- Before every drive is armed the plant is held: the drives answer the controller's start-up (ODrive: state and
  mode commands, heartbeats; CiA 402: NMT, SDO, SYNC with TPDO1 carrying the statusword, the 402 state machine).
- ODrive (a schedule): world t = 0 two periods after the last axis entered torque control; sample m is taken at
  the schedule's instant (m T - delay_up - jitter) and each axis' Get_Encoder_Estimates goes out delay_up later.
  A send later than min(T/4, 0.5 ms) pauses the world by its lateness (counted), as the bsm-hil arm node does.
- CiA 402 (SYNC): the master is the clock. Sample 0 is the first SYNC after every node is OPERATION ENABLED (world
  t = 0 when it is read); sample m is latched at world m T plus the jitter j_m and every node's TPDO1
  goes out delay_up after that (plant_emulator.cia402_drive's rule).
- A torque (Set_Input_Torque, RPDO1) acts delay_down after its frame's kernel arrival, saturated per drive; a drive
  that disarms, faults or whose watchdog trips (ODrive's axis watchdog; CiA 402: the SYNC and heartbeat watches,
  EMCY) takes its own torque off at once, the others keep theirs. A frame read only after the plant has passed
  that instant acts at once, late: counted (torques_late, torque_late_max_s).
- ODrive: the period up to the next sample is integrated as soon as the answer to the last one is in (the cycle's
  last Set_Input_Torque: nothing else acts on the arm before the next sample), in one piece while the bus is idle,
  as CiA 402 does; the plant state before it is kept, and a frame that then comes in with an earlier instant (an
  answer late, a second command) rolls the plant back to it (rollbacks) and the period is integrated again. So
  every answer acts at its instant, and the sample goes out on time; an integration left to the send (no answer
  by then) makes it late, judged as any late send. Before, the whole period was integrated at the send, after
  the spin to it (with the sends and the log 0.9 ms at p50, 1.8 ms at p99 for the 3-DOF arm on a loaded host):
  the sample went out late by that, unjudged, and an answer that came in meanwhile acted a period late; with the
  work over the period the answers queued and fell tens of periods behind (the VIOLATED and MODEL_RESIDUAL runs
  without a miss, a pause or a stale sample; tests/test_arm_world_pause.py). Integrating in the idle wake-ups
  instead (exact, no rollback) woke the loop twice as often, and at SCHED_FIFO among other jobs' realtime loops
  every wake-up is a chance to wait for a CPU: 66-280 world pauses per 20 s run and two 45-52 ms ones, against
  15-32 (see docs/arm.md).
- World pauses (plant_emulator.world_clock, the two-link emulator's clock and rule; counted in world_pauses /
  world_paused_s): whenever this loop finds itself later than min(T/4, 0.5 ms) past an instant it had scheduled
  (its wake-up, the next sample's send, a drive's watchdog deadline), the excess was not world time. The
  scheduled instants are judged before the watchdogs are, so a stall of the whole host anywhere in the loop (a
  sample's integration and sends, a frame's handling) pauses the world before any watchdog can see it as a
  silence of the controller; a controller that really is silent leaves the emulator asleep until the deadline,
  on time, and trips it. Also a wake-up that worked longer than 1 ms (its sample apart). On CiA 402 a TPDO1 sent
  late because the plant took long to integrate counts too, and lasts until the next SYNC anchors the world
  again. CiA 402 integrates each period
  once the cycle's last RPDO1 is in (nothing acts on the arm before the next SYNC); ODrive at the sample. No idle
  catch-up loop: one at SCHED_FIFO starved the controller on a shared 2-vCPU host (3 of 3 ODrive runs NOT HELD,
  against HELD without it).

Logged per sample (rows): t, q, dq (the truth at the sample) and the torque acting after it, as the bsm-hil arm node.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

from can_dbc import cia402 as co
from can_dbc import odrive as od
from plant_emulator.drive_host import OFF, SYNC, TORQUE
from plant_emulator.lockstep_n import LockstepN
from plant_emulator.world_clock import WorldClock

SPIN_S = 60e-6  # wake this long before a send and spin the rest
NO_SYNC_END_S = 2.0  # CiA 402: the world is the master's SYNC; none for this long (wall) after the first: it ended
HEARTBEAT_S = 0.05  # CiA 402: every node's heartbeat at least this often (its producer time, set by the master)
BUSY_STALL_S = 1e-3  # a wake-up that worked longer than this (its sample apart) was descheduled: a world pause
LATE_TOL_S = 1e-5  # a torque this much past its instant: within the kernel stamp's epoch-to-monotonic conversion


class RealtimeN(LockstepN):
    """LockstepN's drives and plant, run on the world clock (see the module docstring)."""

    def armed(self) -> bool:
        prof = self.profile
        if hasattr(prof, "enabled"):  # CiA 402: every node OPERATION ENABLED in CST
            return all(prof.enabled())
        return prof.both_closed_loop() and all(a.control_mode == od.CONTROL_MODE_TORQUE for a in prof.axes)  # ODrive

    def run_realtime(self, stopped: Callable[[], bool]) -> dict:
        sc, prof, plant, bus = self.sc, self.profile, self.drive.plant, self.bus
        enc, sched, period = self.drive.encoder, self.drive.schedule, self.period
        on_sync = getattr(prof, "samples_on_sync", False)
        delay_up, delay_down = sc.sensors.delay_up_s, sc.sensors.delay_down_s
        duration, pause_after = sc.run.duration_s, min(period / 4, 0.0005)
        mono = time.monotonic
        info = {"samples_sent": 0, "stale": 0, "watchdog_trips": 0, "max_send_late_us": 0.0, "armed_at_s": None,
                "torques_late": 0, "torque_late_max_s": 0.0, "rollbacks": 0}
        clock = WorldClock(mono(), pause_after)  # world w = clock.world(mono()); a pause moves it back
        world = clock.world
        pauses = PauseMarks(clock)  # ODrive: a frame's world arrival with the pauses up to its arrival only
        q0 = tuple(enc.to_counts(float(x)) for x in plant.q)
        t0 = None        # world instant of the plant's t = 0
        is_armed = synced_once = False
        m, t_m = 0, sched.sample_time(0)
        next_status = last_check = last_sync = last_apply = 0.0
        ahead = None  # ODrive: the plant before the period it was integrated ahead of the next sample (module doc)
        while not stopped() and not self.stop:
            w = world(mono())
            due = w + 0.25 * period
            if t0 is not None and not on_sync:
                due = min(due, t0 + t_m + delay_up - SPIN_S)
            due = min(due, world(next_status), prof.watchdog_due())
            timeout = 0.0 if due <= w else due - w
            t_call = mono()
            msg = bus.recv(timeout)
            woke = mono()
            arrival = clock.arrival_mono(msg.timestamp, woke) if msg is not None else woke
            if t0 is not None:  # woken later than asked (or than the frame came): our own (or the host's) stall
                pauses.check(woke, max(t_call, min(t_call + timeout, arrival)))
            w = world(woke)
            synced, in_sample = False, 0.0
            if msg is not None:
                if on_sync and msg.arbitration_id == co.SYNC_ID:
                    last_sync = woke
                if on_sync and is_armed and msg.arbitration_id == co.SYNC_ID:
                    # world clock: SYNC m is world m T (sample 0 the first SYNC once every node is enabled), anchored
                    # when it is read: neither process' stall, nor the time a SYNC queued while this process was
                    # busy (a loaded host), is integrated as time, nor seen by the SYNC watch as a lost master
                    t0, synced, synced_once = 0.0, True, True
                    clock.anchor(woke, m * period)
                    w = world(woke)
                w_arr = m * period if synced else min(w, world(arrival) if on_sync else pauses.world_at(arrival))
                cycles = prof.c.torque_ok
                code = prof.frame(msg, w_arr if synced else w, w)
                if code == SYNC and not synced:
                    prof.send_counts(q0, 0)  # the held arm (the TPDO1s carry the 402 statusword)
                elif code == SYNC:
                    t_s = m * period + (m * period - delay_up - sched.sample_time(m))  # + the jitter j_m
                    if t_s > duration:
                        break
                    t_in = mono()
                    t_send = clock.mono(t_s + delay_up)
                    late = self._sync_sample(m, max(t_s, plant.t), t_send, info)
                    in_sample = mono() - t_in
                    pauses.check(t_send + late, t_send)  # this process was away: the world pauses (to the next SYNC)
                    m += 1
                elif code in (TORQUE, OFF) and ahead is not None and w_arr - t0 + delay_down < plant.t - LATE_TOL_S:
                    plant.restore(ahead)  # the period was integrated before this frame: again, with it
                    ahead = None
                    info["rollbacks"] += 1
                if code == TORQUE and t0 is not None and not synced:
                    # never before a torque already queued: a frame read after a world pause has an arrival
                    # earlier than the pause's end, and must not be overridden by an older one still queued
                    act = w_arr - t0 + delay_down
                    if act < plant.t - LATE_TOL_S and w_arr >= t0:  # read after the plant passed its instant:
                        # acts now, late (a frame from before the plant's t = 0 is not: the held arm)
                        info["torques_late"] += 1
                        info["torque_late_max_s"] = max(info["torque_late_max_s"], plant.t - act)
                    last_apply = max(act, plant.t, last_apply)
                    plant.schedule_torque(last_apply, prof.tau)
                    if on_sync and prof.c.torque_ok > cycles and synced_once:
                        # the cycle's last RPDO1: nothing acts on the arm before the next SYNC, world m T on the
                        # grid, so the period is integrated now, while the bus is idle (the TPDO1s then go out
                        # delay_up after the SYNC, not after a period's integration: ~1 ms for the 6-DOF arm)
                        t_in = mono()
                        plant.advance_to(max(plant.t, m * period))
                        in_sample = mono() - t_in
                    elif not on_sync and prof.c.torque_ok > cycles and ahead is None and 0.0 < t_m:
                        # ODrive: the answer to the last sample is in: the period to the next one now (module doc)
                        t_in = mono()
                        ahead = plant.snapshot()
                        plant.advance_to(t_m)
                        in_sample = mono() - t_in
                elif code == OFF and not synced:
                    plant.torque_off()
                    plant.schedule_torque(plant.t, prof.torque_kept())
            if t0 is not None and on_sync and woke - last_sync > NO_SYNC_END_S:  # the master stopped (a fault, a
                self.event(f"no SYNC for {NO_SYNC_END_S:g} s: the run ends")  # shut-down): its world ended there
                break
            if not is_armed and self.armed():
                is_armed = True
                info["armed_at_s"] = w
                self.event("every drive armed: the world runs")
                if not on_sync:
                    t0 = w + 2 * period
            if woke >= next_status:  # heartbeats on the wall clock (the master's watch is: 3 x 50 ms awake)
                prof.send_status()
                next_status = woke + min(prof.status_every_s, HEARTBEAT_S)
            now = mono()
            busy = now - woke - in_sample  # a wake-up's work (a frame, a send) is tens of us: longer is a stall
            if busy > BUSY_STALL_S and t0 is not None:
                pauses.pause(now - busy, busy)
            if t0 is not None:
                # the two-link emulator's rule, before any watchdog is judged: later than the threshold past the
                # next sample's send or a drive's watchdog deadline, this process was not running (a host stall
                # in this loop's work: the sample's integration and sends, a frame): the excess was no world time
                due_ev = prof.watchdog_due() if on_sync else min(t0 + t_m + delay_up, prof.watchdog_due())
                if math.isfinite(due_ev):  # (no axis armed: none due)
                    pauses.check(now, clock.mono(due_ev))
            w = world(now)
            check = msg is None or woke - last_check >= period
            if check:
                last_check = woke
            if check and prof.check_watchdog(w, t0 is not None):
                # the watches once the backlog is read (at least once a period): frames that queued while this
                # process was busy are not a silence of the controller
                info["watchdog_trips"] += 1
                plant.torque_off()
                plant.schedule_torque(plant.t, prof.tau)
            if t0 is not None and not on_sync and world(mono()) >= t0 + t_m + delay_up - SPIN_S:
                if t_m > duration:
                    break
                t_send = clock.mono(t0 + t_m + delay_up)
                while mono() < t_send:
                    pass
                if t_m > 0.0:
                    plant.advance_to(t_m)  # (done already once the answer was in)
                    counts = tuple(enc.to_counts(float(x)) for x in plant.q)
                else:
                    counts = q0
                ahead = None  # the period is the sample's now
                late = mono() - t_send  # (an integration left to the send makes it late: judged too)
                info["max_send_late_us"] = max(info["max_send_late_us"], late * 1e6)
                pauses.check(t_send + late, t_send)  # the emulator (or the host) was away: the world pauses
                prof.send_counts(counts, m, tuple(plant.dq.tolist()))
                self._log(max(t_m, 0.0), info)
                # a host stall in this sample's integration and sends is judged at the next wake-up against the
                # next sample's send and the watchdogs' deadlines (above), before any watchdog is
                m += 1
                t_m = sched.sample_time(m)
        prof.send_status()  # a last heartbeat: the controller's watch has its full time until the launcher's Disable
        info.update(world_pauses=clock.count, world_paused_s=clock.paused, longest_world_pause_s=clock.longest,
                    world_pause_list=clock.pauses)  # (epoch at the pause's start, s): to set beside other logs
        return info

    def _sync_sample(self, m: int, t_s: float, t_send: float, info: dict) -> float:
        """CiA 402: the plant at t_s latched as position actual; every node's TPDO1 at monotonic t_send (or at once
        when later); returns how late it went out."""
        plant, enc = self.drive.plant, self.drive.encoder
        plant.advance_to(t_s)
        counts = tuple(enc.to_counts(float(x)) for x in plant.q)
        while time.monotonic() < t_send:
            pass
        late = time.monotonic() - t_send
        info["max_send_late_us"] = max(info["max_send_late_us"], late * 1e6)
        self.profile.send_counts(counts, m)
        self._log(t_s, info)
        return late

    def _log(self, t: float, info: dict) -> None:
        p = self.drive.plant
        info["samples_sent"] += 1
        self.rows.append([t, *p.q.tolist(), *p.dq.tolist(), *p.tau.tolist()])


class PauseMarks:
    """The world pauses of one loop (WorldClock.check / pause go through here), each marked with its start, length
    and the pause total before it, so that a frame's world arrival counts only what of the pauses had passed when
    it arrived (`world_at`): one that arrived in a pause is at the pause's start in the world. Why: with the total
    at the read, a frame read after a pause had its arrival moved back by that pause too, and the torque it
    carried was scheduled before the plant's time and acted at once, late (the rule "never before a torque already
    queued" kept the order, not the time)."""

    def __init__(self, clock: WorldClock, keep: int = 16) -> None:
        self.clock = clock
        self.marks: deque[tuple[float, float, float]] = deque(maxlen=keep)  # (monotonic start, length, total before)

    def check(self, now: float, due: float) -> bool:
        before = self.clock.paused
        if self.clock.check(now, due):
            self.marks.append((due, self.clock.paused - before, before))
            return True
        return False

    def pause(self, start: float, length: float) -> None:
        self.marks.append((start, length, self.clock.paused))
        self.clock.pause(start, length)

    def world_at(self, arrival: float) -> float:
        """World time of monotonic `arrival`: the pauses before it whole, the one it arrived in up to it."""
        paused = self.clock.paused
        for start, length, before in reversed(self.marks):
            if arrival >= start + length:
                break
            if arrival > start:
                paused = before + (arrival - start)
                break
            paused = before
        return arrival - self.clock.t0 - paused
