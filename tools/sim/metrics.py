"""Constraint verdicts and torque figures of a run (schema: docs/metrics.md).

Evaluated on the controller's tick grid (the rows of timeseries.csv). The constraint
variables are the paper's (READING.md): D1 = q - q* (true position), D2 = q_hat' - q*'
(the observer's velocity estimate), s = the controller's rho D1 + D2. The same quantities
on the TRUE velocity are reported beside them as *_true fields with their own verdicts,
because the physical arm is what a user cares about.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from firmware_py.core.params import ReferenceParams
from tools.sim.simulator import COLUMNS, SimResult


def _r(x: float) -> float:
    """Round for a stable, readable JSON (12 significant digits)."""
    return float(f"{float(x):.12g}")


TRUE_VELOCITY = re.compile(r"dq\d+$")  # the true-velocity columns (NaN from a real drive)


def sinusoid_velocity(amp, omega, phase, t: np.ndarray) -> np.ndarray:
    """q*'(t) = A w cos(w t + phi) per joint (columns), vectorised: Reference.at(t)[2:4] (or an N-joint
    scenario's per-joint reference) on every tick in one numpy pass instead of 200 000 calls (the same formula;
    numpy's cos may differ from math.cos in the last bit, below the 12 digits the metrics keep)."""
    t = np.asarray(t, dtype=float)
    if not len(amp):
        return np.zeros((len(t), 0))
    return np.column_stack([a * w * np.cos(w * t + ph) for a, w, ph in zip(amp, omega, phase, strict=True)])


def reference_velocity(p: ReferenceParams, t: np.ndarray) -> np.ndarray:
    """The two-link scenario's q*'(t), one column per joint."""
    return sinusoid_velocity(p.amp[:2], p.omega[:2], p.phase[:2], t)


def joint_bounds(res: SimResult) -> tuple[int, Any, Any, Any, Any, np.ndarray]:
    """(joints, rho, Kb1, Kb2, Ks, q*' per tick): the two-link scenario's pairs, or an N-joint result's own."""
    if hasattr(res, "joint_bounds"):  # tools.sim.simulator_n.SimResultN
        return res.joint_bounds()
    c = res.scenario.controller
    return 2, c.rho, c.kb1, c.kb2, c.ks, reference_velocity(c.reference, res.column("t"))


