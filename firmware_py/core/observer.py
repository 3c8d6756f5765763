"""Decentralized adaptive super-twisting velocity observer (paper eqs. 18-21, READING A4/A5).

Per joint j, with e = x1_hat - q_measured (explicit Euler at the control period dt):
    x1_hat' = x2_hat - lambda1 |e|^1/2 sign(e)        (A4: the printed eq. 18 drops x2_hat)
    x2_hat' = f_j - lambda2 sign(e)                     (f_j: known input term, B2)
Gain adaptation (Utkin-Poznyak equivalent control, eq. 19) on lambda2, with
    delta = |[sign e]_eq| - alpha_eq,  [sign e]_eq = first-order low-pass of sign(e),
    lambda2' = gamma lambda2 sign(delta) - Lambda 1[lambda2 >= lambda+] + Lambda 1[nu >= lambda2],
and lambda1 = levant_ratio * sqrt(lambda2) (our choice, A5: one adapted gain, Levant's ratio kept).
"""

from __future__ import annotations

import math

from firmware_py.core.params import ObserverParams


class Observer:
    """What the law reads of every observer: per-joint estimates of position, velocity and lumped disturbance,
    and the two gains it logs. A common base rather than a Union, so that the compiled core calls `reset` and
    `update` natively (a Union's methods are looked up by name on every call)."""

    __slots__ = ("p", "dt", "x1", "x2", "d", "lam1", "lam2")
    p: ObserverParams
    dt: float
    x1: list[float]
    x2: list[float]
    d: list[float]
    lam1: list[float]
    lam2: list[float]

    def reset(self, q: tuple[float, ...], dq: tuple[float, ...]) -> None:
        raise NotImplementedError

    def update(self, j: int, q: float, f: float) -> None:
        """Advance joint j by one period with measurement q and known acceleration term f."""
        raise NotImplementedError


class SuperTwistingObserver(Observer):
    """`n` decentralized joints (two for the paper's arm); state is plain floats so a tick allocates nothing big."""

    __slots__ = ("seq", "n", "_filt", "_ratio", "_lo", "_hi", "_gamma", "_big", "_alpha")

    def __init__(self, p: ObserverParams, dt: float, n: int = 2) -> None:
        self.p = p
        self.dt = dt
        self.n = n
        self._filt = dt / (p.filter_tau + dt)
        self._ratio = p.levant_ratio
        self._lo, self._hi = p.lambda2_min, p.lambda2_max
        self._gamma, self._big, self._alpha = p.gamma, p.big_lambda, p.alpha_eq
        self.reset((0.0,) * n, (0.0,) * n)

    def reset(self, q: tuple[float, ...], dq: tuple[float, ...]) -> None:
        n = self.n
        self.x1 = [float(x) for x in q]
        self.x2 = [float(x) for x in dq]
        lam2 = self.p.lambda2_init
        self.lam2 = [lam2] * n
        self.lam1 = [self._ratio * math.sqrt(lam2)] * n
        self.seq = [0.0] * n
        self.d = [0.0] * n  # lumped disturbance estimate: low-pass of the injection -lambda2 sign(e)

    def update(self, j: int, q: float, f: float) -> None:
        """Advance joint j by one period with measurement q and known acceleration term f."""
        dt = self.dt
        e = self.x1[j] - q
        sgn = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
        lam2 = self.lam2[j]
        self.x1[j] = self.x1[j] + dt * (self.x2[j] - self.lam1[j] * math.sqrt(abs(e)) * sgn)
        self.x2[j] = self.x2[j] + dt * (f - lam2 * sgn)
        self.d[j] = self.d[j] + self._filt * (-lam2 * sgn - self.d[j])
        seq = self.seq[j] + self._filt * (sgn - self.seq[j])
        self.seq[j] = seq
        d = abs(seq) - self._alpha
        rate = self._gamma * lam2 * (1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0))
        if lam2 >= self._hi:
            rate -= self._big
        if lam2 <= self._lo:
            rate += self._big
        lam2 += dt * rate
        lam2 = self._lo if lam2 < self._lo else (self._hi if lam2 > self._hi else lam2)
        self.lam2[j] = lam2
        self.lam1[j] = self._ratio * math.sqrt(lam2)


