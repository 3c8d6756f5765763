"""Encoder plausibility for N joints: the two-link monitor's two checks (firmware_py.core.plausibility) per joint,
on any arm behind the N-joint model interface (firmware_py.core.arm).

Why a separate class beside the two-link one: that one is the compiled product path, unrolled for two joints
and bit-identical to its goldens. This one loops over joints with the same formulas:

1. Kinematic limits per joint j (no model), n periods since the last plausible sample a:
       |q_k - q_a| <= n T v_max_j + 2 dq + 2 J v_max_j
       |q_k - 2 q_k-1 + q_k-2| <= a_max_j T^2 + 3 dq + 2 J (v + a_max_j T)
   A sample that breaks one is rejected (the tick is a miss); `max_implausible` within `window` fault.
2. Model residual: an order-1 extended-state observer on the nominal arm at `residual_bandwidth`, fed with the
   measured positions and the torque sent; M(q) d_hat is the torque the model cannot explain, and
   `residual_hold` samples in a row over a joint's `residual_limit` fault (after `settle_s`).

The per-joint limits (max_speed, max_accel, residual_limit) are the joints' (controller_n.JointParams); the rest is
the scenario's `plausibility:` section (core.params.PlausibilityParams without its two-link pairs). With
max_accel unset, the bound is `margin` x the largest |[M^-1 (tau - h)]_j| over seeded random postures, every
torque at its limit and every speed sign at max_speed (a grid, as the two-link bound uses, is 24^N postures).
Pure: plain floats in, a verdict out; the firmware runs it on every accepted sample, the sim in report mode.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence

from firmware_py.core.arm import ArmDynamicsN
from firmware_py.core.controller_n import JointParams
from firmware_py.core.observer import ExtendedStateObserver
from firmware_py.core.params import ControllerParams, ObserverKind, ObserverParams, PlausibilityParams
from firmware_py.core.plausibility import IMPLAUSIBLE, OK, RESIDUAL

AUTO_POSTURES = 200        # seeded random postures of the max_accel bound
AUTO_SPEED_CORNERS = 16    # speed-sign patterns per posture (all 2^N up to 4 joints, seeded ones beyond)
RESIDUAL_FRACTION = 0.25   # residual_limit unset: this fraction of the joint's torque limit


def auto_max_accel_n(dyn: ArmDynamicsN, torque_limit: Sequence[float], v_max: Sequence[float],
                     margin: float = 2.0, seed: int = 0) -> list[float]:
    """A bound on |q''_j| the arm can reach (see the module docstring); deterministic for a seed."""
    n = dyn.n
    rng = random.Random(seed)
    corners = ([[(1.0 if (c >> i) & 1 else -1.0) for i in range(n)] for c in range(1 << n)]
               if (1 << n) <= AUTO_SPEED_CORNERS else
               [[rng.choice((-1.0, 1.0)) for _ in range(n)] for _ in range(AUTO_SPEED_CORNERS)])
    best = [0.0] * n
    for _ in range(AUTO_POSTURES):
        q = [rng.uniform(-math.pi, math.pi) for _ in range(n)]
        g = dyn.inverse_mass(q)
        hmax = [0.0] * n
        for sgn in corners:
            h = dyn.bias(q, [s * v for s, v in zip(sgn, v_max, strict=True)])
            hmax = [max(a, abs(b)) for a, b in zip(hmax, h, strict=True)]
        e = [t + h for t, h in zip(torque_limit, hmax, strict=True)]
        for j in range(n):
            best[j] = max(best[j], sum(abs(g[j][k]) * e[k] for k in range(n)))
    return [margin * b for b in best]


class EncoderMonitorN:
    """Plausibility of N measured joint positions (see the module docstring)."""

    def __init__(self, p: PlausibilityParams, dyn: ArmDynamicsN, rate_hz: float, rad_per_count: float,
                 torque_limit: Sequence[float], max_speed: Sequence[float],
                 max_accel: Sequence[float | None] | None = None,
                 residual_limit: Sequence[float | None] | None = None) -> None:
        n = dyn.n
        self.p, self.n, self.dyn = p, n, dyn
        self.dt = 1.0 / rate_hz
        self.dq = rad_per_count
        self.vmax = [float(v) for v in max_speed]
        given = list(max_accel) if max_accel is not None else [None] * n
        auto = auto_max_accel_n(dyn, torque_limit, self.vmax) if any(a is None for a in given) else [0.0] * n
        self.amax = [float(a) if a is not None else auto[j] for j, a in enumerate(given)]
        lims = list(residual_limit) if residual_limit is not None else [None] * n
        self.lim = [float(r) if r is not None else RESIDUAL_FRACTION * float(t)
                    for r, t in zip(lims, torque_limit, strict=True)]
        self.eso = ExtendedStateObserver(ObserverParams(kind=ObserverKind.ESO, eso_bandwidth=p.residual_bandwidth,
                                                        eso_order=1), self.dt, n)
        T, J = self.dt, p.sample_jitter_s
        self._tol_speed0 = [2.0 * self.dq + 2.0 * J * v for v in self.vmax]
        self._tol_acc0 = [a * T * T + 3.0 * self.dq for a in self.amax]
        self.residual = [0.0] * n        # unexplained torque [N m], the last judged sample
        self.residual_max = [0.0] * n    # largest |residual| since armed [N m]
        self.implausible = 0             # samples rejected as implausible since reset
        self.over_in_row = 0             # samples in a row with a residual over its limit
        self.why = ""                    # what the last implausible or residual verdict broke
        self._recent = [-(1 << 40)] * p.max_implausible
        self.reset([0.0] * n, [0.0] * n, 0)

    def reset(self, q: Sequence[float], dq: Sequence[float], index: int = 0) -> None:
        """On enable: the first sample (its unwrapped index) and the control observer's start velocity."""
        self.eso.reset(tuple(q), tuple(dq))
        self._qa, self._qb = list(q), list(q)
        self._ia, self._ib = index, -(1 << 30)
        self._tau = [0.0] * self.n
        self._k = 0
        self._armed_at = int(math.ceil(self.p.settle_s / self.dt))
        self._recent = [-(1 << 40)] * len(self._recent)
        self.implausible = self.over_in_row = 0
        self.residual = [0.0] * self.n
        self.residual_max = [0.0] * self.n

    # --- 1. kinematic limits ----------------------------------------------------------------
    def check(self, index: int, q: Sequence[float]) -> int:
        """OK or IMPLAUSIBLE for the sample with unwrapped index `index` (an implausible one is not history)."""
        for j in range(self.n):
            if self._implausible(j, index, q[j]):
                self._recent[self.implausible % len(self._recent)] = index
                self.implausible += 1
                return IMPLAUSIBLE
        self._qb, self._ib = self._qa, self._ia
        self._qa, self._ia = list(q), index
        return OK

    def _implausible(self, j: int, index: int, q: float) -> bool:
        n = index - self._ia
        if n <= 0:
            return False
        T, qa = self.dt, self._qa[j]
        step = abs(q - qa)
        tol = n * T * self.vmax[j] + self._tol_speed0[j]
        if step > tol:
            self.why = (f"joint {j + 1} moved {step * 1e3:.2f} mrad in {n} period(s): over max_speed "
                        f"{self.vmax[j]:g} rad/s (allowed {tol * 1e3:.2f} mrad)")
            return True
        if n == 1 and self._ia - self._ib == 1:
            v = min(abs(self.eso.x2[j]), self.vmax[j])
            tol = self._tol_acc0[j] + 2.0 * self.p.sample_jitter_s * (v + self.amax[j] * T)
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
        return recent[(self.implausible - 1) % len(recent)] - min(recent) < self.p.window

    # --- 2. model residual ------------------------------------------------------------------
    def step(self, q: Sequence[float], tau: Sequence[float]) -> int:
        """Advance the residual observer with a plausible sample and the torque sent now (it acts over the
        coming period); RESIDUAL once a joint's limit was exceeded `residual_hold` times in a row."""
        self._advance(q, tau)
        self._tau = list(tau)
        return self._judge(q)

    def coast(self) -> None:
        """A tick without a usable sample (the drive holds the last torque): the model alone."""
        self._advance(list(self.eso.x1), self._tau)
        self._k += 1

    def _advance(self, y: Sequence[float], tau: Sequence[float]) -> None:
        eso = self.eso
        f = self.dyn.accel(eso.x1, eso.x2, tau)
        for j in range(self.n):
            eso.update(j, y[j], f[j])

    def _judge(self, q: Sequence[float]) -> int:
        self._k += 1
        m = self.dyn.mass_matrix(q)
        d = self.eso.d
        r = [sum(m[j][k] * d[k] for k in range(self.n)) for j in range(self.n)]
        self.residual = r
        if self._k < self._armed_at:
            return OK
        over = -1
        for j, x in enumerate(r):
            a = abs(x)
            if a > self.residual_max[j]:
                self.residual_max[j] = a
            if (a > self.lim[j] or not math.isfinite(x)) and over < 0:
                over = j
        if over < 0:
            self.over_in_row = 0
            return OK
        self.over_in_row += 1
        if self.over_in_row >= self.p.residual_hold:
            self.why = (f"joint {over + 1} model residual {r[over]:.2f} N m over its limit {self.lim[over]:g} N m "
                        f"for {self.over_in_row} samples: measured motion does not follow the torque sent")
            return RESIDUAL
        return OK


def monitor_for(c: ControllerParams, joints: Sequence[JointParams], dyn: ArmDynamicsN,
                rad_per_count: float) -> EncoderMonitorN | None:
    """The scenario's monitor (None when `plausibility.enabled` is false): the one construction the firmware's
    arm node and the sim share."""
    p = c.plausibility
    if not p.enabled:
        return None
    return EncoderMonitorN(p, dyn, c.rate_hz, rad_per_count, [j.torque_limit for j in joints],
                           [j.max_speed for j in joints], [j.max_accel for j in joints],
                           [j.residual_limit for j in joints])


def report(mon: EncoderMonitorN, first_fault: tuple[float, str] | None) -> dict:
    """What the monitor saw (metrics.json "plausibility", the two-link sim's keys)."""
    return {"residual_max": list(mon.residual_max), "residual_limit": list(mon.lim),
            "implausible_samples": mon.implausible, "max_accel": list(mon.amax),
            "would_fault_at_s": None if first_fault is None else first_fault[0],
            "would_fault_reason": None if first_fault is None else first_fault[1]}
