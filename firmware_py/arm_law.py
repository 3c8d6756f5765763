"""The N-joint controller's tick policy, the same whatever bus brings the samples (firmware_py.arm_node over the
bsm-hil arm profile, firmware_py.arm_drive_node over ODrive or CiA 402 nodes): a lost or stale sample is a miss
(the observer coasts, nothing is sent); more than MAX_MISSED in a row, or a non-finite torque: FAULT, zero torque
until the run ends. Logged per tick: k, q*, q'-hat, s, tau per joint, the fault flag and the tick's work.
With the encoder plausibility monitor (firmware_py.core.plausibility_n, docs/safety.md) every fresh sample is
checked before the law may use it: an implausible one is a miss, `max_implausible` within `window` fault
(ENCODER_IMPLAUSIBLE); the model residual over a joint's limit for `residual_hold` samples faults
(MODEL_RESIDUAL), except in a dry run (nothing is sent, so the arm cannot follow the torque: only logged).

Why one object: the two nodes differ only in how a sample arrives (groups with a counter, or one frame per node
with no counter); the policy that keeps the torque never stale and the log the sim's must not drift apart.
"""

from __future__ import annotations

import math
import time
from typing import Any

from firmware_py.core.plausibility import OK, RESIDUAL

MAX_AGE_S = 0.002  # realtime: a sample older than this at the tick (its oldest frame's kernel stamp) is not used
MAX_MISSED = 2
DEAD_S = 0.05  # realtime: no complete sample for this long observed awake: the emulator (or the drives) are dead
OWN_STALL_S = 0.0005  # a wake-up later than its timeout (or its frame) by more than this: our own stall
WATCH_WAKE_S = 0.01  # the longest receive wait while the watch runs (it sees a silence within this)


class SilenceWatch:
    """Realtime: no complete sample for DEAD_S observed awake, once the law has started, is a dead emulator (or
    dead drives): ENCODER_TIMEOUT, zero torque. The two-link world-clock rule (firmware_py.loops.WorldClockTicks)
    for the N-joint loops: a silent bus is a world that has paused, so a miss is counted only when the next sample
    shows the gap; but a silence this process observed while it was running is not a pause, and without this
    watch a sample that never comes was never a fault (the drives' own watchdogs were the only guard). Time this
    process was itself descheduled (a wake-up more than OWN_STALL_S past its timeout or its frame) is not
    counted: it could not observe the bus then. Clock-free: the caller passes the monotonic times."""

    def __init__(self, dead_s: float = DEAD_S) -> None:
        self.dead_s, self.silent_s, self.own_stalled_s = dead_s, 0.0, 0.0

    def waited(self, t_wait: float, timeout: float, now: float, arrival: float | None, fresh: bool) -> bool:
        """One receive from monotonic t_wait with `timeout`, returned at `now` (`arrival`: its frame's receive
        time, None: no frame); `fresh`: a complete sample came. True once the silence exceeds the bound."""
        if fresh:
            self.silent_s = 0.0
            return False
        due = t_wait + timeout if arrival is None else max(t_wait, min(arrival, t_wait + timeout))
        late = now - due
        own = late if late > OWN_STALL_S else 0.0
        self.own_stalled_s += own
        self.silent_s += max(0.0, now - t_wait - own)
        return self.silent_s > self.dead_s

    def after(self, t_wait: float, timeout: float, msg: Any, fresh: bool) -> bool:
        """waited() after one bus.recv(timeout) begun at monotonic t_wait (its frame's kernel stamp, epoch, turned
        monotonic): the call both N-joint loops make."""
        now = time.monotonic()
        ts = getattr(msg, "timestamp", 0.0) if msg is not None else None
        arrival = None if msg is None else (now - max(0.0, time.time() - ts) if ts else now)
        return self.waited(t_wait, timeout, now, arrival, fresh)

    def report(self) -> dict[str, float]:
        """controller.json "silence_watch": the bound and this process' own stalls it did not count."""
        return {"dead_s": self.dead_s, "own_stalled_s": self.own_stalled_s}

    def why(self) -> str:
        return (f"ENCODER_TIMEOUT: no complete sample for {self.silent_s * 1e3:.1f} ms observed awake (the bound is "
                f"{self.dead_s * 1e3:g} ms; the emulator or the drives are silent)")