class ExtendedStateObserver(Observer):
    """Linear extended-state observer per joint (digital-law option, docs/digital.md).

    States x1 ~ q, x2 ~ q', d ~ the lumped disturbance acceleration (everything the nominal
    model's f_j = [M^-1 (u - C q' - P)]_j does not explain: xi, model error) and, with
    order 2, dd ~ its rate. Explicit Euler at dt, e = q - x1:
        x1 += dt (x2 + b1 e);  x2 += dt (f + d + b2 e);  d += dt (dd + b3 e);  dd += dt b4 e
    with all poles at -w: order 1 (b1, b2, b3) = (3w, 3w^2, w^3); order 2 (4w, 6w^2, 4w^3, w^4).
    Order 2 estimates a ramp-like disturbance without lag: the error of d_hat for a disturbance
    at frequency W is ~6 (W/w)^2 instead of ~3 W/w. Linear, so quantisation noise is filtered
    instead of being switched into the estimate.
    """

    __slots__ = ("dd", "n", "_b1", "_b2", "_b3", "_b4")

    def __init__(self, p: ObserverParams, dt: float, n: int = 2) -> None:
        self.p = p
        self.dt = dt
        self.n = n
        w = p.eso_bandwidth
        if p.eso_order == 2:
            self._b1, self._b2, self._b3, self._b4 = 4.0 * w, 6.0 * w * w, 4.0 * w ** 3, w ** 4
        else:
            self._b1, self._b2, self._b3, self._b4 = 3.0 * w, 3.0 * w * w, w ** 3, 0.0
        self.lam1 = [self._b1] * n  # reported in the lambda fields of the logs
        self.lam2 = [self._b2] * n
        self.reset((0.0,) * n, (0.0,) * n)

    def reset(self, q: tuple[float, ...], dq: tuple[float, ...]) -> None:
        self.x1 = [float(x) for x in q]
        self.x2 = [float(x) for x in dq]
        self.d = [0.0] * self.n
        self.dd = [0.0] * self.n

    def update(self, j: int, q: float, f: float) -> None:
        dt = self.dt
        e = q - self.x1[j]
        x2, d, dd = self.x2[j], self.d[j], self.dd[j]
        self.x1[j] = self.x1[j] + dt * (x2 + self._b1 * e)
        self.x2[j] = x2 + dt * (f + d + self._b2 * e)
        self.d[j] = d + dt * (dd + self._b3 * e)
        self.dd[j] = dd + dt * self._b4 * e


def kalman_gain(n: int, dt: float, r: float, sw: float, p0: tuple[float, ...] | None = None,
                iters: int = 20000) -> list[list[float]]:
    """Kalman (filter-form) gains of the n-integrator chain x_0' = x_1, ..., x_{n-1}' = w with white w
    of spectral density sw, sampled every dt, measuring x_0 with noise variance r.

    Returns the gains of the samples after the first, from the standard deviations p0 (x_0..x_{n-1}) of the
    estimate made from the first sample (None: start from the process noise), up to the steady-state gain,
    which is the last entry.
    Why scaled: in z_i = dt^i x_i the transition is the integer matrix z_i' = sum_j z_j / (j-i)! and the
    process noise is sw dt^(2n-1) Q0 with Q0_ij = 1 / ((a+b+1) a! b!), a = n-1-i, b = n-1-j (exact
    discretisation), so the Riccati iteration sees O(1) numbers that only sw dt^(2n-1) / r sets.
    Plain floats, run once at construction."""
    fac = [math.factorial(i) for i in range(n)]
    a_m = [[1.0 / fac[j - i] if j >= i else 0.0 for j in range(n)] for i in range(n)]
    qr = sw * dt ** (2 * n - 1) / r  # noise ratio; measurement variance normalised to 1
    q_m = [[qr / ((2 * n - 1 - i - j) * fac[n - 1 - i] * fac[n - 1 - j]) for j in range(n)] for i in range(n)]
    if p0 is None:
        p_m = [row[:] for row in q_m]
    else:
        p_m = [[(p0[i] * dt ** i) ** 2 / r if i == j else 0.0 for j in range(n)] for i in range(n)]
        ap = [[sum(a_m[i][m] * p_m[m][j] for m in range(i, n)) for j in range(n)] for i in range(n)]
        p_m = [[sum(ap[i][m] * a_m[j][m] for m in range(j, n)) + q_m[i][j] for j in range(n)] for i in range(n)]
    out: list[list[float]] = []
    for _ in range(iters):
        s = p_m[0][0] + 1.0
        k = [p_m[i][0] / s for i in range(n)]
        post = [[p_m[i][j] - k[i] * p_m[0][j] for j in range(n)] for i in range(n)]
        ap = [[sum(a_m[i][m] * post[m][j] for m in range(i, n)) for j in range(n)] for i in range(n)]
        p_m = [[sum(ap[i][m] * a_m[j][m] for m in range(j, n)) + q_m[i][j] for j in range(n)] for i in range(n)]
        p_m = [[0.5 * (p_m[i][j] + p_m[j][i]) for j in range(n)] for i in range(n)]
        done = bool(out) and all(abs(x - y) <= 1e-13 * max(abs(y), 1e-300) for x, y in zip(k, out[-1], strict=True))
        out.append(k)
        if done:
            break
    last = out[-1]
    if p0 is None:  # no start-up schedule: the steady gain from the first sample
        return [[last[i] / dt ** i for i in range(n)]]
    while len(out) > 1 and all(abs(x - y) <= 1e-6 * abs(y) for x, y in zip(out[-2], last, strict=True)):
        out.pop()  # the tail that equals the steady state to 1e-6 is not kept
    out[-1] = last
    return [[g[i] / dt ** i for i in range(n)] for g in out]


