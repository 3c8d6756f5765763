"""The emulator process: an EmulatedDrive on the bus, against the world clock, the wall clock or in lockstep.

One loop per timing for every drive profile; the profile object (plant_emulator.drive_profiles) classifies and
answers the frames.

- realtime: the plant is held at its initial state until the first enabled torque frame, then runs on the world
  clock (plant_emulator.world_clock: monotonic time minus the pauses in which the emulator was descheduled; the
  strict wall clock never pauses). Encoder sample m is taken at world time (m + 1) T + j_m (seeded jitter) and
  sent delay_up later; a received torque acts delay_down after its arrival. A drive-side watchdog (like
  ODrive's) zeroes the torque when no valid enabled command came for `watchdog_s` of world time.
- lockstep: sample 0 is sent when the drive is armed; then each complete torque command answering the last
  sample advances the plant exactly one control period and the next sample is sent. Deterministic, immune to
  host stalls, and identical to tools.sim.

Ground truth (true q, q', applied torque, xi) is logged for the run's report, never sent to the controller; the
telemetry truth row carries the instant the sample stands for (its sampling instant, not when it was handled)
and the instant the newest torque takes effect, so the latency chain is measured from the instants themselves.
"""

from __future__ import annotations

import struct
import time
from array import array

import can

from can_dbc.transport import fast_sender
from hil_contracts.injection_spec import CIA402_KINDS
from hil_contracts.records import TRUTH_LOG
from hil_contracts.scenario import Scenario
from hil_contracts.telemetry import TelemetrySender
from plant_emulator import drive_profiles as dp
from plant_emulator.drive_host import DriveHost, EmuCounters
from plant_emulator.emulator import EmulatedDrive
from plant_emulator.injection import ENCODER_KINDS, TORQUE_KINDS, EncoderInjector, Injection, TorqueInjector
from plant_emulator.odrive_drive import OdriveDrive
from plant_emulator.realtime import run_realtime
from plant_emulator.world_clock import WorldClock, wall_clock

TRUTH_COLUMNS = TRUTH_LOG.names
_ROW = struct.Struct(f"={len(TRUTH_COLUMNS)}d")  # one truth row, native doubles as array("d") holds them


def _host_attr(name: str) -> property:
    """An attribute of the emulator that lives in its DriveHost (the profiles' view), under the old name."""
    return property(lambda self: getattr(self.host, name), lambda self, v: setattr(self.host, name, v))


