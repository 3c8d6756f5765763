"""The true arm for N joints: the same fixed-grid RK4 with exact event times, and the same encoder, delay and
jitter models, as the two-link plant (plant_emulator.plant, .emulator, .sensors), on any arm behind the core's
N-joint interface (firmware_py.core.arm): the built-in two-link model, or a URDF arm whose forward dynamics is
Pinocchio's ABA (hil_contracts.urdf_model).

Why a second plant and not the two-link one generalised: that one is compiled and unrolled for two joints (the
product loop's hot path, bit-identical goldens). This one works on numpy vectors, whose float64 element-wise
operations are the IEEE operations of the two-link code in the same order, so on the built-in two-link model
it gives the two-link plant's states bit for bit (tests/test_arm.py).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from firmware_py.core.arm import ArmDynamicsN
from hil_contracts.scenario import SensorConfig, Sinusoid
from plant_emulator.sensors import Encoder, SampleSchedule


class DisturbanceN:
    """xi(t) per joint, a sum of sinusoids each (one term: a sin(w t + p), as plant_emulator.plant.Disturbance)."""

    def __init__(self, joints: Sequence[Sequence[Sinusoid]]) -> None:
        self.terms = [tuple((s.amp, s.omega, s.phase) for s in joint) for joint in joints]
        self.none = all(not t for t in self.terms)
        self.single = [t[0] for t in self.terms] if all(len(t) == 1 for t in self.terms) else None
        self._zero = np.zeros(len(self.terms))
        self._t, self._last = math.nan, self._zero

    def at(self, t: float) -> np.ndarray:
        if self.none:
            return self._zero
        if t == self._t:  # an RK4 step's end is the next step's start: computed once
            return self._last
        self._t, self._last = t, self._at(t)
        return self._last

    def _at(self, t: float) -> np.ndarray:
        sin = math.sin  # math.sin, not np.sin: the two-link plant's libm call, bit for bit
        if self.single is not None:
            return np.array([a * sin(w * t + p) for a, w, p in self.single])
        return np.array([sum([a * sin(w * t + p) for a, w, p in terms]) for terms in self.terms])


def _accel_fn(dyn: ArmDynamicsN) -> Any:
    """The arm's q'' as numpy in, numpy out (a URDF arm's `accel_array` skips the list round trip)."""
    fast = getattr(dyn, "accel_array", None)
    if fast is not None:
        return fast
    return lambda q, dq, r: np.array(dyn.accel(q, dq, r))


class PlantN:
    """True state of an n-joint arm and its integration; torque saturation is the drive's."""

    def __init__(self, dyn: ArmDynamicsN, xi: DisturbanceN, rate_hz: float, q0: Sequence[float],
                 dq0: Sequence[float], torque_limit: Sequence[float]) -> None:
        self.dyn, self.xi, self.n_joints = dyn, xi, dyn.n
        self._accel = _accel_fn(dyn)
        self.h = 1.0 / rate_hz
        self.n = 0
        self.t = 0.0
        self.x = np.concatenate((np.array(q0, dtype=float), np.array(dq0, dtype=float)))  # (q, q')
        self.tau = np.zeros(dyn.n)
        self.limit = np.array(torque_limit, dtype=float)
        self._queue: deque[tuple[float, np.ndarray]] = deque()

    def schedule_torque(self, t_apply: float, tau: Sequence[float]) -> None:
        """Torque reaching the drives at t_apply (non-decreasing times), saturated by each drive."""
        lim = self.limit
        sat = np.array([lim[j] if x > lim[j] else (-lim[j] if x < -lim[j] else x) for j, x in enumerate(tau)])
        if t_apply <= self.t:
            self.tau = sat
        else:
            self._queue.append((t_apply, sat))

    def snapshot(self) -> tuple:
        """The state to come back to (restore): the realtime emulator integrates a period ahead of a frame that may
        still come (plant_emulator.realtime_n). The arrays are replaced, never changed in place, so no copies."""
        return self.x, self.t, self.n, self.tau, tuple(self._queue)

    def restore(self, snap: tuple) -> None:
        """Back to `snap`, with the torques scheduled since kept."""
        before = snap[4]
        since = [e for e in self._queue if all(e is not b for b in before)]
        self.x, self.t, self.n, self.tau = snap[:4]
        self._queue = deque((*before, *since))

    def torque_off(self) -> None:
        self._queue.clear()
        self.tau = np.zeros(self.n_joints)

    def _rk4(self, t: float, dt: float) -> None:
        """plant_emulator.plant.ArmPlant._rk4's operations on the stacked state x = (q, q'): the stage k_i is
        (its velocity, its acceleration), so x + h k_i gives the two-link code's stage positions and velocities
        and x + s (k1 + 2 k2 + 2 k3 + k4) its final sums, each in the same order (fewer numpy calls)."""
        acc, dist, n, cat = self._accel, self.xi, self.n_joints, np.concatenate
        x, u = self.x, self.tau
        hh = 0.5 * dt
        k1 = cat((x[n:], acc(x[:n], x[n:], u - dist.at(t))))
        r = u - dist.at(t + hh)
        x2 = x + hh * k1
        k2 = cat((x2[n:], acc(x2[:n], x2[n:], r)))
        x3 = x + hh * k2
        k3 = cat((x3[n:], acc(x3[:n], x3[n:], r)))
        x4 = x + dt * k3
        k4 = cat((x4[n:], acc(x4[:n], x4[n:], u - dist.at(t + dt))))
        self.x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    @property
    def q(self) -> np.ndarray:
        return self.x[: self.n_joints]

    @property
    def dq(self) -> np.ndarray:
        return self.x[self.n_joints:]

    def advance_to(self, t_end: float) -> None:
        """Integrate to t_end on the fixed grid, splitting steps at queued torque changes (ArmPlant's rule)."""
        h, queue = self.h, self._queue
        eps = 1e-9 * h
        t, n = self.t, self.n
        while t_end - t > eps:
            t_grid = (n + 1) * h
            if t_grid - t < 1e-12 * h:
                n += 1
                continue
            t_next = t_grid if t_grid < t_end else t_end
            if queue and queue[0][0] < t_next:
                t_next = queue[0][0]
            if t_next > t:
                self._rk4(t, t_next - t)
                t = t_next
            if t_next == t_grid:
                n += 1
            while queue and queue[0][0] <= t:
                self.tau = queue.popleft()[1]
        self.t, self.n = t, n