# kalman_gain's results by their arguments: a sweep builds a controller per run with the same observer
# parameters (the model is perturbed, the gains are not), and the Riccati iteration is ~13 M instructions (~3 ms),
# about 2 % of a 20 s run. A pure function's memo (the callers copy the rows they keep); bounded.
_GAINS: dict[tuple[int, float, float, float, tuple[float, ...] | None], list[list[float]]] = {}


def _kalman_gain_once(n: int, dt: float, r: float, sw: float, p0: tuple[float, ...] | None) -> list[list[float]]:
    key = (n, dt, r, sw, p0)
    gains = _GAINS.get(key)
    if gains is None:
        if len(_GAINS) >= 64:
            _GAINS.clear()
        gains = _GAINS[key] = kalman_gain(n, dt, r, sw, p0)
    return gains


class KalmanObserver(Observer):
    """Kalman-type extended-state observer per joint (digital law, round 2; docs/digital.md).

    States q, q', d (lumped disturbance acceleration) and, with eso_order 2, d' (3: also d''). The gain is the
    steady-state Kalman gain of that integrator chain for the encoder's quantisation noise
    r = LSB^2 / 12 (LSB = 2 pi / encoder_cpr) and a white process noise of density
    `kalman_rate_noise` on the highest disturbance derivative: the bandwidth follows from what the
    encoder can resolve instead of a chosen pole. Filter form: `correct` folds the newest sample
    into the estimate of the state at its sample time; the time update (`propagate` in
    firmware_py.core.predictor) runs the nominal model with the torques that act in the interval.
    """

    __slots__ = ("n", "m", "gains", "i", "dd", "ddd")

    def __init__(self, p: ObserverParams, dt: float) -> None:
        self.p = p
        self.dt = dt
        self.n = 2 + p.eso_order
        lsb = 2.0 * math.pi / p.encoder_cpr
        p0 = None if p.kalman_init_sd is None else (lsb / math.sqrt(12.0),) + tuple(p.kalman_init_sd)[: self.n - 1]
        pad = [0.0] * (5 - self.n)
        self.gains = [g + pad for g in _kalman_gain_once(self.n, dt, lsb * lsb / 12.0, p.kalman_rate_noise, p0)]
        self.m = self.gains[-1]  # steady state
        self.lam1 = [self.m[0], self.m[0]]  # reported in the lambda fields of the logs
        self.lam2 = [self.m[1], self.m[1]]
        self.reset((0.0, 0.0), (0.0, 0.0))

    def reset(self, q: tuple[float, ...], dq: tuple[float, ...]) -> None:
        self.x1 = [float(q[0]), float(q[1])]
        self.x2 = [float(dq[0]), float(dq[1])]
        self.d = [0.0, 0.0]
        self.dd = [0.0, 0.0]
        self.ddd = [0.0, 0.0]
        self.i = [0, 0]  # samples folded in (index into the start-up gains)

    def correct(self, j: int, q: float) -> None:
        """Measurement update with the sample q of joint j."""
        i = self.i[j]
        gains = self.gains
        if i < len(gains) - 1:
            m = gains[i]
            self.i[j] = i + 1
        else:
            m = self.m
        # x[j] = x[j] + ..., not x[j] += ...: compiled, the augmented form on a list item is a generic boxed
        # addition (PyNumber_InPlaceAdd); this one is a native double addition, the same value
        x1, x2, d, dd, ddd = self.x1, self.x2, self.d, self.dd, self.ddd
        e = q - x1[j]
        x1[j] = x1[j] + m[0] * e
        x2[j] = x2[j] + m[1] * e
        d[j] = d[j] + m[2] * e
        dd[j] = dd[j] + m[3] * e
        ddd[j] = ddd[j] + m[4] * e

    def update(self, j: int, q: float, f: float) -> None:
        """Correct, then one period with a constant known acceleration f (the generic interface)."""
        self.correct(j, q)
        dt = self.dt
        a, dd, d3 = f + self.d[j], self.dd[j], self.ddd[j]
        self.x1[j] = self.x1[j] + (dt * self.x2[j] + dt * dt * (0.5 * a + dt * (dd / 6.0 + dt * d3 / 24.0)))
        self.x2[j] = self.x2[j] + (dt * a + dt * dt * (0.5 * dd + dt * d3 / 6.0))
        self.d[j] = self.d[j] + (dt * dd + 0.5 * dt * dt * d3)
        self.dd[j] = self.dd[j] + dt * d3


def make_observer(p: ObserverParams, dt: float, n: int = 2) -> Observer:
    """The observer of `p.kind` for n joints (kalman: the two-link arm only, its timeline is two-joint)."""
    if p.kind == "kalman":
        return KalmanObserver(p, dt)
    return ExtendedStateObserver(p, dt, n) if p.kind == "eso" else SuperTwistingObserver(p, dt, n)