class EmulatorProcess:
    def __init__(self, sc: Scenario, bus: can.BusABC, watchdog_s: float = 0.02, status_every_s: float = 0.01,
                 max_rows: int = 70_000, telemetry: TelemetrySender | None = None, world_clock: bool = False,
                 pause_threshold_s: float | None = None) -> None:
        self.sc = sc
        self.telemetry = telemetry or TelemetrySender(None)
        self.bus = bus
        # on the udp bus non-blocking (no poll() before each sendto: can_dbc.transport.fast_sender); a send the
        # kernel cannot take at once is counted in send_errors (never seen on loopback)
        self._send = fast_sender(bus, timeout=0.0005)
        self.recv = bus.recv  # realtime: the process binds a faster reader (can_dbc.transport.fast_receiver)
        self.period = 1.0 / sc.controller.rate_hz
        self.drive = EmulatedDrive(sc.plant_model, sc.plant, sc.sensors, self.period, sc.run.seed)
        self.c = EmuCounters()
        self.stop = False
        self.events: list[tuple[float, str]] = []
        self.truth = array("d", [0.0]) * (max_rows * len(TRUTH_COLUMNS))  # pages written now, not on a tick
        self.rows = 0
        self.max_rows = max_rows
        # what a drive profile sees of all this (plant_emulator.drive_host): the plant, send, the event log, the
        # counters and the sample timeline the loops keep
        self.host = DriveHost(sc, self.period, self.drive.plant, self.c, self.send, self.event)
        self.world_clock = world_clock
        # a wake-up later than this past its event is a world pause (world clock): a quarter period, <= 0.5 ms
        self.pause_threshold_s = pause_threshold_s if pause_threshold_s is not None else min(5e-4, 0.25 * self.period)
        self.clock: WorldClock | None = None
        self.spin_s = 60e-6  # realtime: wake this early for a sample's send and spin the rest (timer latency)
        self.applied = (-1.0, 0.0)              # newest torque: (sample index it answers, monotonic ns of its effect)
        self.sample_late_max = 0.0              # SYNC-sampled profiles: the latest a sample went out past its due [s]
        # realtime wake-ups (emulator.json `loop`): frames handled, timer wake-ups that had work (a sample's send,
        # a watchdog, a status), T/4 watch wake-ups that found nothing due, and the seconds spun before sends
        self.loop_stats: list[float] = [0, 0, 0, 0.0]
        if sc.bus.profile == "cia402":
            from plant_emulator.cia402_drive import Cia402Drive

            self.profile = Cia402Drive(self.host)
        else:
            self.profile = (OdriveDrive(self.host) if sc.bus.profile == "odrive-cansimple"
                            else dp.BsmHilDrive(self.host, watchdog_s, status_every_s))

    # the sample timeline and the injectors live in the host (the profiles read them there)
    started = _host_attr("started")
    sample_world = _host_attr("sample_world")
    last_sent_world = _host_attr("last_sent_world")
    m_last = _host_attr("m_last")
    injector = _host_attr("injector")
    torque_injector = _host_attr("torque_injector")
    drive_injector = _host_attr("drive_injector")

    @property
    def watchdog(self) -> int:
        return self.profile.watchdog

    def set_injections(self, specs: list[Injection]) -> None:
        """Emulator-side fault injection (plant_emulator/injection.py): on the encoder frames sent and on the
        torque frames received; each injection is an event. Implemented for the bsm-hil profile only."""
        emu = [s for s in specs if s.emulator]
        cia = [s for s in emu if s.kind in CIA402_KINDS]
        if cia and hasattr(self.profile, "set_injections"):
            self.profile.set_injections(cia)
            self.event("injections armed: " + "; ".join(s.text for s in cia))
            emu = [s for s in emu if s not in cia]
        if emu and not isinstance(self.profile, dp.BsmHilDrive):
            self.event(f"injections NOT applied ({self.sc.bus.profile} profile): " + "; ".join(s.text for s in emu))
            return
        if any(s.kind in ENCODER_KINDS for s in emu):
            self.injector = EncoderInjector(emu, self.sc.run.seed, self.event)
        if any(s.kind in TORQUE_KINDS for s in emu):
            self.torque_injector = TorqueInjector(emu, self.sc.run.seed, self.event)
        if emu:
            self.event("injections armed: " + "; ".join(s.text for s in emu))

    @property
    def injected(self) -> dict[str, int]:
        """Frames each injection kind touched (emulator.json `injected`)."""
        return {**(self.injector.counts if self.injector else {}),
                **(self.torque_injector.counts if self.torque_injector else {}),
                **getattr(self.profile, "injected", {})}

    def send(self, fid: int, data: bytes) -> None:
        try:
            self._send(fid, data)  # (can_dbc.transport.fast_sender: no can.Message built on the udp_netns bus)
        except can.CanError:
            self.c.send_errors += 1

    def unwrap(self, echo: int) -> int:
        return self.host.unwrap(echo)

    # --- truth log -------------------------------------------------------------------------
    def log_truth(self, index: int, t: float, c1: int, c2: int, instant_ns: int | None = None) -> None:
        """Ground truth at a sample: into the preallocated log and out on the side channel."""
        p = self.drive.plant
        x1, x2 = p.xi(t)
        row = (index, t, p.a, p.b, p.da, p.db, p.tau1, p.tau2, x1, x2, c1, c2)
        i = self.rows
        if i < self.max_rows:
            _ROW.pack_into(self.truth, i * _ROW.size, *row)  # into the preallocated pages: no array per sample
            self.rows = i + 1
        if self.telemetry.sock is not None:
            self.telemetry.truth((*row, time.monotonic_ns() if instant_ns is None else instant_ns, *self.applied))

    def event(self, text: str) -> None:
        self.events.append((time.time(), text))
        self.telemetry.event("emulator", text)

    def truth_rows(self):  # noqa: ANN201 - numpy array (rows, len(TRUTH_COLUMNS))
        import numpy as np

        n = len(TRUTH_COLUMNS)
        return np.frombuffer(self.truth, dtype=float, count=self.rows * n).reshape(self.rows, n).copy()

    def report(self) -> dict:
        out = self.profile.report()
        if self.c.samples_late:
            out["sample_late_max_ms"] = round(self.sample_late_max * 1e3, 3)
        if self.clock is not None:
            out["world_clock"] = self.clock.report(time.monotonic())
            frames, timed, idle, spun = self.loop_stats
            out["loop"] = {"frames": frames, "timer_wakeups": timed, "watch_wakeups": idle, "spun_s": round(spun, 4)}
        return out

    # --- lockstep ----------------------------------------------------------------------------
    def _lockstep_stalled(self, k: int, last_progress: float, stall_timeout_s: float) -> bool:
        """An idle poll in lockstep: True (and an event) once nothing has moved for stall_timeout_s."""
        if time.monotonic() - last_progress > stall_timeout_s:
            self.event(f"lockstep stalled at tick {k}")
            return True
        return False

    def run_lockstep(self, n_ticks: int, stall_timeout_s: float = 5.0) -> bool:
        """Advance one period per complete torque command answering the last sample; False if stalled/stopped."""
        drive, prof, recv = self.drive, self.profile, self.bus.recv
        msg = None
        while not self.stop and not prof.lockstep_armed(msg):
            msg = recv(0.05)
        if self.stop:
            return False
        k = 0
        c1, c2, _ = drive.encoder_for_tick(0)
        prof.send_sample(c1, c2, 0)
        last_progress = time.monotonic()
        while not self.stop and k < n_ticks and not prof.lockstep_done():
            msg = recv(0.05)
            if msg is None:
                if self._lockstep_stalled(k, last_progress, stall_timeout_s):
                    return False
                continue
            tau = prof.lockstep_frame(msg, k)
            if tau is None:
                continue
            drive.command(k, *tau)
            self.log_truth(k, k * self.period, c1, c2)
            k += 1
            c1, c2, _ = drive.encoder_for_tick(k)
            prof.send_sample(c1, c2, k)
            last_progress = time.monotonic()
            if k % prof.lockstep_status_every == 0:
                prof.send_status()
        if prof.lockstep_done():
            drive.plant.schedule_torque(drive.plant.t, 0.0, 0.0)
        return k >= n_ticks

    # --- realtime ----------------------------------------------------------------------------
    def run_realtime(self, duration_s: float | None = None) -> None:
        """Event loop on the world clock: samples, delayed sends, delayed torque, watchdog, status. With
        `duration_s` it ends by itself that long (world time) after its start, unless a run's launcher enabled
        the run (its Enable frame): the launcher then ends it once the world has covered the plant's duration
        (WORLD_DONE), as without."""
        t0 = time.monotonic()      # emulator clock origin (the bus is live from here)
        self.clock = WorldClock(t0, self.pause_threshold_s) if self.world_clock else wall_clock(t0)
        run_realtime(self, self.clock, duration_s)


def make_emulator(sc: Scenario, bus: can.BusABC, watchdog_s: float = 0.02, max_rows: int = 70_000,
                  telemetry: TelemetrySender | None = None, world_clock: bool = False) -> EmulatorProcess:
    """The emulator process for the scenario's bus profile."""
    return EmulatorProcess(sc, bus, watchdog_s=watchdog_s, max_rows=max_rows, telemetry=telemetry,
                           world_clock=world_clock)


def OdriveEmulatorProcess(sc: Scenario, bus: can.BusABC, max_rows: int = 70_000,  # noqa: N802 - the old class name
                          telemetry: TelemetrySender | None = None) -> EmulatorProcess:
    """The emulator with the odrive-cansimple profile (kept for callers of the former subclass)."""
    return EmulatorProcess(sc, bus, max_rows=max_rows, telemetry=telemetry)