class LawTicks:
    """The per-joint law (firmware_py.core.controller_n.ControllerN) ticked on samples; counts and the log."""

    def __init__(self, ctrl: Any, n: int, period: float, realtime: bool, info: dict[str, Any],
                 monitor: Any = None, judge_residual: bool = True) -> None:
        self.ctrl, self.n, self.period, self.realtime = ctrl, n, period, realtime
        self.info = info  # stale, lost, misses, fault: the node's controller.json counters
        self.k, self.missed_run, self.faulted, self.started = -1, 0, False, False
        self.rows: list[float] = []
        self.mon, self.judge_residual = monitor, judge_residual  # plausibility_n.EncoderMonitorN or None
        info.setdefault("implausible", 0)

    def _coast(self) -> None:
        self.ctrl.coast()
        if self.mon is not None:
            self.mon.coast()

    def plausibility_report(self) -> dict[str, Any] | None:
        """controller.json "plausibility": what the monitor saw (None without one)."""
        m = self.mon
        return None if m is None else {"residual_max": list(m.residual_max), "residual_limit": list(m.lim),
                                       "implausible_samples": m.implausible, "max_accel": list(m.amax)}

    def sample(self, gap: int, rx: float, q: list[float]) -> list[float] | None:
        """Sample k + gap (gap - 1 lost in between) received at epoch `rx`, angles q: the torques to send (zeros
        once faulted), or None when this sample is a miss (nothing is sent)."""
        info, ctrl = self.info, self.ctrl
        info["lost"] += gap - 1
        self.k += gap
        k = self.k
        run = self.missed_run + gap - 1  # misses in a row before this sample (a lost sample is one)
        for _ in range(gap - 1 if self.started else 0):
            self._coast()
        fresh = not (self.realtime and rx and time.time() - rx > MAX_AGE_S)
        if not fresh:
            info["stale"] += 1
        self.missed_run = 0 if fresh else run + 1
        if max(run, self.missed_run) > MAX_MISSED and not self.faulted:
            self.fault(f"ENCODER_TIMEOUT at tick {k}")
        if not fresh and not self.faulted:
            info["misses"] += 1
            if self.started:
                self._coast()
            return None
        mon = self.mon
        if not self.started:
            info["law_started_epoch"] = time.time()  # (to set beside other logs: the launcher's injections)
            ctrl.reset(k * self.period, q)
            if mon is not None:
                mon.reset(q, ctrl.obs.x2, k)
            self.started = True
        elif mon is not None and not self.faulted and mon.check(k, q) != OK:
            info["implausible"] += 1
            if mon.implausible_fault:
                self.fault(f"ENCODER_IMPLAUSIBLE at tick {k}: {mon.why}")
                return [0.0] * self.n
            info["misses"] += 1   # rejected: the law never sees it (the observer coasts, nothing is sent)
            self._coast()
            return None
        tau = [0.0] * self.n if self.faulted else ctrl.update(k * self.period, q)
        if ctrl.rec.fault and not self.faulted:
            self.fault(f"NONFINITE at tick {k}")
            tau = [0.0] * self.n
        if mon is not None and not self.faulted and mon.step(q, tau) == RESIDUAL and self.judge_residual:
            self.fault(f"MODEL_RESIDUAL at tick {k}: {mon.why}")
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


def law_for(sc: Any, ctrl: Any, realtime: bool, info: dict[str, Any], dry_run: bool = False) -> LawTicks:
    """The scenario's tick policy with its encoder monitor (the law's own nominal arm; the encoder's resolution):
    the one construction both N-joint nodes use."""
    from firmware_py.core.plausibility_n import monitor_for

    mon = monitor_for(sc.controller, sc.joints, ctrl.dyn, 2.0 * math.pi / sc.sensors.encoder_cpr)
    return LawTicks(ctrl, sc.n, 1.0 / sc.controller.rate_hz, realtime, info, mon, judge_residual=not dry_run)
