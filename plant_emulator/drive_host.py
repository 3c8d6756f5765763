"""What a drive profile may use of the emulator, and nothing more: the plant, the bus (send), the event log, the
counters and the sample timeline the loop keeps (plant_emulator.process owns one `DriveHost`; the loops in
process.py and realtime.py drive it).

Why a narrow interface: a drive family (the project's bus, ODrive CAN Simple, CiA 402, the next one) is one module
that imports this one and the bus codecs below it, never the process or the loops above it; it cannot reach into
the loop's state, and the loop's imports do not come back round through the profiles. Also here: the surface's
return codes and the helpers every two-axis profile shares (plant_emulator.drive_profiles describes the surface).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from can_dbc import codec

NONE, TORQUE, OFF, SYNC = 0, 1, 2, 3  # what a profile's frame() says the loop must do


COUNTER_NAMES = ("torque_ok", "torque_bad_crc", "torque_bad_length", "torque_repeat", "torque_out_of_window",
                 "torque_lost", "torque_disabled", "torque_wrong_echo", "unknown_id", "ignored", "encoder_sent",
                 "status_sent", "watchdog_trips", "estop", "send_errors", "encoder_out_of_range", "samples_skipped",
                 "heartbeat_sent", "axis_commands", "torque_stale", "samples_late")


class EmuCounters:
    """The emulator's counters (emulator.json `counters`). Each one declared (not set by name in a loop): the class
    is compiled with the profiles that count into it, and a compiled class has exactly the attributes it declares."""

    def __init__(self) -> None:
        self.torque_ok = self.torque_bad_crc = self.torque_bad_length = self.torque_repeat = 0
        self.torque_out_of_window = self.torque_lost = self.torque_disabled = self.torque_wrong_echo = 0
        self.unknown_id = self.ignored = self.encoder_sent = self.status_sent = self.watchdog_trips = 0
        self.estop = self.send_errors = self.encoder_out_of_range = self.samples_skipped = 0
        self.heartbeat_sent = self.axis_commands = self.torque_stale = self.samples_late = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in COUNTER_NAMES}


class DriveHost:
    """The profile's view of the emulator. The loop writes the timeline (`started`, `m_last`, `sample_world`,
    `last_sent_world`); a profile reads it, sends frames, logs events and counts."""

    def __init__(self, sc: Any, period: float, plant: Any, counters: EmuCounters,
                 send: Callable[[int, bytes], None], event: Callable[[str], None]) -> None:
        self.sc: Any = sc                       # the scenario (hil_contracts.scenario.Scenario)
        self.period = period                    # control period [s]
        self.plant: Any = plant                 # the arm (plant_emulator.plant.ArmPlant): read its state only
        self.c = counters
        self.send = send                        # send(fid, data): one standard data frame on the bus
        self.event = event                      # event(text): the emulator's event log
        self.started = False                    # the plant runs (realtime)
        self.sample_world = [math.inf] * 256    # world instant of each u8 sample counter
        self.last_sent_world = 0.0              # world instant of the newest sample sent
        self.m_last = -1                        # newest sample index taken
        self.injector: Any = None               # emulator-side injections (plant_emulator.injection), if armed
        self.torque_injector: Any = None
        self.drive_injector: Any = None         # a profile's own (cia402: plant_emulator.cia402_inject)

    def unwrap(self, echo: int) -> int:
        """The newest sample index taken whose u8 counter is `echo`."""
        return self.m_last - ((self.m_last - echo) & 0xFF)


def pair_complete(got: list[bool], j: int, c: EmuCounters) -> bool:
    """Lockstep with one frame per axis: axis j's command is in; True (and counted) once every axis' is."""
    if got[j]:
        c.torque_repeat += 1  # a second torque for this axis before the others': newest wins
    got[j] = True
    if not all(got):
        return False
    got[:] = [False] * len(got)
    c.torque_ok += 1
    return True


class DriveState:
    """The surface's state a profile without a sample echo (ODrive, CiA 402) starts from, one axis per joint: the
    watchdog state, the torques, whether the plant may start and on which sample (plant_emulator.drive_profiles
    describes the surface). A base class, not attributes set from outside: the profiles are compiled classes."""

    def __init__(self, n_axes: int = 2) -> None:
        self.watchdog: int = codec.WATCHDOG_WAITING
        self.tau: tuple[float, ...] = (0.0,) * n_axes
        self.start_ok = False
        self.ref_instant = 0.0
        self.applied_index = -1  # no echo on these buses
        self._got = [False] * n_axes


def paired_torques(prof: Any, j: int) -> tuple[float, ...] | None:
    """Lockstep: the joint torques once axis j's command completes the pair (j < 0: not a torque command)."""
    if j < 0:
        return None
    return prof.joint_torques() if pair_complete(prof._got, j, prof.c) else None
