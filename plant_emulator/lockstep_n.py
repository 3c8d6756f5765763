"""The emulated drive bus of an N-joint arm in lockstep: one ODrive axis or one CiA 402 node per joint
(hil_contracts.arm_bus), around the N-joint plant (plant_emulator.plant_n), on any python-can bus.

Why lockstep first: it is the deterministic rehearsal of the N-joint bus (sample 0 once every drive is armed,
then each complete cycle of torque commands advances the plant exactly one control period). The realtime loop
for N joints is plant_emulator.realtime_n (this class's setup, the world clock); the controller on the bus is
firmware_py.arm_drive_node. `rows` is the emulator's log, the sim's truth per sample (plant_emulator.arm_node).

A drive family is the same module as for two joints (plant_emulator.cia402_drive, .odrive_drive): it sees a
DriveHost (plant, send, event log, counters), sends each joint's sample with `send_counts(counts, k, dq)`, and
returns the N joint torques once a cycle is complete.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import can

from firmware_py.core.arm import ArmDynamicsN, make_model
from plant_emulator.drive_host import DriveHost, EmuCounters
from plant_emulator.plant_n import EmulatedDriveN


class LockstepN:
    """The drives of an N-joint scenario's bus on `bus`, in lockstep. `arm`: the true arm (default: the
    scenario's URDF with its perturbations, through Pinocchio)."""

    def __init__(self, sc: Any, bus: can.BusABC, arm: ArmDynamicsN | None = None) -> None:
        if sc.bus is None:
            raise ValueError("the scenario declares no drive bus (bus: {profile: cia402 | odrive-cansimple})")
        self.sc, self.bus = sc, bus
        self.period = 1.0 / sc.controller.rate_hz
        true = arm if arm is not None else make_model("urdf", sc.plant_spec())
        scale = sc.plant.disturbance_scale
        dist = [tuple(dataclasses.replace(d, amp=d.amp * scale) for d in pl.disturbance) for pl in sc.joint_plant]
        limit = [pl.drive_limit if pl.drive_limit is not None else jp.torque_limit
                 for jp, pl in zip(sc.joints, sc.joint_plant, strict=True)]
        self.drive = EmulatedDriveN(true, dist, sc.plant.rate_hz, [p.q0 for p in sc.joint_plant],
                                    [p.dq0 for p in sc.joint_plant], limit, sc.sensors, self.period, sc.run.seed)
        self.c = EmuCounters()
        self.events: list[tuple[float, str]] = []
        self.stop = False
        self.host = DriveHost(sc, self.period, self.drive.plant, self.c, self._send, self.event)
        if sc.bus.profile == "cia402":
            from plant_emulator.cia402_drive import Cia402Drive

            self.profile: Any = Cia402Drive(self.host)
        elif sc.bus.profile == "odrive-cansimple":
            from plant_emulator.odrive_drive import OdriveDrive

            self.profile = OdriveDrive(self.host)
        else:
            raise ValueError(f"bus.profile: {sc.bus.profile} has no N-joint drive emulation (cia402, "
                             "odrive-cansimple)")
        self.torques: list[tuple[float, ...]] = []  # the cycle's torques as the drives applied them, per tick
        self.rows: list[list[float]] = []  # per tick: t, q, dq at its sample, then the torque acting after it
        self._row: list[float] = []

    def _send(self, fid: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.0005)
        except can.CanError:
            self.c.send_errors += 1

    def event(self, text: str) -> None:
        self.events.append((time.time(), text))

    def _sample(self, k: int) -> None:
        counts, _ = self.drive.encoder_for_tick(k)
        plant = self.drive.plant
        self._row = [k * self.period, *plant.q.tolist(), *plant.dq.tolist()]
        self.profile.send_counts(tuple(counts), k, tuple(plant.dq.tolist()))
        if k and k % self.profile.lockstep_status_every == 0:
            self.profile.send_status()  # the drives' heartbeats (ODrive's shows closed loop before sample 0)

    def run(self, n_ticks: int, stall_timeout_s: float = 5.0, stopped: Any = None) -> bool:
        """Sample 0 once every drive is armed; then one period per complete cycle; False if stalled/stopped
        (`stopped()`: e.g. the process' SIGTERM)."""
        prof, recv = self.profile, self.bus.recv
        msg = None

        def halt() -> bool:
            return self.stop or (stopped is not None and stopped())

        while not halt() and not prof.lockstep_armed(msg):
            msg = recv(0.05)
        if halt():
            return False
        k = 0
        self.profile.send_status()
        self._sample(0)
        last = time.monotonic()
        while not halt() and k < n_ticks:
            msg = recv(0.05)
            if msg is None:
                if time.monotonic() - last > stall_timeout_s:
                    self.event(f"lockstep stalled at tick {k}")
                    return False
                continue
            tau = prof.lockstep_frame(msg, k)
            if tau is None:
                continue
            self.drive.command(k, tau)
            self.torques.append(tuple(tau))
            self.rows.append(self._row + self.drive.plant.tau.tolist())
            k += 1
            self._sample(k)
            last = time.monotonic()
        return k >= n_ticks