class EmulatedDriveN:
    """Plant + encoders + transport of n joints, driven one control tick at a time (as EmulatedDrive)."""

    def __init__(self, dyn: ArmDynamicsN, disturbance: Sequence[Sequence[Sinusoid]], plant_hz: float,
                 q0: Sequence[float], dq0: Sequence[float], drive_limit: Sequence[float], sensors: SensorConfig,
                 period: float, seed: int) -> None:
        self.plant = PlantN(dyn, DisturbanceN(disturbance), plant_hz, q0, dq0, drive_limit)
        self.encoder = Encoder(sensors.encoder_cpr)
        self.schedule = SampleSchedule(period, sensors.delay_up_s, sensors.jitter_s, seed)
        self.period = period
        self.delay_down = sensors.delay_down_s
        self._samples: deque[tuple[int, list[int], float]] = deque()
        self._next_m = 0
        self._next_t = self.schedule.sample_time(0)
        self._q0_counts = [self.encoder.to_counts(float(x)) for x in q0]

    def encoder_for_tick(self, k: int) -> tuple[list[int], float]:
        t_k = k * self.period
        plant, enc, samples = self.plant, self.encoder, self._samples
        while self._next_t <= t_k:
            t_s = self._next_t
            if t_s <= 0.0:
                counts = self._q0_counts
            else:
                plant.advance_to(t_s)
                counts = [enc.to_counts(float(x)) for x in plant.q]
            samples.append((self._next_m, counts, t_s))
            self._next_m += 1
            self._next_t = self.schedule.sample_time(self._next_m)
        plant.advance_to(t_k)
        while samples[0][0] < k:
            samples.popleft()
        _, counts, t_s = samples.popleft()
        return counts, t_s

    def command(self, k: int, tau: Sequence[float]) -> None:
        self.plant.schedule_torque(k * self.period + self.delay_down, tau)
