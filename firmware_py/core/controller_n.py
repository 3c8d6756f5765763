"""The control core for N joints: one observer and one BSM (or SMC) law per joint, coupled only through the
nominal model's input map (firmware_py.core.arm).

Why a separate path beside firmware_py.core.controller: that one is the compiled two-link product loop, unrolled
for two joints. This one loops over joints with the same operations in the same order, so on the built-in
two-link model (firmware_py.core.arm.TwoLinkN) it reproduces the two-link controller's torques bit for bit
(tests/test_arm.py), and on any other arm it is the paper's decentralized law per joint:
    D1 = q - q*, D2 = x2_hat - q*', s = rho D1 + D2, zeta = s / Ks, k = A7's barrier gain,
    v_j = -h - rho D2 + q*'' + u2_j,   tau = map(v)  (torque, printed M v, computed torque M v + C q' + G,
                                                     decentralized v_j / [M^-1]_jj)
with the digital law's options (implicit switching per joint, gain floor and cap, disturbance feed-forward,
constant-acceleration delay compensation, observer input delay, actuator scaling, saturated surface).
Not here: the Kalman observer and its in-flight timeline (two-joint only); the scenario loader refuses it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from firmware_py.core.arm import ArmDynamicsN
from firmware_py.core.fields import NONNEG, POSITIVE, Maybe, Real, Text, param
from firmware_py.core.observer import make_observer
from firmware_py.core.params import ControllerParams, HMode, InputMap, Law, ObserverInput, Switching


@dataclass(frozen=True, slots=True)
class JointParams:
    """One joint's constraints, gains, limits and reference (the two-link scenario's per-joint pairs)."""

    name: str = param(check=Text(200), doc="the joint's name in the model (URDF joint)")
    kb1: float = param(check=POSITIVE, doc="bound on the position error D1", unit="rad")
    kb2: float = param(check=POSITIVE, doc="bound on the velocity error D2", unit="rad/s")
    torque_limit: float = param(check=POSITIVE, doc="the commanded torque's limit", unit="N m")
    rho: float = param(1.5, POSITIVE, "slope of s = rho D1 + D2", "1/s")
    epsilon: float = param(10.0, POSITIVE, "barrier gain scale")
    smc_gain: float = param(5.0, POSITIVE, "gain of the comparison SMC law")
    ref_amp: float = param(0.0, Real(ge=-100.0, le=100.0), "reference q* = offset + amp sin(omega t + phase)",
                           "rad")
    ref_omega: float = param(1.0, Real(ge=-1e4, le=1e4), "its angular frequency", "rad/s")
    ref_phase: float = param(0.0, Real(ge=-1e3, le=1e3), "its phase", "rad")
    ref_offset: float = param(0.0, Real(ge=-100.0, le=100.0), "its offset", "rad")
    gain_floor: float = param(0.0, NONNEG, "the switching gain k is at least this (digital law)")
    horizon_factor: float = param(1.0, POSITIVE, "this joint's implicit horizon is implicit_horizon x this")
    max_speed: float = param(10.0, POSITIVE, "the joint's physical speed limit (encoder plausibility)", "rad/s")
    max_accel: float | None = param(None, Maybe(POSITIVE, ("auto",)),
                                    "null or auto: 2x what the torque limits reach (encoder plausibility)", "rad/s^2")
    residual_limit: float | None = param(None, Maybe(POSITIVE, ("auto",)),
                                         "torque the nominal model may leave unexplained; null or auto: a quarter "
                                         "of torque_limit (encoder plausibility)", "N m")

    @property
    def ks(self) -> float:
        return self.rho * self.kb1 + self.kb2


_INPUT_MAPS = (InputMap.TORQUE, InputMap.PRINTED, InputMap.COMPUTED_TORQUE, InputMap.DECENTRALIZED)
_H_MODES = (HMode.OFF, HMode.PRINTED, HMode.SIGN)
_OBSERVER_INPUTS = (ObserverInput.NONE, ObserverInput.INPUT, ObserverInput.MODEL)


def _dot(row: Sequence[float], v: Sequence[float]) -> float:
    """row . v summed left to right from the first product (the two-link code's m11 v1 + m12 v2)."""
    acc = row[0] * v[0]
    for i in range(1, len(v)):
        acc += row[i] * v[i]
    return acc


class RecordN:
    """Everything one tick computed, per joint (overwritten in place each tick)."""

    __slots__ = ("t", "q", "q_ref", "dq_ref", "q_hat", "dq_hat", "s", "zeta", "k", "tau_cmd", "tau", "d_hat",
                 "barrier_hit", "fault", "lam1", "lam2")

    def __init__(self, n: int) -> None:
        self.t = 0.0
        self.fault = False
        for name in ("q", "q_ref", "dq_ref", "q_hat", "dq_hat", "s", "zeta", "k", "tau_cmd", "tau", "d_hat",
                     "lam1", "lam2"):
            setattr(self, name, [0.0] * n)
        self.barrier_hit = [False] * n


class ControllerN:
    """Observer + BSM/SMC law for an arm of n joints."""

    def __init__(self, p: ControllerParams, joints: Sequence[JointParams], dyn: ArmDynamicsN) -> None:
        if len(joints) != dyn.n:
            raise ValueError(f"{len(joints)} joints configured for a model of {dyn.n}")
        kind = p.observer.kind
        if kind == "kalman":
            raise ValueError("observer.kind: kalman is two-link only (its in-flight timeline); use eso")
        n = self.n = dyn.n
        self.p, self.joints, self.dyn = p, tuple(joints), dyn
        self.dt = 1.0 / p.rate_hz
        self.obs = make_observer(p.observer, self.dt, n)
        self.rec = RecordN(n)
        self.barrier_hits = [0] * n
        self._ks = [jp.ks for jp in joints]
        self._rho = [float(jp.rho) for jp in joints]
        self._eps = [float(jp.epsilon) for jp in joints]
        self._smc = [float(jp.smc_gain) for jp in joints]
        self._tlim = [float(jp.torque_limit) for jp in joints]
        self._floor = [float(jp.gain_floor) for jp in joints]
        self._ref = [(jp.ref_amp, jp.ref_omega, jp.ref_phase, jp.ref_offset) for jp in joints]
        self._qmax, self._zeta_max = float(p.measurement_abs_max), float(p.zeta_max)
        self._h0, self._h1, self._xi0, self._xi1 = float(p.h0), float(p.h1), float(p.xi0), float(p.xi1)
        self._bsm = Law(p.law) is Law.BSM
        self._map_kind = _INPUT_MAPS.index(InputMap(p.input_map))
        self._accel_map = InputMap(p.input_map) in (InputMap.PRINTED, InputMap.COMPUTED_TORQUE)
        self._h_kind = _H_MODES.index(HMode(p.h_mode))
        self._in_kind = _OBSERVER_INPUTS.index(ObserverInput(p.observer.input_term))
        self._lsb = p.torque_lsb
        dg = p.digital
        self._implicit = Switching(dg.switching) is Switching.IMPLICIT
        self._inv_nt = [1.0 / (dg.implicit_horizon * jp.horizon_factor * self.dt) for jp in joints]
        self._ff, self._delay, self._cap, self._scale = dg.disturbance_ff, dg.delay_compensation_s, dg.gain_cap, \
            dg.actuator_scaling
        ticks = dg.observer_input_delay_s / self.dt
        self._in_delay = (int(ticks), ticks - int(ticks)) if ticks > 0.0 else None
        self._hist: deque[list[float]] = deque(maxlen=int(ticks) + 2)
        self._u2 = [0.0] * n
        self._f = [0.0] * n
        c = dg.surface_saturation
        self._sat = [(dg.surface_linear * c * jp.kb2 / jp.rho, c * jp.kb2 / jp.rho) for jp in joints] \
            if c > 0.0 else None

    def reference(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """(q*, q*', q*'') at t, per joint (firmware_py.core.reference's operations)."""
        q, dq, ddq = [], [], []
        for a, w, ph, o in self._ref:
            x = w * t + ph
            s, c = math.sin(x), math.cos(x)
            q.append(o + a * s)
            dq.append(a * w * c)
            ddq.append(-a * w * w * s)
        return q, dq, ddq

    def reset(self, t0: float, q: Sequence[float]) -> None:
        _, dq_ref, _ = self.reference(t0)
        x2 = self.p.observer.x2_init
        self.obs.reset(tuple(q), tuple(dq_ref) if x2 is None else tuple(x2))
        self.barrier_hits = [0] * self.n
        self._f = [0.0] * self.n
        self._hist.clear()

    def update(self, t: float, q: Sequence[float]) -> list[float]:
        """One tick: measured joint positions at tick time t -> torques to send [N m]."""
        rec, obs, n = self.rec, self.obs, self.n
        qmax = self._qmax
        for x in q:
            if not -qmax <= x <= qmax:  # also catches NaN and inf
                return self._reject(t)
        xh = list(obs.x2)
        dly = self._delay
        if dly > 0.0:
            acc = [self._f[j] + obs.d[j] for j in range(n)]
            qp = [q[j] + dly * xh[j] + 0.5 * dly * dly * acc[j] for j in range(n)]
            vp = [xh[j] + dly * acc[j] for j in range(n)]
            r_q, r_dq, r_ddq = self.reference(t + dly)
        else:
            qp, vp = list(q), xh
            r_q, r_dq, r_ddq = self.reference(t)
        xnorm2 = q[0] * q[0]
        for j in range(1, n):
            xnorm2 += q[j] * q[j]
        for j in range(n):
            xnorm2 += xh[j] * xh[j]
        h = self._h0 + self._h1 * xnorm2
        xi = self._xi0 + self._xi1 * xnorm2
        v = [self._joint(j, qp[j] - r_q[j], vp[j] - r_dq[j], r_ddq[j], h, xi) for j in range(n)]
        accel_map = self._accel_map
        if self._ff and accel_map:
            v = [v[j] - obs.d[j] for j in range(n)]
        tau = self._input_map(q, xh, v)
        if self._scale:
            tau = self._fit_actuators(q, tau, accel_map)
        if self._ff and not accel_map:
            m = self.dyn.mass_matrix(q)
            tau = [tau[j] - _dot(m[j], obs.d) for j in range(n)]
        rec.tau_cmd[:] = tau
        fault = not all(math.isfinite(x) for x in tau)
        tau = [0.0] * n if fault else [self._limit(tau[j], j) for j in range(n)]
        rec.t, rec.fault = t, fault
        rec.q[:], rec.q_ref[:], rec.dq_ref[:] = q, r_q, r_dq
        rec.q_hat[:], rec.dq_hat[:], rec.d_hat[:] = obs.x1, xh, obs.d
        rec.tau[:] = tau
        self._observe(q, tau)
        rec.lam1[:], rec.lam2[:] = obs.lam1, obs.lam2
        return tau

    def coast(self) -> None:
        """A tick without a measurement: the observer runs on its model with the torque still acting."""
        self._observe(list(self.obs.x1), list(self.rec.tau))

    def _reject(self, t: float) -> list[float]:
        rec = self.rec
        rec.t, rec.fault = t, True
        rec.tau[:] = [0.0] * self.n
        return [0.0] * self.n

    def _joint(self, j: int, d1: float, d2: float, ddq_ref: float, h: float, xi: float) -> float:
        """u1 + u2 of joint j (eqs. 29-33), the operations of Controller._joint."""
        rec = self.rec
        ks = self._ks[j]
        slope = 1.0
        if self._sat is not None:
            a, c = self._sat[j]
            x = abs(d1)
            if x > a:
                th = math.tanh((x - a) / (c - a))
                slope = 1.0 - th * th
                d1 = math.copysign(a + (c - a) * th, d1)
        rho = self._rho[j]
        s = rho * d1 + d2
        zeta = s / ks
        sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        hit = False
        if self._bsm:
            az = abs(zeta)
            if not az < self._zeta_max:
                hit = True
                az = self._zeta_max
                self.barrier_hits[j] += 1
            k = self._eps[j] / (2.0 * (1.0 - az)) * (xi + ks * math.sqrt(0.5 * az))
        else:
            k = self._smc[j]
        if k < self._floor[j]:
            k = self._floor[j]
        if self._cap and k > self._cap:
            k = self._cap
        hk = self._h_kind
        hterm = 0.0 if hk == 0 else (h if hk == 1 else h * sgn)
        rec.s[j], rec.zeta[j], rec.k[j], rec.barrier_hit[j] = s, zeta, k, hit
        if self._implicit:
            u2 = -s * self._inv_nt[j]
            u2 = k if u2 > k else (-k if u2 < -k else u2)
        else:
            u2 = -k * sgn
        self._u2[j] = u2
        return -hterm - rho * slope * d2 + ddq_ref + u2

    def _input_map(self, q: Sequence[float], dq: Sequence[float], v: list[float]) -> list[float]:
        k, n = self._map_kind, self.n
        if k == 0:
            return v
        if k == 1:
            m = self.dyn.mass_matrix(q)
            return [_dot(m[j], v) for j in range(n)]
        if k == 2:
            m = self.dyn.mass_matrix(q)
            b = self.dyn.bias(q, dq)
            return [_dot(m[j], v) + b[j] for j in range(n)]
        g = self.dyn.inverse_mass(q)
        return [v[j] / g[j][j] for j in range(n)]

    def _fit_actuators(self, q: Sequence[float], tau: list[float], accel_map: bool) -> list[float]:
        """Scale the switching part u2 of every joint by one factor so the torque fits the limits."""
        n = self.n
        if accel_map:
            m = self.dyn.mass_matrix(q)
            du = [_dot(m[j], self._u2) for j in range(n)]
        else:
            du = list(self._u2)
        alpha = 1.0
        for j in range(n):
            lim = self._tlim[j]
            if abs(tau[j]) > lim and du[j] != 0.0:
                base = tau[j] - du[j]
                bound = lim if du[j] > 0.0 else -lim
                alpha = min(alpha, max(0.0, (bound - base) / du[j]))
        if alpha < 1.0:
            tau = [tau[j] - (1.0 - alpha) * du[j] for j in range(n)]
        return tau

    def _limit(self, tau: float, j: int) -> float:
        lim = self._tlim[j]
        tau = lim if tau > lim else (-lim if tau < -lim else tau)
        if self._lsb:
            tau = round(tau / self._lsb) * self._lsb
        return tau

    def _observe(self, q: Sequence[float], tau: list[float]) -> None:
        n = self.n
        if self._in_delay:
            hist = self._hist
            hist.appendleft(tau)
            k, phi = self._in_delay
            a = hist[k] if k < len(hist) else hist[-1]
            b = hist[k + 1] if k + 1 < len(hist) else hist[-1]
            tau = [(1.0 - phi) * a[j] + phi * b[j] for j in range(n)]
        kind = self._in_kind
        if kind == 0:
            f = [0.0] * n
        elif kind == 1:
            g = self.dyn.inverse_mass(q)
            f = [_dot(g[j], tau) for j in range(n)]
        else:
            f = self.dyn.accel(q, self.obs.x2, tau)
        self._f = f
        for j in range(n):
            self.obs.update(j, q[j], f[j])
