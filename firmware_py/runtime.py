"""The controller "firmware": read() -> update() -> write() once per tick, as on a drive controller.

Hardware interface (`BusIO`: frames in, frames out, counting every rejection) is kept apart
from the control core (`firmware_py.core.controller`, pure). `BusIO` is the project's own bus (profile
`bsm-hil`); `firmware_py.profiles.OdriveBusIO` is the same surface for ODrive CAN Simple
(`odrive-cansimple`, docs/deploy.md) and `firmware_py.cia402_io.Cia402BusIO` for CANopen CiA 402 CST drives
(`cia402`), chosen by the scenario's `bus.profile`. States:
    INIT -> WAITING_ENCODER -> ENABLED -> FAULT | ESTOPPED
Only an explicit Enable frame with CLEAR_FAULT_AND_ENABLE leaves FAULT; ESTOPPED is final.

Never stale: the law runs only on an encoder sample that is new this tick, passed its CRC and
counter checks and is younger than `max_age_s`. Each tick without one is a miss; after
`max_missed` misses in a row the controller sends zero torque and faults. While not ENABLED
it sends zero torque with the enabled flag clear. A host stall that made the realtime clock skip
`max_skipped` (10) cycles or more faults too (OVERRUN_LIMIT), before anything is sent on resume:
the drive's watchdog may have tripped meanwhile (docs/safety.md).

Timing modes: `realtime` ticks on a FixedRateClock; `lockstep` ticks on each encoder frame
(the emulator advances one period per torque frame), so the loop is deterministic.
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import can

from can_dbc import codec
from firmware_py.bus_io import BusIO, Counters
from firmware_py.cia402_io import Cia402BusIO
from firmware_py.core.controller import Controller
from firmware_py.core.params import ControllerParams
from firmware_py.core.plausibility import OK, RESIDUAL, EncoderMonitor
from firmware_py.loops import ClockMode, LockstepTicks, WallClockTicks, WorldClockTicks, run
from firmware_py.profiles import FAULT_DRIVE, ListenOnlyBus, OdriveBusIO
from hil_contracts.records import TICK_LOG
from hil_contracts.rt import FixedRateClock
from hil_contracts.telemetry import CTRL_STRUCT, TelemetrySender

if TYPE_CHECKING:
    from hil_contracts.scenario import BusProfileConfig

# plain ints (Final): compiled, a state test is a C integer compare, not a rich compare of IntEnum members
INIT: Final = 0
WAITING_ENCODER: Final = 1
ENABLED: Final = 2
FAULT: Final = 3
ESTOPPED: Final = 4
assert (INIT, WAITING_ENCODER, ENABLED, FAULT, ESTOPPED) == (codec.STATE_INIT, codec.STATE_WAITING_ENCODER,
                                                             codec.STATE_ENABLED, codec.STATE_FAULT,
                                                             codec.STATE_ESTOPPED)
STATE_NAMES: dict[int, str] = {INIT: "INIT", WAITING_ENCODER: "WAITING_ENCODER", ENABLED: "ENABLED",
                               FAULT: "FAULT", ESTOPPED: "ESTOPPED"}

TICK_COLUMNS = TICK_LOG.names  # the per-tick log (preallocated, flat array of doubles)
_PACK_CTRL = CTRL_STRUCT.pack  # the tick's side-channel datagram (hil_contracts.telemetry)


@dataclass
class FirmwareConfig:
    max_missed: int = 2          # misses in a row before FAULT
    max_age_s: float = 0.002     # an encoder frame older than this at the tick is stale
    max_skipped: int = 10        # cycles skipped by one host stall (realtime) that fault: the drive's watchdog
                                 # (20 ms) may have tripped meanwhile, so the loop must not resume silently
    status_every: int = 10       # ticks between CtrlStatus frames
    max_ticks: int = 70_000      # log capacity in ticks (sized from the run by __main__); the loop runs past it


class Firmware:
    """State machine + loop around one Controller."""

    def __init__(self, params: ControllerParams, encoder_cpr: int, bus: can.BusABC,
                 cfg: FirmwareConfig | None = None, telemetry: TelemetrySender | None = None,
                 profile: BusProfileConfig | None = None, dry_run: bool = False) -> None:
        self.params = params
        self.telemetry = telemetry or TelemetrySender(None)
        self.enc_rad_per_count = 2.0 * math.pi / encoder_cpr
        self.cfg = cfg or FirmwareConfig()
        self.ctrl = Controller(params)
        pp = params.plausibility
        self.monitor = (EncoderMonitor(pp, params.model, params.rate_hz, self.enc_rad_per_count, params.torque_limit)
                        if pp.enabled else None)
        # Any: compiled, the per-frame objects of the interpreted drive IO are reached by generic attribute access
        self.counters: Any = Counters()
        self.profile = profile.profile if profile is not None else "bsm-hil"
        self.dry_run = dry_run
        self.bus: Any = ListenOnlyBus(bus) if dry_run else bus
        bus_: Any = self.bus
        self.events: list[tuple[float, str]] = []   # state changes (rare; not on the normal tick path)
        self.io: Any  # a DriveIO (firmware_py.bus_io): BusIO, OdriveBusIO or Cia402BusIO
        if self.profile == "odrive-cansimple":
            self.io = OdriveBusIO(bus_, self.counters, profile, self._event, dry_run=dry_run,
                                  period_s=1.0 / params.rate_hz)
        elif self.profile == "cia402":
            self.io = Cia402BusIO(bus_, self.counters, profile, self._event, dry_run=dry_run,
                                  period_s=1.0 / params.rate_hz, torque_limit=tuple(params.torque_limit))
        else:
            self.io = BusIO(bus_, self.counters, self.enc_rad_per_count)
            self.io.enable_wanted = dry_run
        self.period = 1.0 / params.rate_hz
        self.state = WAITING_ENCODER
        self.fault_bits = 0
        self.k = 0                 # control ticks since ENABLED (the law's time is k * period)
        self.missed_in_row = 0
        self.overruns = 0
        n = self.cfg.max_ticks
        # written once here, so every page is real before mlockall and the tick (no lazy faults later)
        self.log = array("d", [0.0]) * (n * len(TICK_COLUMNS))
        self.logged = 0
        self.stop = False
        self._status_tick = 0
        self._warned_ns = 0
        self.clock: FixedRateClock | None = None
        self.world = False        # world clock (emulation): misses are counted from the samples' counters
        self.last_law_index = -1  # sample index the law last ran on
        self._idle_sample: tuple[int, float, float] | None = None  # the last sample seen while not ENABLED
        self._start_q = (0.0, 0.0)  # the sample the law started on
        self._reanchors = 0         # restarts left on a repeat of it (emulated CAN Simple: Firmware._reanchor)
        # realtime sources bind their own re-check before the send
        self.recheck: Callable[[int], bool] = self.recheck_none
        self.ticks: Any = None    # the tick source of the running loop (firmware_py.loops)

    # --- the re-check just before a torque is sent (a tick stalled between its age check and the send) ---
    @property
    def recheck_age(self) -> bool:
        return self.recheck == self.recheck_wall

    @recheck_age.setter
    def recheck_age(self, on: bool) -> None:
        self.recheck = self.recheck_wall if on else self.recheck_none

    def recheck_none(self, t_start_ns: int) -> bool:  # noqa: ARG002 - lockstep has no time
        return False

    def recheck_wall(self, t_start_ns: int) -> bool:  # noqa: ARG002
        """Wall clock: the sample is stale once it is older than max_age_s."""
        return time.time() - self.io.rx_time > self.cfg.max_age_s

    def recheck_world(self, t_start_ns: int) -> bool:
        """World clock: if this tick was itself stalled, the sample is stale only if the world moved on meanwhile
        (a newer sample has arrived: it is kept for the next tick); if the world paused too, it is still current."""
        if time.monotonic_ns() - t_start_ns < self.cfg.max_age_s * 0.25e9:
            return False
        io = self.io
        newest = io.sample_index
        io.drain()
        return io.fresh and io.sample_index != newest

    # --- state machine -----------------------------------------------------------------
    def _event(self, text: str) -> None:
        self.events.append((time.time(), text))
        self.telemetry.event("controller", text)

    def _enter(self, state: int, why: str) -> None:
        if state != self.state:
            self._event(f"{STATE_NAMES[self.state]} -> {STATE_NAMES[state]}: {why}")
            self.state = state

    def _fault(self, bit: int, why: str) -> None:
        self.fault_bits |= bit
        self._enter(FAULT, why)

    def _commands(self) -> None:
        io = self.io
        if io.estop and self.state != ESTOPPED:
            self.fault_bits |= codec.FAULT_ESTOP
            self._enter(ESTOPPED, "e-stop frame")
        req, io.enable_request = io.enable_request, -1
        if req < 0 or self.state == ESTOPPED:
            return
        if req == codec.REQUEST_DISABLE:
            if self.state == ENABLED:
                self._enter(WAITING_ENCODER, "disable request")
            io.enable_wanted = False
        elif req == codec.REQUEST_ENABLE:
            io.enable_wanted = True  # in FAULT this alone changes nothing: CLEAR_FAULT is needed
        elif req == codec.REQUEST_CLEAR_FAULT_AND_ENABLE:
            if self.state == FAULT:
                self.fault_bits = 0
                self._enter(WAITING_ENCODER, "fault cleared by re-enable")
            io.enable_wanted = True

    # --- one tick --------------------------------------------------------------------------
    def tick(self, deadline_ns: int, lateness_ns: int, now_epoch: float) -> None:
        """update() + write() after read(): exactly one torque frame per tick once a sample was seen."""
        t_start = time.monotonic_ns()
        io = self.io
        if io.enable_request >= 0 or io.estop:
            self._commands()
        why = io.service(self.state)
        if why is not None and self.state in (WAITING_ENCODER, ENABLED):
            self._fault(FAULT_DRIVE, why)
            io.service(self.state)  # shut the drives down now
        if io.resynced:
            io.resynced = False
            if self.state == ENABLED:
                self._fault(codec.FAULT_ENCODER_COUNTER, "encoder counter resynchronised after a gap of more than "
                            f"{codec.MAX_COUNTER_GAP} frames")
        fresh = io.fresh
        io.fresh = False
        age = now_epoch - io.rx_time if fresh else math.inf
        if fresh and age > self.cfg.max_age_s:
            self.counters.encoder_stale += 1
            fresh = False
        tau1 = tau2 = 0.0
        enabled = False
        t_done = 0
        echo = io.last_counter if io.last_counter >= 0 else 0
        if self.state == WAITING_ENCODER and fresh and io.enable_wanted and io.ready:
            q1, q2 = io.q()
            self.ctrl.reset(0.0, q1, q2)
            if self.monitor is not None:
                self.monitor.reset(q1, q2, self._start_velocity(io.sample_index, q1, q2), io.sample_index)
            self.k = 0
            self.missed_in_row = 0
            # the law starts afresh on this sample: the samples that came while it was not ENABLED (disabled, in
            # FAULT) were never the law's to miss, so the world clock's gap count starts here (issue 23: a re-enable
            # after 0.2 s disabled faulted on "200 encoder samples missed", each forged Enable added its gap)
            self.last_law_index = -1
            self._start_q = (q1, q2)
            self._reanchors = 2 if (getattr(io, "count_pairs", False) or self.world) else 0
            self._enter(ENABLED, "enabled on a fresh encoder sample")
        elif fresh and self.state != ENABLED:
            self._idle_sample = (io.sample_index, *io.q())  # the arm's motion while the law is off (re-enable)
        mon = self.monitor
        if fresh and self.state == ENABLED:
            q1, q2 = io.q()  # (the sample's angles: the same for the monitor and the law)
        if mon is not None and fresh and self.state == ENABLED:
            if mon.check(io.sample_index, q1, q2) != OK:
                # valid frame, impossible motion: never reaches the law; the tick is a miss
                self.counters.encoder_implausible += 1
                fresh = False
                if mon.implausible_fault:
                    self._fault(codec.FAULT_ENCODER_IMPLAUSIBLE,
                                f"{self._implausible_text()}; last: sample {io.sample_index}, {mon.why}")
        if self.world and fresh and self.state == ENABLED and self.last_law_index >= 0:
            gap = io.sample_index - self.last_law_index - 1
            if gap > 0:
                fresh = self._world_gap(gap, deadline_ns, lateness_ns, t_start)
            if fresh and io.bursting:
                # this sample came hard on the previous one's heels: that one was late on the way (the world did
                # not pause: it resumes a period on), so the law ran on a stale sample; max_missed in a row fault
                self.counters.encoder_stale += 1
                if io.bursting >= self.cfg.max_missed:
                    self._fault(codec.FAULT_ENCODER_TIMEOUT, f"{io.bursting + 1} encoder samples arrived in a burst "
                                "(delayed in transport: stale, though their counters are in sequence)")
                    fresh = False
        if self.state == ENABLED:
            if fresh and self.k == 1 and self._reanchors and io.q() == self._start_q:
                self._reanchor(io, mon)
            if fresh:
                self.missed_in_row = 0
                self.last_law_index = io.sample_index
                tau1, tau2 = self.ctrl.update(self.k * self.period, q1, q2)
                if self.ctrl.rec.fault:
                    self._fault(codec.FAULT_NONFINITE, "non-finite or implausible measurement/result")
                    tau1 = tau2 = 0.0
                elif mon is not None and mon.step(q1, q2, tau1, tau2) == RESIDUAL and not self.dry_run:
                    # (a dry run sends nothing, so the arm cannot follow its torque: the residual is only logged)
                    r1, r2 = mon.st.residual
                    self._fault(codec.FAULT_MODEL_RESIDUAL, f"model residual [{r1:.2f}, {r2:.2f}] N m over the "
                                f"limit {list(mon.lim)} for {mon.p.residual_hold} samples: measured motion does "
                                "not match the torque (stuck encoder, jammed joint, drive not applying torque)")
                    tau1 = tau2 = 0.0
                else:
                    enabled = True
                t_done = time.monotonic_ns()  # the law is done: write() first, the log after it
                if enabled and self.recheck(t_start):
                    # the tick itself stalled (preempted, SIGSTOP) between the age check and now: this torque
                    # comes from a sample older than max_age_s, so it is not sent; the tick counts as a miss
                    self.counters.encoder_stale += 1
                    self.counters.misses += 1
                    self.missed_in_row = 1
                    self._log(deadline_ns, lateness_ns, t_start, io.sample_index, age, t_done)
                    self.k += 1
                    self._maybe_status()
                    return
            elif self.world:
                self._maybe_status()  # no sample yet: the world may have paused; misses show in the next counter
                return
            else:
                self.missed_in_row += 1
                self.counters.misses += 1
                if self.missed_in_row >= self.cfg.max_missed:
                    self._fault(codec.FAULT_ENCODER_TIMEOUT, f"{self.missed_in_row} encoder periods missed")
                else:
                    # one miss: the law does not run on old data and nothing new is sent (the drive
                    # holds the last torque); time goes on, and the observer coasts on its model
                    self.ctrl.coast()
                    if mon is not None:
                        mon.coast()
                    self._log(deadline_ns, lateness_ns, t_start, -1, age)
                    self.k += 1
                    self._maybe_status()
                    return
        if self.state != ENABLED or enabled:
            if io.last_counter >= 0 or self.state != WAITING_ENCODER:
                io.send_torque(tau1, tau2, echo, enabled)
        if t_done:
            self._log(deadline_ns, lateness_ns, t_start, io.sample_index, age, t_done)
            self.k += 1
        self._maybe_status()

    def _world_gap(self, gap: int, deadline_ns: int, lateness_ns: int, t_start: int) -> bool:
        """World clock: `gap` samples since the law last ran never reached it (lost, superseded, rejected, or
        queued while this controller was descheduled). One coasts the observer per sample, as a wall-clock miss
        does; max_missed or more fault. Returns whether the law may run on the new sample."""
        if gap <= 0:
            return True
        self.counters.misses += gap
        if gap >= self.cfg.max_missed:
            self.missed_in_row = gap
            self._fault(codec.FAULT_ENCODER_TIMEOUT, f"{gap} encoder samples missed (world clock: counted from the "
                        "samples' counters)")
            return False
        for _ in range(gap):
            self.ctrl.coast()
            if self.monitor is not None:
                self.monitor.coast()
            self.missed_in_row = 1
            self._log(deadline_ns, lateness_ns, t_start, -1, math.inf)
            self.k += 1
        return True

    def _reanchor(self, io, mon) -> None:  # noqa: ANN001 - the drive IO and the monitor (or None)
        """The law starts again on this sample, which repeats the start sample to the last bit: in emulation
        (the world clock: ODrive CAN Simple, `count_pairs`, or the bsm-hil profile) the plant is held still until
        our first torque, and this sample was sent before that torque arrived (a stall of ours at the start); the
        plant's t = 0 is then this sample's (plant_emulator.realtime starts it at the newest sample sent), so the
        law's is too. A discrete alternative at the start otherwise (ODrive, measured: the observer's velocity
        0.90 -> 0.24 rad/s, the torque saturated 2 ms in, |D2| 1.31 of its bound; digital-1k in a CI run: one
        sample rejected as implausible 2 ms in, true |D2| 1.26 of its bound). At most twice a start, and never on
        a real drive (the wall clock). A healthy start does not repeat a sample: the arm starts moving (digital-1k
        about 20 counts a period)."""
        q1, q2 = io.q()
        self._reanchors -= 1
        self.ctrl.reset(0.0, q1, q2)
        if mon is not None:
            mon.reset(q1, q2, (self.ctrl.obs.x2[0], self.ctrl.obs.x2[1]), io.sample_index)
        self.k = 0
        self._event("the law restarted on this sample: it repeats the start sample (the plant had not started)")

    def _start_velocity(self, index: int, q1: float, q2: float) -> tuple[float, float]:
        """The residual monitor's start velocity: the control observer's (the reference's, x2_init) unless the
        arm was seen moving while the law was off: a re-enable after a disable or a fault, the arm coasting or
        falling under zero torque. Then the difference of the last two consecutive samples: started from the
        reference's velocity, the residual observer's transient outlasted settle_s and faulted MODEL_RESIDUAL
        140 ms after a re-enable (measured -17 N m at 40 ms). Before the first start the emulated plant is held
        still, so its samples do not differ and the first start is as before (bit-identical to sim)."""
        p = self._idle_sample
        mon = self.monitor
        if mon is not None and p is not None and index - p[0] == 1 and (p[1] != q1 or p[2] != q2):
            v1, v2 = (q1 - p[1]) / self.period, (q2 - p[2]) / self.period
            vmax = mon.vmax
            if abs(v1) <= vmax[0] and abs(v2) <= vmax[1]:  # a plausible motion; a wild jump (a forged or corrupt
                return v1, v2                              # sample) would start the residual observer diverging
        return self.ctrl.obs.x2[0], self.ctrl.obs.x2[1]

    def _implausible_text(self) -> str:
        mon = self.monitor
        assert mon is not None  # (called only when it rejected a sample)
        p = mon.p
        return (f"{p.max_implausible} encoder samples within {p.window} beyond the joints' speed/acceleration "
                f"limits (max_speed {list(p.max_speed)} rad/s, max_accel "
                f"{[round(a) for a in mon.amax]} rad/s^2)")

    def _maybe_status(self) -> None:
        self._status_tick += 1
        if self._status_tick >= self.cfg.status_every:
            self._status_tick = 0
            self.io.send_status(self.state, self.fault_bits, self.overruns, self.missed_in_row)

    def _log(self, deadline_ns: int, lateness_ns: int, t_start: int, sample_index: int, age: float,
             t_done: int = 0) -> None:
        """Per-tick internals: into the preallocated log and out on the telemetry side channel (mono_ns and the
        work time end when the law was done, `t_done`, before the torque was sent)."""
        rec = self.ctrl.rec
        now = t_done or time.monotonic_ns()
        age = age if age != math.inf else -1.0
        res = self.monitor.st.residual if self.monitor is not None else (0.0, 0.0)
        t = self.k * self.period
        i = self.logged
        if i < self.cfg.max_ticks:
            n = len(TICK_COLUMNS)
            self.log[i * n:(i + 1) * n] = array("d", (
                self.k, t, deadline_ns, lateness_ns, now - t_start, self.state, sample_index, rec.q[0], rec.q[1],
                rec.dq_hat[0], rec.dq_hat[1], rec.q_ref[0], rec.q_ref[1], rec.s[0], rec.s[1], rec.tau[0],
                rec.tau[1], self.missed_in_row, age, res[0], res[1]))
            self.logged = i + 1
        tel = self.telemetry
        if tel.sock is not None:  # records.CTRL_TICK's datagram, packed here: no tuple of 36, no interpreted frame
            tel.send(_PACK_CTRL(
                b"C", tel.next_seq(), self.k, t, deadline_ns, lateness_ns, now - t_start, self.overruns, self.state,
                sample_index, rec.q[0], rec.q[1], rec.q_hat[0], rec.q_hat[1], rec.dq_hat[0], rec.dq_hat[1],
                rec.q_ref[0], rec.q_ref[1], rec.dq_ref[0], rec.dq_ref[1], rec.s[0], rec.s[1], rec.zeta[0],
                rec.zeta[1], rec.k[0], rec.k[1], rec.lam1[0], rec.lam1[1], rec.lam2[0], rec.lam2[1], rec.tau_cmd[0],
                rec.tau_cmd[1], rec.tau[0], rec.tau[1], res[0], res[1], age, now))

    # --- loops (firmware_py.loops: read -> update -> write, the tick policy apart) --------------------
    def run_realtime(self, duration_s: float | None = None, clock: ClockMode = ClockMode.WALL,
                     dead_s: float = 0.05) -> None:
        if clock is ClockMode.WORLD and getattr(self.io, "sync_master", False):
            # the controller's SYNC is the world's clock (cia402): fixed-rate ticks, its own stalls a world pause
            self.ticks = WallClockTicks(self, duration_s, world=True, dead_s=dead_s)
        else:
            self.ticks = (WorldClockTicks(self, dead_s, duration_s) if clock is ClockMode.WORLD
                          else WallClockTicks(self, duration_s))
        run(self, self.ticks)

    def run_lockstep(self, idle_timeout_s: float = 0.05) -> None:
        self.ticks = LockstepTicks(self, idle_timeout_s)
        run(self, self.ticks)

    def send_final_zero(self) -> None:
        """On any exit the process can still run code for (end of run, SIGTERM, an exception): one disabled
        zero-torque frame, so the drive is not left holding the last enabled torque until its watchdog fires.
        Never raises: the logs are still to be written."""
        if self.dry_run:
            return
        io = self.io
        try:
            io.send_torque(0.0, 0.0, io.last_counter if io.last_counter >= 0 else 0, False)
        except Exception:  # noqa: BLE001 - the bus may be gone; the drive's watchdog covers the rest
            pass

    def tick_rows(self):  # noqa: ANN201 - numpy array (n, len(TICK_COLUMNS))
        import numpy as np

        n = len(TICK_COLUMNS)
        return np.frombuffer(self.log, dtype=float, count=self.logged * n).reshape(self.logged, n).copy()
