"""The emulator's realtime loop, one for every drive profile, on the world clock (or the strict wall clock).

Events, all in world time (plant_emulator.world_clock): the next sample instant, the sends due delay_up after
their samples, the drive's watchdog, the status frame. The loop sleeps in the bus' receive until the earliest
event or a frame. On every wake-up the clock checks whether the emulator was descheduled: later than its
threshold past the event it slept for, past a frame that waited in the socket, or past an event already due
when it looked (a stall while it was working). In the world clock that excess is a pause: the world waits,
nothing is skipped; in the wall clock the world ran on, so the samples that fell in the stall are skipped
(counted) and the plant integrates the elapsed time.

A profile whose samples are triggered by the master (`samples_on_sync`: CiA 402, whose cycle is the controller's
SYNC) has no sampling schedule: a SYNC frame sets the next sampling instant to its own arrival plus the jitter
j_m, the plant is advanced to that instant and sampled there, and the sample goes out delay_up later. Nothing
is skipped in a stall (there is no schedule to fall behind): a late SYNC is sampled at its kernel arrival time.

World clock on a SYNC-triggered profile: the world advances one period per SYNC. A SYNC later than T plus the
pause threshold after the previous one (in world time) is a world pause of the excess (the master was stalled, or
the host: WorldClock.pause_sync), so the SYNC is sampled on the period grid; a torque acts at its world arrival
plus delay_down, at the latest at the next SYNC's nominal instant (time after it was not the world's). While a
plant runs the loop wakes at least every T/4, so its own stall is seen within a quarter period and the
drives' watches (SYNC loss, the master's heartbeat) count only the silence the emulator observed awake.

On the world clock a sample's send later than its instant (below the pause threshold) slips the world by its
lateness (WorldClock.slip), so that the frame is on the bus delay_up after its sampling instant in world time
(when it went: the kernel's transmit stamp, plant_emulator.tx_stamps): the emulator's own send path (timer
wake-up, code, system call, preemption) never adds to the loop's latency, the controller's does, all of it. A
SYNC-triggered profile has no schedule to be late to (the master's SYNC re-anchors its world).

A torque frame acts `delay_down` after its kernel arrival time (the modelled transport, not the moment the
emulator got round to it), unless the world paused since (then from the pause) or the plant has already
integrated past that instant (then at once).
"""

from __future__ import annotations

import math
import time
from typing import Any

from can_dbc.cia402 import SYNC_ID
from can_dbc.codec import ENABLE_ID
from plant_emulator.drive_host import OFF, SYNC, TORQUE
from plant_emulator.tx_stamps import tx_stamper
from plant_emulator.world_clock import WorldClock

IDLE_WAKE_S = 0.01  # longest sleep with no event scheduled
SPIN_MIN_S = 20e-6  # the least a send's wake-up comes early (SpinMargin)
SPIN_ABOVE_S = 10e-6  # ... and how far above the latest timer lateness seen
SPIN_DECAY_S = 20e-9  # that lateness forgets by this much per send (20 us a second at 1 kHz)
LEAD_PULL = 0.05     # world clock: the fraction of the slips so far the next send's lead takes back
LEAD_MAX_S = 100e-6  # ... and the most a send starts early


class SpinMargin:
    """How early the loop wakes before a sample's send, to spin the rest: the largest lateness of the recent timer
    wake-ups (decaying 20 ns per send) plus 10 us, within [20 us, spin_max]. Why not always spin_max (60 us): on a
    quiet host a timer wake-up is 5-15 us late, so 60 us early spun ~35 us of every period, over a tenth of the
    emulator's CPU; a late wake-up (a noisy host) raises the margin at once, back to spin_max if it must."""

    __slots__ = ("spin_max", "late")

    def __init__(self, spin_max: float) -> None:
        self.spin_max = spin_max
        self.late = spin_max  # until the first wake-ups are seen: the full margin

    def woke(self, late_s: float) -> float:
        """A timer wake-up came `late_s` after its target; the margin for the next send."""
        decayed = self.late - SPIN_DECAY_S
        if late_s > self.spin_max:
            late_s = self.spin_max  # a stall, not the timer: it raises the margin to spin_max, no further
        self.late = late_s if late_s > decayed else decayed
        m = self.late + SPIN_ABOVE_S
        return self.spin_max if m > self.spin_max else (SPIN_MIN_S if m < SPIN_MIN_S else m)