def compute_metrics(res: SimResult) -> dict[str, Any]:
    c = res.scenario.controller
    n_joints, rho, kb1, kb2, ks, ref_v = joint_bounds(res)
    columns = getattr(res, "columns", COLUMNS)
    # every column contiguous (one copy of the series): the element-wise arithmetic below is the same on any
    # layout, and on strided columns it took about half of this function's time (a sweep computes it per run)
    by_column = dict(zip(columns, np.ascontiguousarray(res.series.T), strict=True))
    # every value finite (a real drive has no true velocity: its NaN columns do not count)
    judged = [x for i, x in enumerate(columns) if i > 0 and (res.ground_truth or not TRUE_VELOCITY.match(x))]
    finite = all(bool(np.all(np.isfinite(by_column[x]))) for x in judged)
    joints = []
    held = held_true = True
    for j in range(n_joints):
        n = str(j + 1)
        q, dq, qd = by_column["q" + n], by_column["dq" + n], by_column["qd" + n]
        dq_hat, s_hat, tau = by_column[f"dq{n}_hat"], by_column["s" + n], by_column["tau" + n]
        d1 = q - qd
        d2 = dq_hat - ref_v[:, j]
        d2_true = dq - ref_v[:, j]
        s_true = rho[j] * d1 + d2_true
        a_d1, a_d2, a_s = float(np.max(np.abs(d1))), float(np.max(np.abs(d2))), float(np.max(np.abs(s_hat)))
        a_d2t, a_st = float(np.max(np.abs(d2_true))), float(np.max(np.abs(s_true)))
        m = {
            "max_abs_delta1": _r(a_d1),
            "max_abs_delta2": _r(a_d2),
            "max_abs_s": _r(a_s),
            "rms_delta1": _r(np.sqrt(np.mean(d1 * d1))),
            "max_abs_delta2_true": _r(a_d2t),
            "max_abs_s_true": _r(a_st),
            "kb1": kb1[j], "kb2": kb2[j], "ks": _r(ks[j]),
            "margin_delta1": _r(a_d1 / kb1[j]),
            "margin_delta2": _r(a_d2 / kb2[j]),
            "margin_s": _r(a_s / ks[j]),
            "margin_delta2_true": _r(a_d2t / kb2[j]),
            "margin_s_true": _r(a_st / ks[j]),
            "peak_torque": _r(np.max(np.abs(tau))),
            "rms_torque": _r(np.sqrt(np.mean(tau * tau))),
            "torque_total_variation": _r(np.sum(np.abs(np.diff(tau)))),
            "barrier_hits": int(res.barrier_hits[j]),
            "observer_rms_error": _r(np.sqrt(np.mean((dq_hat - dq) ** 2))),
        }
        m["holds"] = {"delta1": a_d1 <= kb1[j], "delta2": a_d2 <= kb2[j], "s": a_s <= ks[j]}
        m["holds_true"] = {"delta1": a_d1 <= kb1[j], "delta2": a_d2t <= kb2[j], "s": a_st <= ks[j]}
        if not res.ground_truth:  # a real drive: Δ1 on the measured position, no true velocity to judge
            for key in ("max_abs_delta2_true", "max_abs_s_true", "margin_delta2_true", "margin_s_true",
                        "observer_rms_error", "holds_true"):
                del m[key]
        m["holds"] = {k: bool(v and finite) for k, v in m["holds"].items()}
        held = held and all(m["holds"].values())
        if "holds_true" in m:
            m["holds_true"] = {k: bool(v and finite) for k, v in m["holds_true"].items()}
            held_true = held_true and all(m["holds_true"].values())
        joints.append(m)
    out = {"law": c.law, "joints": joints, "all_constraints_held": held,
           "all_true_constraints_held": held_true if res.ground_truth else None, "controller_faults": res.faults}
    if not res.ground_truth:
        out["ground_truth"] = False
    if res.plausibility is not None:  # report mode: what the firmware's encoder monitor would have done
        p = res.plausibility
        out["plausibility"] = {
            "residual_max": [_r(x) for x in p["residual_max"]], "residual_limit": list(p["residual_limit"]),
            "residual_margin": [_r(a / b) for a, b in zip(p["residual_max"], p["residual_limit"], strict=True)],
            "max_accel": [_r(x) for x in p["max_accel"]], "implausible_samples": p["implausible_samples"],
            "would_fault_at_s": None if p["would_fault_at_s"] is None else _r(p["would_fault_at_s"]),
            "would_fault_reason": p["would_fault_reason"]}
    return out


def settings(res: SimResult) -> dict[str, Any]:
    """The run settings recorded beside the metrics (no wall-clock values: byte-identical reruns)."""
    if hasattr(res, "settings"):  # an N-joint result (tools.sim.simulator_n)
        return res.settings()
    sc = res.scenario
    c, s = sc.controller, sc.sensors
    return {
        "scenario": sc.name, "config": sc.source, "law": c.law, "seed": sc.run.seed,
        "duration_s": sc.run.duration_s, "controller_hz": c.rate_hz, "plant_hz": sc.plant.rate_hz,
        "input_map": c.input_map, "observer_input_term": c.observer.input_term,
        "readings": {"m12": sc.model.m12, "coriolis": sc.model.coriolis, "upsilon5": sc.model.upsilon5,
                     "h_mode": c.h_mode},
        "sensors": {"encoder_cpr": s.encoder_cpr, "torque_lsb": c.torque_lsb, "delay_up_s": s.delay_up_s,
                    "delay_down_s": s.delay_down_s, "jitter_s": s.jitter_s},
        "plant_perturb": dict(sc.plant.perturb), "ticks": int(res.series.shape[0]),
    }
