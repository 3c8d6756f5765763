"""Deterministic in-process closed loop: EmulatedDrive <-> Controller, tick by tick.

The controller runs at its own rate; its torque is held (zero-order hold) on the plant's
fixed RK4 grid, with steps split exactly at delayed torque arrivals (plant_emulator.plant).
Torque goes through the same LSB quantisation as the bus codec, so an over-the-bus lockstep
run of the same scenario and seed is bit-identical.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from can_dbc.lsb import quantize_torque
from firmware_py.core.controller import Controller
from firmware_py.core.plausibility import OK, VERDICT_NAMES, EncoderMonitor
from hil_contracts.scenario import Scenario
from plant_emulator.emulator import EmulatedDrive

COLUMNS = ("t", "q1", "q2", "dq1", "dq2", "qd1", "qd2", "dq1_hat", "dq2_hat", "s1", "s2", "tau1", "tau2")
ROW = struct.Struct(f"={len(COLUMNS)}d")  # one tick's row as native doubles, packed into the series' own buffer


@dataclass
class SimResult:
    scenario: Scenario
    series: np.ndarray          # one row per controller tick, columns COLUMNS
    barrier_hits: tuple[int, int]
    faults: int
    wall_s: float
    plausibility: dict | None = None  # report mode: what the firmware's encoder monitor would have done
    ground_truth: bool = True   # False (a real drive): q columns are measured, dq columns NaN, tau as sent


    def column(self, name: str) -> np.ndarray:
        return self.series[:, COLUMNS.index(name)]


def simulate(sc: Scenario, progress: Callable[[float], None] | None = None) -> SimResult:
    """Run the scenario for run.duration_s; `progress(fraction)` is called now and then."""
    c = sc.controller
    period = 1.0 / c.rate_hz
    n_ticks = int(round(sc.run.duration_s * c.rate_hz)) + 1
    drive = EmulatedDrive(sc.plant_model, sc.plant, sc.sensors, period, sc.run.seed)
    ctrl = Controller(c)
    enc = drive.encoder
    plant = drive.plant
    rec = ctrl.rec
    pp = c.plausibility
    mon = EncoderMonitor(pp, c.model, c.rate_hz, enc.rad_per_count, c.torque_limit) if pp.enabled else None
    first_fault: tuple[float, str] | None = None
    # the rows packed one after the other into one preallocated buffer that numpy then takes as it is: a list of
    # floats grown a tuple a tick and converted at the end cost ~0.25 µs a tick more (measured interpreted)
    buf = bytearray(ROW.size * n_ticks)
    pack, size = ROW.pack_into, ROW.size
    faults = 0
    t0 = time.perf_counter()
    every = max(1, n_ticks // 100)
    for k in range(n_ticks):
        c1, c2, _ = drive.encoder_for_tick(k)
        q1, q2 = enc.to_rad(c1), enc.to_rad(c2)
        t_k = k * period
        if k == 0:
            ctrl.reset(t_k, q1, q2)
            if mon is not None:
                mon.reset(q1, q2, (ctrl.obs.x2[0], ctrl.obs.x2[1]))
        a, b, da, db = plant.a, plant.b, plant.da, plant.db  # truth at the tick
        verdict = OK if mon is None else mon.check(k, q1, q2)
        tau1, tau2 = ctrl.update(t_k, q1, q2)
        faults += rec.fault
        if mon is not None:  # report mode: the law is not stopped (the firmware would fault)
            if verdict == OK:
                verdict = mon.step(q1, q2, tau1, tau2)
                if verdict != OK and first_fault is None:
                    first_fault = (t_k, VERDICT_NAMES[verdict])
            elif mon.implausible_fault and first_fault is None:
                first_fault = (t_k, VERDICT_NAMES[verdict])
        drive.command(k, quantize_torque(tau1), quantize_torque(tau2))  # what decode(encode()) on the bus gives
        pack(buf, k * size, t_k, a, b, da, db, rec.q_ref[0], rec.q_ref[1], rec.dq_hat[0], rec.dq_hat[1], rec.s[0],
             rec.s[1], plant.tau1, plant.tau2)
        if progress is not None and k % every == 0:
            progress(k / n_ticks)
    if progress is not None:
        progress(1.0)
    series = np.frombuffer(buf, dtype=np.float64).reshape(n_ticks, len(COLUMNS))
    plaus = None
    if mon is not None:
        plaus = {"residual_max": list(mon.st.residual_max), "residual_limit": list(pp.residual_limit),
                 "implausible_samples": mon.st.implausible, "max_accel": list(mon.amax),
                 "would_fault_at_s": None if first_fault is None else first_fault[0],
                 "would_fault_reason": None if first_fault is None else first_fault[1]}
    return SimResult(sc, series, (ctrl.barrier_hits[0], ctrl.barrier_hits[1]), faults, time.perf_counter() - t0, plaus)
