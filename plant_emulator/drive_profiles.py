"""The emulated drive's bus protocol, by composition: one emulator loop (plant_emulator.process), one profile
object that classifies the frames it receives, answers them and sends samples and status.

Every profile offers the loop the same surface (times are the emulator's world time, plant_emulator.world_clock):

    frame(msg, w, now) -> NONE | TORQUE | OFF | SYNC
                                                a received frame; TORQUE: apply `tau` (from `delay_down` after its
                                                arrival); OFF: the torque is off now (e-stop, disarm, trip); SYNC
                                                (profiles with samples_on_sync): take a sample at its arrival
    start_ok, ref_instant                       after TORQUE: may this command start the plant, and the world
                                                instant of the sample the controller answered (the plant's t = 0)
    applied_index                               the sample index that torque answers (-1: unknown)
    watchdog_due() / check_watchdog(w, started) the drive's watchdog (world time)
    send_sample(c1, c2, m), send_status(), status_every_s
    samples_on_sync                             (optional, True) samples are triggered by SYNC frames, not a schedule
    lockstep_armed(), lockstep_frame(msg, k) -> (tau1, tau2) | None, lockstep_status_every
    report() -> dict                            extra fields of emulator.json

Profiles:
    bsm-hil            the project's DBC: CRC, counters, echo, latched watchdog, EmuStatus (BsmHilDrive)
    odrive-cansimple   two ODrive axes, CAN Simple 0.6.x (plant_emulator.odrive_drive.OdriveDrive)
    cia402             two CANopen CiA 402 CST servo nodes, sampled at SYNC (plant_emulator.cia402_drive)

A profile may also offer `period_control(dt) -> bool`: the drive's own loop once per sample (ODrive's velocity
and position control); True when it set a new `tau` to apply from that sample on.
"""

from __future__ import annotations

import math
import time
from typing import Any

import can

from can_dbc import codec
from can_dbc.counter_window import OUT_OF_WINDOW, REPEAT, CounterWindow
from plant_emulator.drive_host import NONE, OFF, SYNC, TORQUE, DriveHost, DriveState, paired_torques
from plant_emulator.injection import flip_bit

__all__ = ["NONE", "OFF", "SYNC", "TORQUE", "BsmHilDrive", "DriveState", "paired_torques"]


STALE_SAMPLES = 2  # a torque answering a sample this many periods older than the newest sent is not applied


