"""Deterministic in-process closed loop of an N-joint arm (hil_contracts.arm_scenario): EmulatedDriveN <->
ControllerN, tick by tick, with the two-link simulator's order of events (tools.sim.simulator): encoder sample
for tick k, the law, the drive. The torque is on the controller's LSB grid; it does not pass the bsm-hil bus
codec, whose int16 range (+-32.767 N m) an industrial arm's shoulder exceeds (the bus for N axes is not done,
docs/arm.md).

Its result has the two-link result's shape (series one row per tick, `column(name)`, columns
t, q1..qn, dq1..dqn, qd1..qdn, dq1_hat.., s1.., tau1..), so tools.sim.metrics and the report read both.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_py.core.arm import ArmDynamicsN, make_model
from firmware_py.core.controller_n import ControllerN
from firmware_py.core.plausibility import OK, VERDICT_NAMES
from firmware_py.core.plausibility_n import monitor_for, report
from hil_contracts import urdf_model  # noqa: F401 - registers the "urdf" arm model
from hil_contracts.arm_scenario import ArmScenario
from plant_emulator.plant_n import EmulatedDriveN
from tools.sim.metrics import sinusoid_velocity


def columns(n: int) -> tuple[str, ...]:
    groups = ("q{}", "dq{}", "qd{}", "dq{}_hat", "s{}", "tau{}")
    return ("t",) + tuple(g.format(j + 1) for g in groups for j in range(n))


@dataclass
class SimResultN:
    scenario: ArmScenario
    series: np.ndarray
    barrier_hits: tuple[int, ...]
    faults: int
    wall_s: float
    plausibility: dict | None = None
    ground_truth: bool = True

    @property
    def columns(self) -> tuple[str, ...]:
        return columns(self.scenario.n)

    def column(self, name: str) -> np.ndarray:
        return self.series[:, self.columns.index(name)]

    def joint_bounds(self) -> tuple[int, list[float], list[float], list[float], list[float], np.ndarray]:
        """(n, rho, Kb1, Kb2, Ks, q*' per tick) for tools.sim.metrics."""
        js = self.scenario.joints
        t = self.column("t")
        ref_v = sinusoid_velocity([jp.ref_amp for jp in js], [jp.ref_omega for jp in js],
                                  [jp.ref_phase for jp in js], t) if len(t) else np.zeros((0, len(js)))
        return (len(js), [jp.rho for jp in js], [jp.kb1 for jp in js], [jp.kb2 for jp in js],
                [jp.ks for jp in js], ref_v)

    def settings(self) -> dict[str, Any]:
        sc = self.scenario
        c, s = sc.controller, sc.sensors
        return {"scenario": sc.name, "config": sc.source, "law": c.law, "seed": sc.run.seed,
                "duration_s": sc.run.duration_s, "controller_hz": c.rate_hz, "plant_hz": sc.plant.rate_hz,
                "input_map": c.input_map, "observer_input_term": c.observer.input_term,
                "model": {"urdf": sc.model.urdf, "base": sc.model.base, "tip": sc.model.tip,
                          "joints": [j.name for j in sc.joints]},
                "sensors": {"encoder_cpr": s.encoder_cpr, "torque_lsb": c.torque_lsb, "delay_up_s": s.delay_up_s,
                            "delay_down_s": s.delay_down_s, "jitter_s": s.jitter_s},
                "plant_perturb": {"links": {k: {"mass": v.mass, "inertia": v.inertia, "com": list(v.com)}
                                            for k, v in sc.plant.links.items()},
                                  "payload_kg": sc.plant.payload_kg,
                                  "disturbance_scale": sc.plant.disturbance_scale},
                "ticks": int(self.series.shape[0])}


def models(sc: ArmScenario) -> tuple[ArmDynamicsN, ArmDynamicsN]:
    """(nominal, true) arms of the scenario."""
    return make_model("urdf", sc.nominal_spec()), make_model("urdf", sc.plant_spec())


def simulate_arm(sc: ArmScenario, progress: Callable[[float], None] | None = None,
                 arms: Sequence[ArmDynamicsN] | None = None) -> SimResultN:
    """Run the scenario for run.duration_s; `arms` = (nominal, true) replaces the URDF's (tests: built-in)."""
    c = sc.controller
    nominal, true = arms if arms is not None else models(sc)
    n = sc.n
    period = 1.0 / c.rate_hz
    n_ticks = int(round(sc.run.duration_s * c.rate_hz)) + 1
    scale = sc.plant.disturbance_scale
    dist = [tuple(dataclasses_replace_amp(d, scale) for d in pl.disturbance) for pl in sc.joint_plant]
    drive_limit = [pl.drive_limit if pl.drive_limit is not None else jp.torque_limit
                   for jp, pl in zip(sc.joints, sc.joint_plant, strict=True)]
    drive = EmulatedDriveN(true, dist, sc.plant.rate_hz, [p.q0 for p in sc.joint_plant],
                           [p.dq0 for p in sc.joint_plant], drive_limit, sc.sensors, period, sc.run.seed)
    ctrl = ControllerN(c, sc.joints, nominal)
    enc, plant, rec = drive.encoder, drive.plant, ctrl.rec
    mon = monitor_for(c, sc.joints, nominal, 2.0 * math.pi / sc.sensors.encoder_cpr)
    first_fault: tuple[float, str] | None = None
    flat: list[float] = []
    faults = 0
    t0 = time.perf_counter()
    every = max(1, n_ticks // 100)
    for k in range(n_ticks):
        counts, _ = drive.encoder_for_tick(k)
        q = [enc.to_rad(x) for x in counts]
        t_k = k * period
        if k == 0:
            ctrl.reset(t_k, q)
            if mon is not None:
                mon.reset(q, ctrl.obs.x2)
        truth_q, truth_dq = plant.q.tolist(), plant.dq.tolist()
        verdict = OK if mon is None else mon.check(k, q)
        tau = ctrl.update(t_k, q)
        faults += rec.fault
        if mon is not None:  # report mode: the law is not stopped (the firmware would fault)
            if verdict == OK:
                verdict = mon.step(q, tau)
                if verdict != OK and first_fault is None:
                    first_fault = (t_k, VERDICT_NAMES[verdict])
            elif mon.implausible_fault and first_fault is None:
                first_fault = (t_k, VERDICT_NAMES[verdict])
        drive.command(k, tau)  # already on the LSB grid (ControllerN._limit); no 16-bit bus range here
        flat.append(t_k)
        flat += truth_q
        flat += truth_dq
        flat += rec.q_ref
        flat += rec.dq_hat
        flat += rec.s
        flat += plant.tau.tolist()
        if progress is not None and k % every == 0:
            progress(k / n_ticks)
    if progress is not None:
        progress(1.0)
    series = np.array(flat, dtype=float).reshape(-1, 1 + 6 * n)
    return SimResultN(sc, series, tuple(ctrl.barrier_hits), faults, time.perf_counter() - t0,
                      None if mon is None else report(mon, first_fault))


def dataclasses_replace_amp(d: Any, scale: float) -> Any:
    """A disturbance term with its amplitude x scale (scale 1: the term itself)."""
    if scale == 1.0:
        return d
    import dataclasses

    return dataclasses.replace(d, amp=d.amp * scale)


def simulate_scenario(sc: Any, progress: Callable[[float], None] | None = None) -> Any:
    """Either kind of scenario: a two-link one through tools.sim.simulator, an N-joint one through this module."""
    if isinstance(sc, ArmScenario):
        return simulate_arm(sc, progress)
    from tools.sim.simulator import simulate

    return simulate(sc, progress)
