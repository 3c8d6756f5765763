"""The control core: one pure call per tick, measured positions in, torque out.

No I/O, no clocks, no globals: the caller passes the tick time (tick index times the
period, never the wall clock), so the same object runs in the real-time firmware loop,
in the lockstep simulator and in tests.

Barrier sliding mode (eqs. 29-33) per joint j, in docs/readings.md's reading:
    D1 = q - q*, D2 = x2_hat - q*', s = rho D1 + D2, zeta = s / Ks
    u1 = -h - rho D2 + q*''                               (A6: h per `h_mode`)
    k  = eps / (2 (1 - |zeta|)) (Xi0 + Xi1 |x|^2 + Ks sqrt(0.5 |zeta|))   (A7, A8)
    u2 = -k sign(s)            (SMC: u2 = -K sign(s), constant K)
    tau = map(u1 + u2)         (A10/B1: "torque" tau = v, "printed" tau = M v,
                                "decentralized" tau_j = v_j / [M^-1]_jj)
|zeta| is clipped to zeta_max inside k (A11); each clipped tick is a barrier hit. The
torque is clipped to the limits and rounded to the bus LSB; a non-finite measurement is
rejected before it reaches the observer, and a non-finite value anywhere yields zero
torque and the `fault` flag, never NaN.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from firmware_py.core.dynamics import ArmDynamics
from firmware_py.core.numeric import finite
from firmware_py.core.observer import KalmanObserver, make_observer
from firmware_py.core.params import ControllerParams, HMode, InputMap, Law, ObserverInput, Switching
from firmware_py.core.predictor import Timeline, TimelineState
from firmware_py.core.reference import Reference

# the modes the tick branches on, by their index here (Controller.__init__ resolves each once)
_INPUT_MAPS = (InputMap.TORQUE, InputMap.PRINTED, InputMap.COMPUTED_TORQUE, InputMap.DECENTRALIZED)
_H_MODES = (HMode.OFF, HMode.PRINTED, HMode.SIGN)
_OBSERVER_INPUTS = (ObserverInput.NONE, ObserverInput.INPUT, ObserverInput.MODEL)


@dataclass(slots=True)
class TickRecord:
    """Everything one tick computed, overwritten in place each tick (log it, don't keep it)."""

    t: float = 0.0
    q: list[float] = field(default_factory=lambda: [0.0, 0.0])
    q_ref: list[float] = field(default_factory=lambda: [0.0, 0.0])
    dq_ref: list[float] = field(default_factory=lambda: [0.0, 0.0])
    q_hat: list[float] = field(default_factory=lambda: [0.0, 0.0])
    dq_hat: list[float] = field(default_factory=lambda: [0.0, 0.0])
    s: list[float] = field(default_factory=lambda: [0.0, 0.0])
    zeta: list[float] = field(default_factory=lambda: [0.0, 0.0])
    k: list[float] = field(default_factory=lambda: [0.0, 0.0])
    lam1: list[float] = field(default_factory=lambda: [0.0, 0.0])
    lam2: list[float] = field(default_factory=lambda: [0.0, 0.0])
    tau_cmd: list[float] = field(default_factory=lambda: [0.0, 0.0])   # before limits and LSB
    tau: list[float] = field(default_factory=lambda: [0.0, 0.0])       # what is sent
    d_hat: list[float] = field(default_factory=lambda: [0.0, 0.0])     # lumped disturbance estimate [rad/s^2]
    barrier_hit: list[bool] = field(default_factory=lambda: [False, False])
    fault: bool = False


def _fit_factor(alpha: float, tau: float, du: float, lim: float) -> float:
    """The scale of one joint's switching part that brings tau inside +-lim (alpha if it fits already)."""
    if abs(tau) > lim and du != 0.0:
        base = tau - du  # the torque without the switching part
        bound = lim if du > 0.0 else -lim
        alpha = min(alpha, max(0.0, (bound - base) / du))
    return alpha


class Controller:
    """Observer + BSM/SMC law for the two-link arm."""

    __slots__ = ("p", "dt", "ref", "obs", "dyn", "rec", "barrier_hits", "_ks", "_bsm", "_lsb", "_implicit",
                 "_inv_nt", "_ff", "_delay", "_cap", "_f", "_scale", "_u2", "_in_delay", "_hist", "_tl", "_x",
                 "_sat", "_fresh", "_floor", "_map_kind", "_accel_map", "_h_kind", "_in_kind", "_kf",
                 "_qmax", "_h0", "_h1", "_xi0", "_xi1", "_rho", "_zeta_max", "_eps", "_smc", "_tlim")

    def __init__(self, p: ControllerParams) -> None:
        self.p = p
        self.dt = 1.0 / p.rate_hz
        self.ref = Reference(p.reference)
        self.obs = make_observer(p.observer, self.dt)
        self.dyn = ArmDynamics(p.model)
        self.rec = TickRecord()
        self.barrier_hits = [0, 0]
        # per-joint constants as lists, not tuples: compiled, a fixed-length tuple read at a variable index j is
        # boxed whole first (a tuple and two floats allocated per read); a list read is a borrowed item
        self._ks: list[float] = [float(k) for k in p.ks]
        # the law's constants as plain floats of this object: compiled, a read is a C struct read instead of an
        # attribute lookup on the (interpreted) params dataclass, four dozen times a tick
        self._qmax, self._zeta_max = float(p.measurement_abs_max), float(p.zeta_max)
        self._h0, self._h1, self._xi0, self._xi1 = float(p.h0), float(p.h1), float(p.xi0), float(p.xi1)
        self._rho: list[float] = [float(p.rho[0]), float(p.rho[1])]
        self._eps: list[float] = [float(p.epsilon[0]), float(p.epsilon[1])]
        self._smc: list[float] = [float(p.smc_gain[0]), float(p.smc_gain[1])]
        self._tlim: list[float] = [float(p.torque_limit[0]), float(p.torque_limit[1])]
        # every mode is resolved here, once, to a boolean or a small int the tick branches on, never a string.
        # Not stored bound methods: compiled, an int branch is a C branch with unboxed floats, while calling a
        # stored callable goes through the interpreter's call protocol.
        self._bsm = Law(p.law) is Law.BSM
        self._map_kind = _INPUT_MAPS.index(InputMap(p.input_map))
        self._accel_map = InputMap(p.input_map) in (InputMap.PRINTED, InputMap.COMPUTED_TORQUE)
        self._h_kind = _H_MODES.index(HMode(p.h_mode))
        self._in_kind = _OBSERVER_INPUTS.index(ObserverInput(p.observer.input_term))
        self._lsb = p.torque_lsb
        dg = p.digital
        self._implicit = Switching(dg.switching) is Switching.IMPLICIT
        self._inv_nt: list[float] = [1.0 / (dg.implicit_horizon * f * self.dt) for f in dg.horizon_factor]
        self._ff = dg.disturbance_ff
        self._delay = dg.delay_compensation_s
        self._cap = dg.gain_cap
        self._floor: list[float] = [float(g) for g in dg.gain_floor]
        self._scale = dg.actuator_scaling
        ticks = dg.observer_input_delay_s / self.dt
        self._in_delay = (int(ticks), ticks - int(ticks)) if ticks > 0.0 else None
        self._hist: deque[tuple[float, float]] = deque(maxlen=int(ticks) + 2)
        self._u2 = [0.0, 0.0]
        self._f = (0.0, 0.0)  # known acceleration term of the last observer step
        # observer kind kalman: filter-form observer, time update and prediction over the torque timeline
        self._kf = self.obs if isinstance(self.obs, KalmanObserver) else None
        self._tl = (Timeline(self.dyn, self.dt, dg.sample_delay_s, dg.actuator_delay_s)
                    if self._kf is not None else None)
        self._x = TimelineState()
        self._fresh = False
        c = dg.surface_saturation  # saturated surface: (linear half-width, saturation level) per joint
        self._sat = tuple((dg.surface_linear * c * b / r, c * b / r) for r, b in zip(p.rho, p.kb2, strict=True)) \
            if c > 0.0 else None

    def reset(self, t0: float, q1: float, q2: float) -> None:
        """Initialise the observer on the first measurement (velocity per `x2_init`)."""
        r = self.ref.at(t0)
        x2 = self.p.observer.x2_init
        self.obs.reset((q1, q2), (r[2], r[3]) if x2 is None else x2)
        self.barrier_hits = [0, 0]
        self._f = (0.0, 0.0)
        self._hist.clear()
        if self._tl is not None:  # the first sample describes t0 itself: start the estimate Du earlier
            self._tl.reset()
            du = self._tl.du
            v = self.obs.x2
            self.obs.x1[0], self.obs.x1[1] = q1 - du * v[0], q2 - du * v[1]
            self._fresh = True

    def update(self, t: float, q1: float, q2: float) -> tuple[float, float]:
        """One tick: measured joint positions at tick time t -> torque to send [N m]."""
        rec, obs = self.rec, self.obs
        qmax = self._qmax
        if not (-qmax <= q1 <= qmax and -qmax <= q2 <= qmax):  # also catches NaN and inf
            return self._reject(t)  # an implausible measurement never reaches the observer
        if self._tl is not None:
            return self._update_timeline(t, q1, q2)
        xh1, xh2 = obs.x2
        dly = self._delay
        if dly > 0.0:  # predict to when this torque acts, with the acceleration the last one gave
            a1, a2 = self._f[0] + obs.d[0], self._f[1] + obs.d[1]
            qp1, qp2 = q1 + dly * xh1 + 0.5 * dly * dly * a1, q2 + dly * xh2 + 0.5 * dly * dly * a2
            vp1, vp2 = xh1 + dly * a1, xh2 + dly * a2
            r = self.ref.at(t + dly)
        else:
            qp1, qp2, vp1, vp2 = q1, q2, xh1, xh2
            r = self.ref.at(t)
        xnorm2 = q1 * q1 + q2 * q2 + xh1 * xh1 + xh2 * xh2
        h = self._h0 + self._h1 * xnorm2
        xi = self._xi0 + self._xi1 * xnorm2
        v1 = self._joint(0, qp1 - r[0], vp1 - r[2], r[4], h, xi)
        v2 = self._joint(1, qp2 - r[1], vp2 - r[3], r[5], h, xi)
        accel_map = self._accel_map
        if self._ff and accel_map:  # d_hat is an acceleration: cancel it where v is one
            v1 -= obs.d[0]
            v2 -= obs.d[1]
        tau1, tau2 = self._input_map(q1, q2, xh1, xh2, v1, v2)
        if self._scale:
            tau1, tau2 = self._fit_actuators(q2, tau1, tau2, accel_map)
        if self._ff and not accel_map:  # torque-unit laws: cancel M d_hat
            m11, m12, m22 = self.dyn.mass_matrix(q2)
            tau1 -= m11 * obs.d[0] + m12 * obs.d[1]
            tau2 -= m12 * obs.d[0] + m22 * obs.d[1]
        rec.tau_cmd[0], rec.tau_cmd[1] = tau1, tau2
        fault = not (finite(tau1) and finite(tau2))
        if fault:
            tau1 = tau2 = 0.0
        else:
            tau1, tau2 = self._limit(tau1, 0), self._limit(tau2, 1)
        rec.t, rec.fault = t, fault
        rec.q[0], rec.q[1] = q1, q2
        rec.q_ref[0], rec.q_ref[1], rec.dq_ref[0], rec.dq_ref[1] = r[0], r[1], r[2], r[3]
        rec.q_hat[0], rec.q_hat[1] = obs.x1
        rec.dq_hat[0], rec.dq_hat[1] = xh1, xh2
        rec.d_hat[0], rec.d_hat[1] = obs.d
        rec.tau[0], rec.tau[1] = tau1, tau2
        self._observe(q1, q2, tau1, tau2)
        rec.lam1[0], rec.lam1[1] = obs.lam1
        rec.lam2[0], rec.lam2[1] = obs.lam2
        return tau1, tau2

    def _update_timeline(self, t: float, q1: float, q2: float) -> tuple[float, float]:
        """Kalman path: correct with the sample (taken sample_delay_s before t), predict over the torques
        in flight to t + actuator_delay_s, when this tick's torque starts acting, and run the law there."""
        rec, obs, tl, x = self.rec, self._kf, self._tl, self._x
        assert obs is not None and tl is not None  # the Kalman path is bound only with both
        if self._fresh:  # the observer was just set from this very sample
            self._fresh = False
        else:
            obs.correct(0, q1)
            obs.correct(1, q2)
        self._load_state(obs, x)
        tl.propagate(x, -tl.du, 0.0, -1)  # the estimate at the tick time (what is logged)
        rec.q_hat[0], rec.q_hat[1], rec.dq_hat[0], rec.dq_hat[1] = x.q1, x.q2, x.v1, x.v2
        tl.propagate(x, 0.0, tl.dd, -1)
        qp1, qp2, vp1, vp2, dp1, dp2 = x.q1, x.q2, x.v1, x.v2, x.d1, x.d2
        r = self.ref.at(t + tl.dd)
        xnorm2 = qp1 * qp1 + qp2 * qp2 + vp1 * vp1 + vp2 * vp2
        h, xi = self._h0 + self._h1 * xnorm2, self._xi0 + self._xi1 * xnorm2
        v1 = self._joint(0, qp1 - r[0], vp1 - r[2], r[4], h, xi)
        v2 = self._joint(1, qp2 - r[1], vp2 - r[3], r[5], h, xi)
        accel_map = self._accel_map
        if self._ff:
            if accel_map:
                v1, v2 = v1 - dp1, v2 - dp2
        tau1, tau2 = self._input_map(qp1, qp2, vp1, vp2, v1, v2)
        if self._scale:
            tau1, tau2 = self._fit_actuators(qp2, tau1, tau2, accel_map)
        if self._ff and not accel_map:
            m11, m12, m22 = self.dyn.mass_matrix(qp2)
            tau1, tau2 = tau1 - m11 * dp1 - m12 * dp2, tau2 - m12 * dp1 - m22 * dp2
        rec.tau_cmd[0], rec.tau_cmd[1] = tau1, tau2
        fault = not (finite(tau1) and finite(tau2))
        tau1, tau2 = (0.0, 0.0) if fault else (self._limit(tau1, 0), self._limit(tau2, 1))
        rec.t, rec.fault = t, fault
        rec.q[0], rec.q[1] = q1, q2
        rec.q_ref[0], rec.q_ref[1], rec.dq_ref[0], rec.dq_ref[1] = r[0], r[1], r[2], r[3]
        rec.d_hat[0], rec.d_hat[1] = dp1, dp2
        rec.tau[0], rec.tau[1] = tau1, tau2
        rec.lam1[0], rec.lam1[1] = obs.lam1
        rec.lam2[0], rec.lam2[1] = obs.lam2
        self._time_update(tau1, tau2)
        return tau1, tau2

    @staticmethod
    def _load_state(obs: KalmanObserver, x: TimelineState) -> None:
        """The observer's estimate at its sample instant, as the timeline's start state."""
        x.q1, x.q2 = obs.x1[0], obs.x1[1]
        x.v1, x.v2 = obs.x2[0], obs.x2[1]
        x.d1, x.d2 = obs.d[0], obs.d[1]
        x.e1, x.e2 = obs.dd[0], obs.dd[1]
        x.g1, x.g2 = obs.ddd[0], obs.ddd[1]

    def _time_update(self, tau1: float, tau2: float) -> None:
        """Kalman path: send tau into the timeline and move the observer to the next sample instant."""
        obs, tl, x = self._kf, self._tl, self._x
        assert obs is not None and tl is not None  # the Kalman path is bound only with both
        tl.push(tau1, tau2)
        self._load_state(obs, x)
        tl.propagate(x, -tl.du, self.dt - tl.du, 0)
        obs.x1[0], obs.x1[1], obs.x2[0], obs.x2[1], obs.d[0], obs.d[1] = x.q1, x.q2, x.v1, x.v2, x.d1, x.d2
        obs.dd[0], obs.dd[1] = x.e1, x.e2

    def coast(self) -> None:
        """A tick without a measurement: propagate the observer one period on its model alone
        (zero output error), with the torque still acting, so that it stays aligned in time."""
        obs = self.obs
        if self._tl is not None:  # the drive holds the last torque
            self._time_update(*self.rec.tau)
            return
        tau1, tau2 = self.rec.tau
        x1 = obs.x1
        self._observe(x1[0], x1[1], tau1, tau2)

    def _reject(self, t: float) -> tuple[float, float]:
        rec = self.rec
        rec.t, rec.fault = t, True
        rec.tau[0] = rec.tau[1] = 0.0
        if self._tl is not None:  # zero torque is sent: keep the observer aligned with the timeline
            self._time_update(0.0, 0.0)
        return 0.0, 0.0

    def _joint(self, j: int, d1: float, d2: float, ddq_ref: float, h: float, xi: float) -> float:
        """u1 + u2 of joint j (eqs. 29-33) from its errors; records s, zeta, k."""
        rec = self.rec
        ks = self._ks[j]
        slope = 1.0
        if self._sat is not None:  # s = D2 + rho sat(D1): linear to a, then a + (c - a) tanh(...) < c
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
            if not az < self._zeta_max:  # also true for NaN: the gain stays finite
                hit = True
                az = self._zeta_max
                self.barrier_hits[j] += 1
            k = self._eps[j] / (2.0 * (1.0 - az)) * (xi + ks * math.sqrt(0.5 * az))
        else:
            k = self._smc[j]
        if k < self._floor[j]:  # the digital law's gain schedule: A7's k, raised near zeta = 0
            k = self._floor[j]
        if self._cap and k > self._cap:
            k = self._cap
        hterm = self._hterm(h, sgn)
        rec.s[j], rec.zeta[j], rec.k[j], rec.barrier_hit[j] = s, zeta, k, hit
        if self._implicit:  # implicit Euler of s' = u2: the multivalued sign resolved by projection
            u2 = -s * self._inv_nt[j]
            u2 = k if u2 > k else (-k if u2 < -k else u2)
        else:
            u2 = -k * sgn
        self._u2[j] = u2
        return -hterm - rho * slope * d2 + ddq_ref + u2

    # --- input maps (A10 / B1): how v = u1 + u2 becomes a torque; one is chosen at construction ---------------
    def _input_map(self, a: float, b: float, da: float, db: float, v1: float, v2: float) -> tuple[float, float]:
        k = self._map_kind  # the order of _INPUT_MAPS
        if k == 0:
            return self._map_torque(a, b, da, db, v1, v2)
        if k == 1:
            return self._map_printed(a, b, da, db, v1, v2)
        if k == 2:
            return self._map_computed_torque(a, b, da, db, v1, v2)
        return self._map_decentralized(a, b, da, db, v1, v2)

    def _map_torque(self, a: float, b: float, da: float, db: float, v1: float, v2: float) -> tuple[float, float]:
        return v1, v2

    def _map_printed(self, a: float, b: float, da: float, db: float, v1: float, v2: float) -> tuple[float, float]:
        m11, m12, m22 = self.dyn.mass_matrix(b)  # u = G^-1 v with G = M^-1
        return m11 * v1 + m12 * v2, m12 * v1 + m22 * v2

    def _map_computed_torque(self, a: float, b: float, da: float, db: float, v1: float,
                             v2: float) -> tuple[float, float]:
        m11, m12, m22 = self.dyn.mass_matrix(b)  # u = M v + C q' q' + P with the nominal model: v an acceleration
        h1, h2 = self.dyn.bias(a, b, da, db)
        return m11 * v1 + m12 * v2 + h1, m12 * v1 + m22 * v2 + h2

    def _map_decentralized(self, a: float, b: float, da: float, db: float, v1: float,
                           v2: float) -> tuple[float, float]:
        g11, _, g22 = self.dyn.inverse_mass(b)  # u_j = v_j / G_jj
        return v1 / g11, v2 / g22

    def _fit_actuators(self, b: float, tau1: float, tau2: float, accel_map: bool) -> tuple[float, float]:
        """Scale the switching part u2 of both joints by one factor in [0, 1] so the torque fits the
        limits: the direction of the correction (and the model's decoupling) survives saturation."""
        u1, u2 = self._u2
        if accel_map:
            m11, m12, m22 = self.dyn.mass_matrix(b)
            du1, du2 = m11 * u1 + m12 * u2, m12 * u1 + m22 * u2
        else:
            du1, du2 = u1, u2
        # joint 1, then joint 2 (written out: compiled, a loop over a tuple of tuples is generic iteration)
        alpha = _fit_factor(1.0, tau1, du1, self._tlim[0])
        alpha = _fit_factor(alpha, tau2, du2, self._tlim[1])
        if alpha < 1.0:
            tau1 -= (1.0 - alpha) * du1
            tau2 -= (1.0 - alpha) * du2
        return tau1, tau2

    def _limit(self, tau: float, j: int) -> float:
        lim = self._tlim[j]
        tau = lim if tau > lim else (-lim if tau < -lim else tau)
        if self._lsb:  # round(tau / lsb) * lsb: the same float arithmetic as the bus codec (cantools)
            tau = round(tau / self._lsb) * self._lsb
        return tau

    def _observe(self, q1: float, q2: float, tau1: float, tau2: float) -> None:
        """Propagate the observer over the coming period with the torque just decided, or, with
        `observer_input_delay_s`, with the torque that was acting on the arm when q was sampled."""
        if self._in_delay:
            hist = self._hist
            hist.appendleft((tau1, tau2))  # hist[i]: torque decided i ticks ago (bounded deque)
            n, phi = self._in_delay
            a, b = hist[n] if n < len(hist) else hist[-1], hist[n + 1] if n + 1 < len(hist) else hist[-1]
            tau1, tau2 = (1.0 - phi) * a[0] + phi * b[0], (1.0 - phi) * a[1] + phi * b[1]
        f1, f2 = self._f = self._known_accel(q1, q2, tau1, tau2)
        self.obs.update(0, q1, f1)
        self.obs.update(1, q2, f2)

    # --- what the observer knows of the input (B2); one is chosen at construction ---------------------------
    def _known_accel(self, q1: float, q2: float, tau1: float, tau2: float) -> tuple[float, float]:
        k = self._in_kind  # the order of _OBSERVER_INPUTS
        if k == 0:
            return self._accel_none(q1, q2, tau1, tau2)
        if k == 1:
            return self._accel_input(q1, q2, tau1, tau2)
        return self._accel_model(q1, q2, tau1, tau2)

    def _hterm(self, h: float, sgn: float) -> float:
        """A6's h-term of u1, per `h_mode` (the order of _H_MODES: off, printed, sign)."""
        k = self._h_kind
        if k == 0:
            return 0.0
        return h if k == 1 else h * sgn

    def _accel_none(self, q1: float, q2: float, tau1: float, tau2: float) -> tuple[float, float]:
        return 0.0, 0.0

    def _accel_input(self, q1: float, q2: float, tau1: float, tau2: float) -> tuple[float, float]:
        g11, g12, g22 = self.dyn.inverse_mass(q2)  # [G(q) u]_j
        return g11 * tau1 + g12 * tau2, g12 * tau1 + g22 * tau2

    def _accel_model(self, q1: float, q2: float, tau1: float, tau2: float) -> tuple[float, float]:
        x2 = self.obs.x2  # full nominal model: M^-1 (u - C q_hat' - P)
        return self.dyn.accel(q1, q2, x2[0], x2[1], tau1, tau2)
