"""Encoder plausibility: catch a sensor that sends valid frames with wrong values (docs/safety.md).

CRC and counter prove a frame arrived intact and in order; they say nothing about whether the
counts in it are true. Two checks, both pure (plain floats in, a verdict out), run by the firmware
on every accepted sample and by the in-process simulation in report mode:

1. Kinematic limits (per sample, no model): with T the period, dq one encoder count, J the sample
   timing uncertainty, v_max / a_max the joint's speed / acceleration limits,
       |q_k - q_a| <= n T v_max + 2 dq + 2 J v_max                       (n periods since sample a)
       |q_k - 2 q_{k-1} + q_{k-2}| <= a_max T^2 + 3 dq + 2 J (v + a_max T) (three consecutive samples)
   v is the residual observer's speed estimate, capped at v_max. A sample that breaks one is implausible: it is
   rejected (the tick is a miss) and `max_implausible` of them within `window` samples fault.
   Catches noise bursts, glitches and jumps larger than the arm can move.

2. Model residual (dynamics consistency): an extended-state observer of order 1 on the nominal
   model, independent of the control observer, at `residual_bandwidth`, fed with the measured
   positions and the torque that was sent. Its disturbance state times M(q) is the torque that
   the nominal model cannot explain. Disturbances and model error stay below `residual_limit`;
   a stuck encoder (the observer sees torque but no motion, or a moving joint stopping dead),
   a jammed joint or a drive that does not apply the torque drive it over; `residual_hold`
   samples in a row over the limit fault. Armed `settle_s` after enable (the observer's own
   start-up transient).

Not detectable from positions alone: an encoder that freezes while the joint is at rest and the
torque just holds it (nothing contradicts the frozen value until the torque asks for motion), and
a slowly drifting offset (consistent with a small disturbance). Both are stated in docs/safety.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_py.core.dynamics import ArmDynamics
from firmware_py.core.model import ArmModel
from firmware_py.core.numeric import finite
from firmware_py.core.observer import ExtendedStateObserver
from firmware_py.core.params import ObserverKind, ObserverParams, PlausibilityParams

OK, IMPLAUSIBLE, RESIDUAL = 0, 1, 2
VERDICT_NAMES = {OK: "ok", IMPLAUSIBLE: "implausible", RESIDUAL: "residual"}


def auto_max_accel(model: ArmModel, torque_limit: tuple[float, float], v_max: tuple[float, float],
                   margin: float = 2.0) -> tuple[float, float]:
    """A bound on |q''_j| the arm can reach: max over a posture grid of |M^-1 (tau - h)|_j with
    |tau_k| at the limits and |q'| <= v_max, times `margin` (disturbances, model error)."""
    dyn = ArmDynamics(model)
    best = [0.0, 0.0]
    n = 24
    for i in range(n):
        a = -math.pi + 2.0 * math.pi * i / n
        for k in range(n):
            b = -math.pi + 2.0 * math.pi * k / n
            g11, g12, g22 = dyn.inverse_mass(b)
            hmax = [0.0, 0.0]
            for s1 in (-1.0, 1.0):
                for s2 in (-1.0, 1.0):
                    h1, h2 = dyn.bias(a, b, s1 * v_max[0], s2 * v_max[1])
                    hmax[0], hmax[1] = max(hmax[0], abs(h1)), max(hmax[1], abs(h2))
            e1, e2 = torque_limit[0] + hmax[0], torque_limit[1] + hmax[1]
            best[0] = max(best[0], abs(g11) * e1 + abs(g12) * e2)
            best[1] = max(best[1], abs(g12) * e1 + abs(g22) * e2)
    return margin * best[0], margin * best[1]


@dataclass(slots=True)
class MonitorState:
    """What the monitor last computed (overwritten in place; logged by the caller)."""

    residual: tuple[float, float] = (0.0, 0.0)   # unexplained torque [N m]
    residual_max: list[float] = field(default_factory=lambda: [0.0, 0.0])  # largest |residual| since armed
    implausible: int = 0                         # samples rejected as implausible since reset
    over_in_row: int = 0                         # samples in a row with the residual over its limit