def run_realtime(emu, clock: WorldClock, duration_s: float | None = None) -> None:  # noqa: ANN001
    """The loop of `emu` (plant_emulator.process.EmulatorProcess: not imported, it imports this module)."""
    drive, plant, prof, host = emu.drive, emu.drive.plant, emu.profile, emu.host
    s = emu.sc.sensors
    period, d_up, d_down = float(emu.period), float(s.delay_up_s), float(s.delay_down_s)  # (floats: compiled, native)
    sched = drive.schedule
    recv, mono, world = emu.recv, clock.mono, clock.world
    monotonic = time.monotonic
    m = 0
    on_sync = getattr(prof, "samples_on_sync", False)
    # the seeded jitter stream is the run's from the plant's start: every sample before it (the plant held still,
    # as many as the Enable's timing makes) takes draw 0, the start sample too, and sample m0 + i takes draw i.
    # Drawn per sample sent from the process' start, the realization after the start depended on how many samples
    # went before it (issue 22: seed 7 VIOLATED in 4 of 21 runs, 45 pre-start samples instead of 50)
    j0 = sched.next_jitter()

    def jitter() -> float:
        return sched.next_jitter() if host.started else j0
    # sample m at world (m + 1) T + j_m; on_sync: at the m-th SYNC's arrival + j_m (none pending: inf)
    next_sample = math.inf if on_sync else period + jitter()
    next_status = float(prof.status_every_s)
    origin = 0.0                                     # world instant of the plant's t = 0
    end = None if duration_s is None else duration_s
    paused_at = -math.inf                            # world instant of the newest pause
    last_apply = 0.0                                 # plant time of the newest torque scheduled
    skip = not clock.pauses_world and not on_sync
    world_end = float(emu.sc.run.duration_s) + 2 * period  # plant time at which the run's duration is covered
    announced = False
    enc = drive.encoder
    spin_max = float(emu.spin_s)
    spin = spin_max                                  # how early the loop wakes for a send (SpinMargin below)
    margin = SpinMargin(spin_max)
    late_s = float(emu.pause_threshold_s)            # a sample sent later than this past its instant + delay_up
    prepared, pc1, pc2 = -1, 0, 0                    # sample index integrated ahead, and its counts
    control = getattr(prof, "period_control", None)  # the drive's own velocity/position loop (ODrive), if any
    sync_world = on_sync and clock.pauses_world      # the world advances one period per SYNC (CiA 402)
    slip_sends = clock.pauses_world and not on_sync  # the world waits for a late send (WorldClock.slip)
    tx_stamp = tx_stamper(emu._send, clock.epoch_minus_mono) if slip_sends else None  # when a frame left
    lead = send_cost = 0.0                           # how early a send's system call starts; its mean time
    slip_end, slip_len, slip_w = -math.inf, 0.0, 0.0  # the newest slip: its end (mono), length, world instant
    last_sync_w = -math.inf                          # world instant of the newest SYNC (sync_world)
    cycle_end = math.inf                             # its nominal successor's instant: a torque acts by then
    held: Any = None                                 # a SYNC held until the pending sample is out (sync_world)
    force = False                                    # send the pending sample now
    t_worked = time.monotonic()                      # when the last receive returned (the work since is quick)
    supervised = False                               # a run's launcher enabled the run: it ends it (WORLD_DONE)

    def start_plant(at: float, now: float, why: str, m0: int, pending: bool = True) -> float:
        """The plant runs from world instant `at` (sample m0's + delay_up); the jitter stream from draw 1 on for
        sample m0 + 1 (the samples after m0 already sent, still at rest, use up their draws; `pending`: the
        sample m scheduled, with j0, is still to be sent)."""
        nonlocal next_sample
        host.started = True
        for _ in range(m0 + 1, m):
            sched.next_jitter()
        if pending and next_sample != math.inf:
            next_sample += jitter() - j0
        emu.event(f"plant started on {why}")
        for inj in (host.injector, host.torque_injector, host.drive_injector):
            if inj is not None:
                inj.start(now)
        return at

    kept = getattr(prof, "torque_kept", None)  # independent drives: the ones still enabled keep their torque
    # the profile's and the clock's methods, bound once: the loop runs several times a period
    watchdog_due, check_watchdog, frame, check = prof.watchdog_due, prof.check_watchdog, prof.frame, clock.check
    arrival_mono = clock.arrival_mono
    # a profile whose check_watchdog also polls something of its own in time (CiA 402's timed injections): the
    # check runs on every wake-up; otherwise it cannot trip before watchdog_due() (less a margin: the profiles'
    # dues add 1 us to their strict comparisons)
    polled = getattr(prof, "injector", None) is not None
    stats = emu.loop_stats  # wake-ups by cause, and the time spun before sends (emulator.json `loop`)
    # the watchdogs' due moves only when a frame was handled or a watchdog checked (it reads no clock): asked then
    wd, wd_moved = math.inf, True

    def torque_off(w: float, origin: float) -> None:
        plant.advance_to(max(w - origin, plant.t))
        plant.torque_off()
        if kept is not None and (tau := kept()) != (0.0, 0.0):
            plant.schedule_torque(plant.t, *tau)

    while not emu.stop:
        now = monotonic()
        # the sample is taken when it is sent, delay_up after its instant (one wake-up per period): the plant is
        # integrated to the sampling instant itself, and a torque arriving meanwhile acts after it anyway
        if wd_moved:
            wd, wd_moved = watchdog_due(), False
        wake = next_sample + d_up
        if next_status < wake:
            wake = next_status
        if wd < wake:
            wake = wd
        if wake == math.inf:
            wake = world(now) + IDLE_WAKE_S  # nothing scheduled (no SYNC yet): wake to check the end and stop
        due_top = mono(wake)
        # until this world instant a wake-up with no frame has nothing to do but see whether it came late (the
        # T/4 watch below): no sample, status or watchdog is due before it
        quiet = -math.inf if polled else min(wake, wd - 2e-6)
        if sync_world and host.started:
            wake = min(wake, world(now) + late_s)  # awake every T/4: an own stall is seen within a quarter period
            # stopped while working (after the last receive returned): late from that instant + T/4, not from the
            # next scheduled event (the SYNC watch's, up to 3 T ahead: that much of the stop was world time)
            due_top = min(due_top, t_worked + late_s)
        if check(now, due_top):             # an event was due long ago: a stall while working
            paused_at = world(now)
        w = world(now)
        if end is not None and w >= end and not supervised:
            emu.event(f"--duration {end:g} s reached: stopping")
            break
        send_next = wake == next_sample + d_up
        if held is not None:
            msg, held = held, None  # a SYNC that came before the previous one's sample went out: handled after it
        else:
            timed = wake - w - spin - lead if send_next else 0.0
            msg = (recv(timed if timed > 0.0 else 0.0) if send_next
                   else recv(wake - w if wake > w else 0.0))
        if msg is None and send_next:
            # a sample is sent at its instant, not a timer's wake-up latency after it: woken `spin` early, the
            # remainder is spun (tens of microseconds a period)
            t_send = mono(wake) - lead  # (the system call starts `lead` early: its frame is on the bus on time)
            t_spin = monotonic()
            if timed > 0.0:  # a timer wait: how late it woke sets the next margin
                spin = margin.woke(t_spin - (t_send - spin))
            while monotonic() < t_send:
                pass
            stats[3] += monotonic() - t_spin
        t_recv, now = now, monotonic()
        t_worked = now
        due = mono(wake)
        if msg is not None:
            stats[0] += 1
            a = arrival_mono(msg.timestamp, now)
            if a < due:
                due = a
        if check(now, t_recv if t_recv > due else due):
            paused_at = world(now)
        w = world(now)
        if (msg is None and not send_next and not force and w < quiet
                and (announced or not host.started or w - origin < world_end)):
            # the T/4 watch's wake-up (or a receive that returned early): nothing fell due, only its lateness
            # counted (above). The rest of the loop would find nothing to do
            stats[2] += 1
            continue
        if msg is None:
            stats[1] += 1
        # a sample that fell due is taken first, at its own instant: a frame handled first would advance the plant
        if skip and w >= next_sample + d_up + period:  # wall clock: samples lost in a stall are skipped, no burst
            n = int((w - next_sample - d_up) // period)
            m += n
            emu.c.samples_skipped += n
            next_sample += n * period
        if w >= next_sample + d_up - lead or (force and next_sample != math.inf):
            force = False
            t_plant = next_sample - origin if host.started else 0.0
            if prepared != m:
                if host.started:
                    plant.advance_to(max(t_plant, plant.t))
                c1, c2 = enc.to_counts(plant.a), enc.to_counts(plant.b)
            else:
                c1, c2 = pc1, pc2
            host.m_last = m
            host.sample_world[m & 0xFF] = next_sample
            host.last_sent_world = next_sample
            t_call = monotonic()
            prof.send_sample(c1, c2, m)  # the frame first, the bookkeeping after it
            if slip_sends:
                # the emulator's own lateness in putting the frame on the bus (the timer, the code, the system call,
                # a preemption; above the threshold check() has paused the world already) is not the world's: the
                # world waits for the frame, which is then on the bus delay_up after its sampling instant, as on a
                # real bus. When it went: the kernel's transmit stamp, else (no stamps) the call's time
                t_bus = tx_stamp(t_call) if tx_stamp is not None else None
                # The next send starts `lead` early: the system call's own time (its mean, call -> transmit stamp),
                # plus a pull on the slips so far, so that they average out (slips both ways, none kept): the world
                # stays on the monotonic grid, as without slips, instead of drifting by their mean every period
                # (measured: 26 us a period, the loop's phase then swept through the other 1 kHz loops of a shared
                # CPU and 1.5 % of the controller's ticks met one)
                due_send = mono(next_sample + d_up)
                late = (t_call if t_bus is None else t_bus) - due_send
                if late > late_s:
                    clock.pause(due_send, late)  # descheduled in the send itself: a stall, listed as one
                else:
                    clock.slip(late)
                    if t_bus is not None:
                        send_cost += 0.05 * (t_bus - t_call - send_cost)
                    lead = min(max(send_cost + LEAD_PULL * clock.slipped, 0.0), LEAD_MAX_S)
                # this iteration's world time on the new grid, at its own `now`: a stall since (even the controller
                # woken by this frame runs first) is the next check()'s, never world time read here
                w = world(now)
                slip_end, slip_len, slip_w = due_send + late, late, next_sample + d_up
            emu.log_truth(m, t_plant, c1, c2, int(mono(next_sample) * 1e9))
            if on_sync and w - next_sample - d_up > late_s:
                # sent later than its SYNC asked: the emulator was descheduled (nothing is skipped on this path, so
                # this is the wall clock's evidence of an emulator stall)
                emu.c.samples_late += 1
                emu.sample_late_max = max(emu.sample_late_max, w - next_sample - d_up)
            if control is not None and control(period):
                # the drive closes its own loop on this sample (from its instant: no bus in between)
                if not host.started:
                    origin = start_plant(next_sample, now, "the drive's own velocity/position control", m,
                                         pending=False)
                    t_plant = 0.0
                last_apply = max(t_plant, plant.t, last_apply)
                plant.schedule_torque(last_apply, *prof.tau)
            m += 1
            next_sample = math.inf if on_sync else (m + 1) * period + jitter()
        if host.started and not announced and w - origin >= world_end:
            announced = True
            print("WORLD_DONE", flush=True)  # the launcher ends the run: the world has covered its duration
        if (sync_world and msg is not None and next_sample != math.inf and msg.arbitration_id == SYNC_ID
                and not msg.is_extended_id):
            # world clock: every SYNC is one period of the world and latches its own sample, so the pending sample
            # (its SYNC waited with this one, the emulator was descheduled) goes out first, late, then this SYNC
            held, force, msg = msg, True, None
        if msg is not None:
            if msg.arbitration_id == ENABLE_ID and not supervised:
                supervised = not msg.is_extended_id
            a_mono = clock.arrival_mono(msg.timestamp, now)
            arrival = w - (now - a_mono)
            if a_mono < slip_end:  # it came before the newest send was on the bus: before or within that slip
                arrival = min(arrival + slip_len, slip_w)
            arrival = max(arrival, paused_at)
            code = frame(msg, w, now)
            if code == TORQUE:
                if not host.started and prof.start_ok:
                    # t = 0 of the plant is the instant the controller's first sample describes (sampled + delay_up),
                    # as in the in-process sim: the first torque then acts after the real latency of the loop.
                    # If samples after that one already went out at rest (the first torque came late: a stall at
                    # the start), the plant starts at the newest of them: what the controller saw stays one motion
                    # (from the older one, the next sample would jump by the periods in between; the controller's
                    # law restarts on a repeat of its start sample, Firmware._reanchor)
                    m0, at, why = prof.applied_index, min(w, prof.ref_instant + d_up), "the first enabled torque frame"
                    if m0 < 0:
                        m0 = host.m_last
                    elif m0 < host.m_last:
                        at = min(w, host.sample_world[host.m_last & 0xFF] + d_up)
                        why += (f" (it answered sample {m0}; {host.m_last - m0} later sample(s) went out at rest: "
                                f"started at sample {host.m_last})")
                        m0 = host.m_last
                    origin = start_plant(at, now, why, m0)
                if host.started:
                    if arrival + d_down > cycle_end:
                        arrival = cycle_end - d_down  # world clock: past the next SYNC's instant is not world time
                    t_apply = max(arrival - origin + d_down, plant.t, last_apply)  # torque times never decrease
                    last_apply = t_apply
                    plant.schedule_torque(t_apply, *prof.tau)
                    emu.applied = (float(prof.applied_index), mono(origin + t_apply) * 1e9)
            elif code == OFF and host.started:
                torque_off(w, origin)
            elif code == SYNC:
                if sync_world:
                    if last_sync_w > -math.inf and any(prof.enabled()):  # (a master that stopped its cycle: no grid)
                        # the world advances one period per SYNC: the SYNC is on the grid. Later than a period plus
                        # the threshold (the master was stalled, or the host) the excess is a world pause; earlier
                        # or a little late (the master's wake-up jitter, a SYNC queued in our own stall), the world
                        # is re-anchored to it
                        excess = arrival - last_sync_w - period
                        if excess > late_s:
                            clock.pause_sync(excess, arrival)
                        else:
                            clock.paused += excess
                        arrival -= excess
                        w -= excess
                        paused_at = min(paused_at, arrival)
                        prof.synced_at(arrival)
                    last_sync_w = arrival
                    cycle_end = arrival + period
                if next_sample != math.inf:
                    emu.c.samples_skipped += 1  # a SYNC before the last one's sample went out: the newest wins
                next_sample = arrival + jitter()
        if host.started and prepared != m and prof.applied_index >= host.m_last >= 0:
            # the answer to the newest sample is in, and the next cannot be answered before it is sent: every torque
            # acting before the next sampling instant is known, so the plant is integrated to it now, in idle time,
            # and the send itself is quick (ODrive has no echo: it integrates at the send)
            plant.advance_to(max(next_sample - origin, plant.t))
            pc1, pc2, prepared = enc.to_counts(plant.a), enc.to_counts(plant.b), m
        if polled or w >= wd - 2e-6 or msg is not None:  # (a frame may have moved a watchdog's due: checked)
            wd_moved = True
            if check_watchdog(w, host.started) and host.started:
                torque_off(w, origin)
        if w >= next_status:
            prof.send_status()
            next_status += prof.status_every_s
            if next_status < w:
                next_status = w + prof.status_every_s
