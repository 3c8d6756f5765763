"""Fixed-step RK4 integration of the arm with piecewise-constant torque and exact event times.

The integrator steps on a fixed grid t_n = n*h (n integer, so no drift from summing h).
A torque change or a sensor sample that falls between grid points splits that step, so
zero-order hold and transport delays are exact instead of being rounded to the grid.
"""

from __future__ import annotations

import math

from firmware_py.core.dynamics import ArmDynamics
from hil_contracts.scenario import Sinusoid


class Disturbance:
    """xi(t) = sum of sinusoids per joint (paper eq. 43: [0.5 sin 30t, 0.8 sin 15t]).

    The common one-term-per-joint case is its own branch (the RK4 hot path calls it four times a
    step); it computes a * sin(w t + p) exactly as the general sum does for one term."""

    __slots__ = ("terms1", "terms2", "single", "a1", "w1", "p1", "a2", "w2", "p2")

    def __init__(self, joint1: tuple[Sinusoid, ...], joint2: tuple[Sinusoid, ...]) -> None:
        self.terms1: tuple[tuple[float, float, float], ...] = tuple((s.amp, s.omega, s.phase) for s in joint1)
        self.terms2: tuple[tuple[float, float, float], ...] = tuple((s.amp, s.omega, s.phase) for s in joint2)
        self.single: bool = len(self.terms1) == 1 and len(self.terms2) == 1
        (self.a1, self.w1, self.p1), (self.a2, self.w2, self.p2) = (
            (self.terms1[0], self.terms2[0]) if self.single else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))

    def __call__(self, t: float) -> tuple[float, float]:
        return self.at(t)

    def at(self, t: float) -> tuple[float, float]:
        if self.single:
            return self.a1 * math.sin(self.w1 * t + self.p1), self.a2 * math.sin(self.w2 * t + self.p2)
        return (sum([a * math.sin(w * t + p) for a, w, p in self.terms1]),
                sum([a * math.sin(w * t + p) for a, w, p in self.terms2]))


class ArmPlant:
    """True plant state and its integration; torque saturation is the drive's, applied here."""

    __slots__ = ("dyn", "xi", "h", "n", "t", "a", "b", "da", "db", "tau1", "tau2",
                 "limit1", "limit2", "_qt", "_q1", "_q2", "_qh", "_xi_t", "_xi1", "_xi2")

    def __init__(self, dyn: ArmDynamics, xi: Disturbance, rate_hz: float,
                 q0: tuple[float, float], dq0: tuple[float, float],
                 torque_limit: tuple[float, float]) -> None:
        self.dyn = dyn
        self.xi = xi
        self.h = 1.0 / rate_hz
        self.n = 0  # index of the last grid point reached or passed
        self.t = 0.0
        self.a, self.b = float(q0[0]), float(q0[1])
        self.da, self.db = float(dq0[0]), float(dq0[1])
        self.tau1 = self.tau2 = 0.0
        self.limit1, self.limit2 = float(torque_limit[0]), float(torque_limit[1])
        # the torques on their way, a FIFO of parallel lists read from index _qh: compiled, a deque is a generic
        # object (its truth test, [0] and popleft are interpreter calls, ~10 a tick) and its tuples boxed
        self._qt: list[float] = []
        self._q1: list[float] = []
        self._q2: list[float] = []
        self._qh = 0
        # the disturbance at the end of the last step, kept for the next one's start: xi is a function of t
        # alone, so where the next step starts at that very double it is the same value (a third of the
        # sinusoids of a step, evaluated once instead of twice)
        self._xi_t, self._xi1, self._xi2 = math.nan, 0.0, 0.0

    @property
    def state(self) -> tuple[float, float, float, float]:
        return self.a, self.b, self.da, self.db

    def schedule_torque(self, t_apply: float, tau1: float, tau2: float) -> None:
        """Torque reaching the drive at t_apply (non-decreasing times); saturated by the drive."""
        lim1, lim2 = self.limit1, self.limit2
        tau1 = lim1 if tau1 > lim1 else (-lim1 if tau1 < -lim1 else tau1)
        tau2 = lim2 if tau2 > lim2 else (-lim2 if tau2 < -lim2 else tau2)
        if t_apply <= self.t:
            self.tau1, self.tau2 = tau1, tau2
        else:
            self._qt.append(t_apply)
            self._q1.append(tau1)
            self._q2.append(tau2)

    def torque_off(self) -> None:
        """Zero torque from now on: every torque still on its way is dropped (e-stop, watchdog trip)."""
        self._qt.clear()
        self._q1.clear()
        self._q2.clear()
        self._qh = 0
        self.tau1 = self.tau2 = 0.0

    def _rk4(self, t: float, dt: float) -> None:
        # direct calls, not bound methods cached in locals: compiled, they are native calls on unboxed floats
        dyn, dist = self.dyn, self.xi
        a, b, da, db = self.a, self.b, self.da, self.db
        u1, u2 = self.tau1, self.tau2
        hh = 0.5 * dt
        if t == self._xi_t:
            x1, x2 = self._xi1, self._xi2
        else:
            x1, x2 = dist.at(t)
        k1a, k1b = dyn.accel(a, b, da, db, u1 - x1, u2 - x2)
        x1, x2 = dist.at(t + hh)
        r1, r2 = u1 - x1, u2 - x2
        da2, db2 = da + hh * k1a, db + hh * k1b
        k2a, k2b = dyn.accel(a + hh * da, b + hh * db, da2, db2, r1, r2)
        da3, db3 = da + hh * k2a, db + hh * k2b
        k3a, k3b = dyn.accel(a + hh * da2, b + hh * db2, da3, db3, r1, r2)
        t_end = t + dt
        x1, x2 = dist.at(t_end)
        self._xi_t, self._xi1, self._xi2 = t_end, x1, x2
        da4, db4 = da + dt * k3a, db + dt * k3b
        k4a, k4b = dyn.accel(a + dt * da3, b + dt * db3, da4, db4, u1 - x1, u2 - x2)
        s = dt / 6.0
        self.a = a + s * (da + 2.0 * da2 + 2.0 * da3 + da4)
        self.b = b + s * (db + 2.0 * db2 + 2.0 * db3 + db4)
        self.da = da + s * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        self.db = db + s * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)

    def advance_to(self, t_end: float) -> None:
        """Integrate to t_end on the fixed grid, splitting steps at queued torque changes."""
        h = self.h
        qt, qh = self._qt, self._qh
        eps = 1e-9 * h
        t, n = self.t, self.n
        while t_end - t > eps:
            t_grid = (n + 1) * h
            if t_grid - t < 1e-12 * h:  # already on this grid point (after a split)
                n += 1
                continue
            t_next = t_grid if t_grid < t_end else t_end
            if qh < len(qt) and qt[qh] < t_next:
                t_next = qt[qh]
            if t_next > t:
                self._rk4(t, t_next - t)
                t = t_next
            if t_next == t_grid:
                n += 1
            while qh < len(qt) and qt[qh] <= t:
                self.tau1, self.tau2 = self._q1[qh], self._q2[qh]
                qh += 1
        if qh and (qh == len(qt) or qh >= 64):  # drop what was applied: the lists hold only the torques in flight
            del qt[:qh]
            del self._q1[:qh]
            del self._q2[:qh]
            qh = 0
        self._qh = qh
        self.t, self.n = t, n
