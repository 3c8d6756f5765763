"""The loop's timeline: which torque acts on the arm when, and the nominal model run over it.

Why: the sample for tick k is taken at k T - Du (Du = delay_up + mean sample age) and the torque
decided at tick k acts on [k T + Dd, (k+1) T + Dd) (Dd = delay_down). Between the sample and the
instant the new torque starts acting, the torques already sent ("in flight") drive the arm; a
prediction with the last acceleration held constant gets those wrong exactly when the law is
switching hard, which is why round 1's `delay_compensation_s` showed no gain. Here both the
observer's time update (sample k -> sample k+1) and the law's prediction (sample k -> k T + Dd)
integrate the nominal model piecewise, one piece per torque that acts, from a small ring of the
torques sent.

Per piece of length h with torque tau (times relative to the current tick k T):
    a  = M^-1(q) (tau - C(q, q') q' - P(q)) + d        (nominal model + lumped disturbance)
    q += h q' + h^2/2 a + h^3/6 d' + h^4/24 d'';  q' += h a + h^2/2 d' + h^3/6 d''
    d += h d' + h^2/2 d'';  d' += h d''      (d'' only with eso_order 3)
which is the exact transition of the Kalman observer's integrator chain for a constant model
term, so the gain of firmware_py.core.observer.kalman_gain matches what is propagated.
Plain floats; the ring is bounded; nothing allocates beyond a few tuples per tick. The state is a
`TimelineState` of ten typed float fields rather than a list: compiled, a list stores every float as a
boxed object (an allocation per store, an unboxing per load, ~18 of each per piece), the fields are C
doubles (the same values: only where they are kept changes).
"""

from __future__ import annotations

import math

from firmware_py.core.dynamics import ArmDynamics


class TimelineState:
    """The propagated state (q1, q2, v1, v2, d1, d2, d'1, d'2, d''1, d''2) as typed fields."""

    __slots__ = ("q1", "q2", "v1", "v2", "d1", "d2", "e1", "e2", "g1", "g2")

    def __init__(self) -> None:
        self.q1 = self.q2 = self.v1 = self.v2 = self.d1 = self.d2 = 0.0
        self.e1 = self.e2 = self.g1 = self.g2 = 0.0


class Timeline:
    """Ring of the torques sent and the piecewise propagation of an 8-float state over it.

    State layout: (q1, q2, v1, v2, d1, d2, d'1, d'2, d''1, d''2)."""

    __slots__ = ("dt", "du", "dd", "dyn", "_r1", "_r2", "_head", "_n")

    def __init__(self, dyn: ArmDynamics, dt: float, sample_delay: float, actuator_delay: float) -> None:
        self.dyn = dyn
        self.dt = dt
        self.du = sample_delay
        self.dd = actuator_delay
        n = int(math.ceil((sample_delay + actuator_delay) / dt)) + 3
        # the ring as two float lists and a head index (ring[k] = (_r1, _r2)[(_head + k) % n], ring[0] the newest):
        # compiled, a deque is a generic object whose appendleft and [k] are interpreter calls on boxed tuples
        self._n = n
        self._r1: list[float] = [0.0] * n
        self._r2: list[float] = [0.0] * n
        self._head = 0

    def reset(self) -> None:
        """Nothing was sent before the first tick: zero torque acts."""
        for k in range(self._n):
            self._r1[k] = self._r2[k] = 0.0

    def push(self, tau1: float, tau2: float) -> None:
        """The torque sent at the current tick (ring[0] is then the current tick's torque)."""
        h = self._head - 1 if self._head > 0 else self._n - 1
        self._r1[h], self._r2[h] = tau1, tau2
        self._head = h

    def propagate(self, x: TimelineState, t0: float, t1: float, newest: int) -> None:
        """Advance state x in place from t0 to t1 (relative to the current tick's time).

        `newest` is the tick offset of ring[0]: 0 after the current tick's push, -1 before it (then the
        current tick's own torque is not known and t1 must not pass Dd)."""
        dt, dd, r1, r2, head, n = self.dt, self.dd, self._r1, self._r2, self._head, self._n
        last = n - 1
        dyn = self.dyn  # dyn.accel called directly: a native call when compiled
        t = t0
        while t1 - t > 1e-12:
            i = math.ceil((dd - t) / dt - 1e-9)  # acting torque was decided i ticks ago
            t_end = min(t1, dd - (i - 1) * dt)
            h = t_end - t
            idx = i + newest
            k = (head + (idx if idx <= last else last)) % n if idx >= 0 else head
            tau1, tau2 = r1[k], r2[k]
            q1, q2, v1, v2, d1, d2 = x.q1, x.q2, x.v1, x.v2, x.d1, x.d2
            e1, e2, g1, g2 = x.e1, x.e2, x.g1, x.g2
            f1, f2 = dyn.accel(q1, q2, v1, v2, tau1, tau2)
            a1, a2 = f1 + d1, f2 + d2
            h2 = 0.5 * h * h
            h3 = h2 * h / 3.0
            h4 = 0.25 * h3 * h
            x.q1 = q1 + h * v1 + h2 * a1 + h3 * e1 + h4 * g1
            x.q2 = q2 + h * v2 + h2 * a2 + h3 * e2 + h4 * g2
            x.v1 = v1 + h * a1 + h2 * e1 + h3 * g1
            x.v2 = v2 + h * a2 + h2 * e2 + h3 * g2
            x.d1 = d1 + h * e1 + h2 * g1
            x.d2 = d2 + h * e2 + h2 * g2
            x.e1 = e1 + h * g1
            x.e2 = e2 + h * g2
            t = t_end
