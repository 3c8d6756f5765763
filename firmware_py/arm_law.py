"""The N-joint controller's tick policy, the same whatever bus brings the samples (firmware_py.arm_node over the
bsm-hil arm profile, firmware_py.arm_drive_node over ODrive or CiA 402 nodes): a lost or stale sample is a miss
(the observer coasts, nothing is sent); more than MAX_MISSED in a row, or a non-finite torque: FAULT, zero torque
until the run ends. Logged per tick: k, q*, q'-hat, s, tau per joint, the fault flag and the tick's work.

Why one object: the two nodes differ only in how a sample arrives (groups with a counter, or one frame per node
with no counter); the policy that keeps the torque never stale and the log the sim's must not drift apart.
"""

from __future__ import annotations

import time
from typing import Any

MAX_AGE_S = 0.002  # realtime: a sample older than this at the tick (its oldest frame's kernel stamp) is not used
MAX_MISSED = 2


class LawTicks:
    """The per-joint law (firmware_py.core.controller_n.ControllerN) ticked on samples; counts and the log."""

    def __init__(self, ctrl: Any, n: int, period: float, realtime: bool, info: dict[str, Any]) -> None:
        self.ctrl, self.n, self.period, self.realtime = ctrl, n, period, realtime
        self.info = info  # stale, lost, misses, fault: the node's controller.json counters
        self.k, self.missed_run, self.faulted, self.started = -1, 0, False, False
        self.rows: list[float] = []

    def sample(self, gap: int, rx: float, q: list[float]) -> list[float] | None:
        """Sample k + gap (gap - 1 lost in between) received at epoch `rx`, angles q: the torques to send (zeros
        once faulted), or None when this sample is a miss (nothing is sent)."""
        info, ctrl = self.info, self.ctrl
        info["lost"] += gap - 1
        self.k += gap
        k = self.k
        run = self.missed_run + gap - 1  # misses in a row before this sample (a lost sample is one)
        for _ in range(gap - 1 if self.started else 0):
            ctrl.coast()
        fresh = not (self.realtime and rx and time.time() - rx > MAX_AGE_S)
        if not fresh:
            info["stale"] += 1
        self.missed_run = 0 if fresh else run + 1
        if max(run, self.missed_run) > MAX_MISSED and not self.faulted:
            self.fault(f"ENCODER_TIMEOUT at tick {k}")
        if not fresh and not self.faulted:
            info["misses"] += 1
            if self.started:
                ctrl.coast()
            return None
        if not self.started:
            ctrl.reset(k * self.period, q)
            self.started = True
        tau = [0.0] * self.n if self.faulted else ctrl.update(k * self.period, q)
        if ctrl.rec.fault and not self.faulted:
            self.fault(f"NONFINITE at tick {k}")
            tau = [0.0] * self.n
        return tau

    def fault(self, why: str) -> None:
        """Zero torque with the enabled flag clear from now until the run ends."""
        self.faulted = True
        if self.info.get("fault") is None:
            self.info["fault"] = why

    def log(self, tau: list[float], t_work: float) -> None:
        rec = self.ctrl.rec
        self.rows += [float(self.k), *rec.q_ref, *rec.dq_hat, *rec.s, *tau, float(self.faulted),
                      (time.perf_counter() - t_work) * 1e6]