class EncoderMonitor:
    """Plausibility of the measured joint positions (see the module docstring)."""

    __slots__ = ("p", "dt", "dq", "vmax", "amax", "lim", "dyn", "eso", "st", "_qa", "_qb", "_ia", "_ib",
                 "_recent", "_tau", "why", "_armed_at", "_n", "_tol_speed0", "_tol_acc0",
                 "_jitter2", "_hold")

    def __init__(self, p: PlausibilityParams, model: ArmModel, rate_hz: float, rad_per_count: float,
                 torque_limit: tuple[float, float]) -> None:
        self.p = p
        self.dt = 1.0 / rate_hz
        self.dq = rad_per_count
        # lists, not tuples: compiled, a fixed-length tuple read at a variable index j is first boxed whole
        # (a tuple and two floats allocated per read); a list read is a borrowed item, unboxed
        self.vmax: list[float] = list(p.max_speed)
        self.amax: list[float] = list(p.max_accel if p.max_accel is not None
                                      else auto_max_accel(model, torque_limit, p.max_speed))
        self.lim = p.residual_limit
        self.dyn = ArmDynamics(model)
        self.eso = ExtendedStateObserver(ObserverParams(kind=ObserverKind.ESO, eso_bandwidth=p.residual_bandwidth,
                                                        eso_order=1), self.dt)
        T, J = self.dt, p.sample_jitter_s
        self._tol_speed0: list[float] = [2.0 * self.dq + 2.0 * J * v for v in self.vmax]
        self._tol_acc0: list[float] = [a * T * T + 3.0 * self.dq for a in self.amax]
        # the config struct stays interpreted: a read of its field a tick is a generic attribute lookup (~1 k
        # instructions compiled); 2 J is the product the tolerance starts with, so the value is the same double
        self._jitter2: float = 2.0 * J
        self._hold: int = p.residual_hold
        self.st = MonitorState()
        self.why = ""  # what the last implausible sample broke (a string only on that rare path)
        self._recent = [-(1 << 40)] * p.max_implausible  # indices of the latest implausible samples (ring)
        self.reset(0.0, 0.0, (0.0, 0.0), 0)

    def reset(self, q1: float, q2: float, dq: tuple[float, float], index: int = 0) -> None:
        """On enable: the first sample (its unwrapped index) and the control observer's start velocity."""
        self.eso.reset((q1, q2), dq)
        self._qa, self._qb = [q1, q2], [q1, q2]
        self._ia, self._ib = index, -(1 << 30)  # no second sample yet: no acceleration test
        self._tau = (0.0, 0.0)
        self._n = 0
        self._armed_at = int(math.ceil(self.p.settle_s / self.dt))
        for i in range(len(self._recent)):
            self._recent[i] = -(1 << 40)
        st = self.st
        st.residual, st.implausible, st.over_in_row = (0.0, 0.0), 0, 0
        st.residual_max[0] = st.residual_max[1] = 0.0

    # --- 1. kinematic limits ----------------------------------------------------------------
    def check(self, index: int, q1: float, q2: float) -> int:
        """OK or IMPLAUSIBLE for the sample with unwrapped index `index`; an implausible one is not
        taken as history. FAULT is due when `implausible_fault` is true afterwards."""
        bad = self._implausible(0, index, q1) or self._implausible(1, index, q2)
        if bad:
            st = self.st
            self._recent[st.implausible % len(self._recent)] = index
            st.implausible += 1
            return IMPLAUSIBLE
        self._qb[0], self._qb[1], self._ib = self._qa[0], self._qa[1], self._ia
        self._qa[0], self._qa[1], self._ia = q1, q2, index
        return OK

    def _implausible(self, j: int, index: int, q: float) -> bool:
        n = index - self._ia
        if n <= 0:
            return False
        T = self.dt
        qa = self._qa[j]
        step = abs(q - qa)
        tol = n * T * self.vmax[j] + self._tol_speed0[j]
        if step > tol:
            self.why = (f"joint {j + 1} moved {step * 1e3:.2f} mrad in {n} period(s): over max_speed "
                        f"{self.vmax[j]:g} rad/s (allowed {tol * 1e3:.2f} mrad)")
            return True
        if n == 1 and self._ia - self._ib == 1:
            # sampling-instant error e in [0, J] per sample: the second difference errs by v (e_k - 2e_k-1 + e_k-2),
            # at most 2 J v; v from the residual observer (filtered: noise does not widen the tolerance)
            v = abs(self.eso.x2[j])
            v = v if v < self.vmax[j] else self.vmax[j]
            tol = self._tol_acc0[j] + self._jitter2 * (v + self.amax[j] * T)
            d2 = abs(q - 2.0 * qa + self._qb[j])
            if d2 > tol:
                self.why = (f"joint {j + 1} second difference {d2 * 1e3:.2f} mrad: over max_accel "
                            f"{self.amax[j]:.0f} rad/s^2 (allowed {tol * 1e3:.2f} mrad)")
                return True
        return False

    @property
    def implausible_fault(self) -> bool:
        """`max_implausible` implausible samples within the last `window` sample indices."""
        recent = self._recent
        newest = recent[(self.st.implausible - 1) % len(recent)]
        return newest - min(recent) < self.p.window

    # --- 2. model residual ------------------------------------------------------------------
    def step(self, q1: float, q2: float, tau1: float, tau2: float) -> int:
        """Advance the residual observer with a plausible sample and the torque sent now (it acts
        over the coming period); RESIDUAL once the limit was exceeded `residual_hold` times in a row."""
        self._advance(q1, q2, tau1, tau2)
        self._tau = (tau1, tau2)
        return self._judge(q2)

    def coast(self) -> None:
        """A tick without a usable sample (the drive holds the last torque): propagate on the model
        alone (the estimate as the measurement: zero innovation)."""
        x1 = self.eso.x1
        self._advance(x1[0], x1[1], self._tau[0], self._tau[1])
        self._n += 1

    def _advance(self, y1: float, y2: float, tau1: float, tau2: float) -> None:
        eso = self.eso
        x1, x2 = eso.x1, eso.x2
        f1, f2 = self.dyn.accel(x1[0], x1[1], x2[0], x2[1], tau1, tau2)
        eso.update(0, y1, f1)
        eso.update(1, y2, f2)

    def _judge(self, q2: float) -> int:
        st = self.st
        self._n += 1
        m11, m12, m22 = self.dyn.mass_matrix(q2)
        d = self.eso.d
        r1, r2 = m11 * d[0] + m12 * d[1], m12 * d[0] + m22 * d[1]
        st.residual = (r1, r2)
        if self._n < self._armed_at:
            return OK
        a1, a2 = abs(r1), abs(r2)
        mx = st.residual_max
        if a1 > mx[0]:
            mx[0] = a1
        if a2 > mx[1]:
            mx[1] = a2
        if a1 > self.lim[0] or a2 > self.lim[1] or not (finite(r1) and finite(r2)):
            st.over_in_row += 1
            if st.over_in_row >= self._hold:
                return RESIDUAL
        else:
            st.over_in_row = 0
        return OK