class BsmHilDrive:
    """The project's own drive protocol (can_dbc/bsm_hil.dbc)."""

    RX_IGNORED = frozenset({codec.ENCODER_ID, codec.CTRL_STATUS_ID, codec.EMU_STATUS_ID})
    OWN_IDS = (codec.ENCODER_ID, codec.EMU_STATUS_ID, codec.CTRL_STATUS_ID)  # own, and not needed: kernel drops
    RX_IDS = (codec.TORQUE_ID, codec.ENABLE_ID, codec.ESTOP_ID)
    lockstep_status_every = 10

    def __init__(self, host: DriveHost, watchdog_s: float, status_every_s: float) -> None:
        self.host, self.c = host, host.c
        self.watchdog_s = watchdog_s
        self.status_every_s = status_every_s
        self.watchdog: int = codec.WATCHDOG_WAITING
        self.enabled_seen = False
        self.estopped = False
        self.window = CounterWindow()
        self.applied_counter = 0
        self.last_valid: float | None = None   # world time of the last valid command
        self._status_counter = 0
        self.tau: tuple[float, ...] = (0.0, 0.0)
        self.start_ok = False
        self.ref_instant = 0.0
        self.applied_index = -1

    # --- frames in --------------------------------------------------------------------------
    def classify(self, msg: Any) -> tuple[float, float, int, int] | None:
        """A valid enabled torque command as (tau1, tau2, counter, echo), or None (counted)."""
        fid = msg.arbitration_id
        c = self.c
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            c.unknown_id += 1
            return None
        if fid == codec.TORQUE_ID:
            status, value = codec.decode_torque_checked(msg.data)
            if status == codec.FrameError.BAD_LENGTH:
                c.torque_bad_length += 1
                return None
            if status != codec.FrameError.OK or value is None:
                c.torque_bad_crc += 1
                return None
            tau1, tau2, counter, echo, flags = value
            first = self.window.last < 0
            verdict, step = self.window.check(counter)
            if verdict == REPEAT:
                c.torque_repeat += 1
                return None
            if verdict == OUT_OF_WINDOW:  # far out of sequence: a replayed old frame
                c.torque_out_of_window += 1
                return None
            if not first:
                c.torque_lost += step - 1
            if not flags & codec.FLAG_ENABLED:
                c.torque_disabled += 1
                return 0.0, 0.0, counter, -1  # a valid "not enabled" command: zero torque, feeds the watchdog
            c.torque_ok += 1
            return tau1, tau2, counter, echo
        if fid == codec.ESTOP_ID:
            if codec.decode_estop(msg.data) is not None and not self.estopped:
                self.estopped = True
                c.estop += 1
                self.host.event("e-stop: torque zeroed")
            return None
        if fid == codec.ENABLE_ID:
            if codec.decode_enable(msg.data) is not None:
                self.enabled_seen = True
            return None
        if fid in self.RX_IGNORED:
            c.ignored += 1
        else:
            c.unknown_id += 1
        return None

    def classify_received(self, msg: Any, now: float) -> tuple[float, float, int, int] | None:
        """classify(), after the torque-direction injections (realtime): the last valid command, or None."""
        ti = self.host.torque_injector
        if ti is None or msg.arbitration_id != codec.TORQUE_ID or msg.is_extended_id or msg.is_error_frame:
            return self.classify(msg)
        cmd = None
        for data in ti.frames(bytes(msg.data), now):
            c = self.classify(can.Message(arbitration_id=codec.TORQUE_ID, data=data, is_extended_id=False,
                                          timestamp=msg.timestamp))
            if c is not None:
                cmd = c
        return cmd

    def frame(self, msg: Any, w: float, now: float) -> int:
        cmd = self.classify_received(msg, now)
        host = self.host
        if self.estopped:
            return OFF
        if cmd is None or (not host.started and cmd[3] < 0):
            return NONE  # (the plant waits for the first enabled command)
        tau1, tau2, counter, echo = cmd
        enabled_cmd = echo >= 0
        if enabled_cmd and host.started and host.m_last - host.unwrap(echo) >= STALE_SAMPLES:
            # the drive knows its world: a command answering a sample two or more periods older than the newest it
            # sent is stale (held up on the way, or from a controller that fell behind); not applied, and it does
            # not feed the watchdog
            self.c.torque_stale += 1
            return NONE
        self.start_ok = enabled_cmd
        self.ref_instant = host.sample_world[echo] if enabled_cmd else w
        self.applied_index = host.unwrap(echo) if enabled_cmd else -1
        if self.watchdog == codec.WATCHDOG_TRIPPED:
            # latched like ODrive's axis error: torque stays zero until the controller shows it has seen its
            # fault (a not-enabled command) and re-enables; an enabled command that merely resumes (a controller
            # waking from a stall) does not clear it
            if not enabled_cmd:
                host.event("watchdog: cleared by a not-enabled command; waiting for re-enable")
                self.watchdog = codec.WATCHDOG_WAITING
            tau1 = tau2 = 0.0
        elif self.watchdog == codec.WATCHDOG_WAITING and enabled_cmd and self.last_valid is not None:
            host.event("watchdog: re-enabled")
            self.watchdog = codec.WATCHDOG_OK
        elif self.watchdog == codec.WATCHDOG_WAITING and self.last_valid is None:
            self.watchdog = codec.WATCHDOG_OK  # the very first command of the run
        self.tau = (tau1, tau2)
        self.applied_counter = counter
        self.last_valid = w
        return TORQUE

    def watchdog_due(self) -> float:
        if self.last_valid is not None and self.watchdog == codec.WATCHDOG_OK:
            return self.last_valid + self.watchdog_s
        return math.inf

    def check_watchdog(self, w: float, started: bool) -> bool:
        if (self.watchdog == codec.WATCHDOG_OK and self.last_valid is not None and started
                and w - self.last_valid > self.watchdog_s):
            self.watchdog = codec.WATCHDOG_TRIPPED
            self.c.watchdog_trips += 1
            self.host.event(f"watchdog tripped: no command for {self.watchdog_s * 1e3:g} ms")
            return True
        return False

    # --- frames out ----------------------------------------------------------------------------
    def send_sample(self, c1: int, c2: int, index: int) -> None:
        host, c = self.host, self.c
        lo, hi = codec.COUNTS_MIN, codec.COUNTS_MAX
        if not (lo <= c1 <= hi and lo <= c2 <= hi):  # the arm left the sensor's range: saturate, say so
            if not c.encoder_out_of_range:
                host.event(f"encoder counts ({c1}, {c2}) beyond int24: saturated")
            c.encoder_out_of_range += 1
            c1, c2 = min(max(c1, lo), hi), min(max(c2, lo), hi)
        if host.injector is None:
            host.send(codec.ENCODER_ID, codec.encode_encoder(c1, c2, index & 0xFF))
            c.encoder_sent += 1
            return
        for f1, f2, idx, bit in host.injector.frame(c1, c2, index, time.monotonic()):
            f1, f2 = min(max(f1, lo), hi), min(max(f2, lo), hi)
            data = codec.encode_encoder(f1, f2, idx & 0xFF)
            host.send(codec.ENCODER_ID, data if bit < 0 else flip_bit(data, bit))
            c.encoder_sent += 1

    def send_status(self) -> None:
        c = self.c
        rejected = c.torque_bad_crc + c.torque_bad_length + c.torque_repeat + c.unknown_id
        self.host.send(codec.EMU_STATUS_ID, codec.encode_emu_status(self.watchdog, min(rejected, 0xFFFF),
                                                                   self.applied_counter, self._status_counter))
        self._status_counter = (self._status_counter + 1) & 0xFF
        c.status_sent += 1

    # --- lockstep ----------------------------------------------------------------------------
    def lockstep_armed(self, msg: Any) -> bool:
        if msg is not None:
            self.classify(msg)
        return self.enabled_seen

    def lockstep_frame(self, msg: Any, k: int) -> tuple[float, float] | None:
        cmd = self.classify(msg)
        if cmd is None or cmd[3] < 0:
            return None  # not enabled: lockstep waits for the controller's enabled command
        tau1, tau2, counter, echo = cmd
        if echo != (k & 0xFF):
            self.c.torque_wrong_echo += 1
            return None
        self.applied_counter = counter
        return tau1, tau2

    def lockstep_done(self) -> bool:
        return self.estopped

    def report(self) -> dict:
        return {"watchdog_final": self.watchdog}
