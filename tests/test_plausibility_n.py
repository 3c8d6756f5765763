"""Encoder plausibility for N joints (firmware_py.core.plausibility_n): on the built-in two-link arm it gives the
two-link monitor's verdicts and residuals exactly, a healthy URDF arm with its inertial errors does not trip it,
and a stuck or noisy encoder on a URDF arm is caught; the scenario's per-joint limits are validated."""

from __future__ import annotations

import dataclasses
import math
import random
from pathlib import Path

import numpy as np
import pytest
import yaml

from firmware_py.core.arm import TwoLinkN
from firmware_py.core.plausibility import IMPLAUSIBLE, OK, RESIDUAL, EncoderMonitor
from firmware_py.core.plausibility_n import EncoderMonitorN, auto_max_accel_n, monitor_for
from hil_contracts.scenario import ConfigError, load_scenario
from tools.sim.simulator import simulate

ROOT = Path(__file__).resolve().parent.parent
ARM = ROOT / "config" / "arm"


def _stream(sc, seconds: float):
    """Measured positions (on the encoder grid) and the torques of a two-link sim, per tick."""
    res = simulate(dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=seconds)))
    dq = 2.0 * math.pi / sc.sensors.encoder_cpr
    q = np.round(np.column_stack([res.column("q1"), res.column("q2")]) / dq) * dq
    tau = np.column_stack([res.column("tau1"), res.column("tau2")])
    return q, tau, dq


def test_on_the_two_link_arm_it_is_the_two_link_monitor_exactly():
    sc = load_scenario(ROOT / "config" / "digital-1k.yaml")
    c = sc.controller
    q, tau, dq = _stream(sc, 0.6)
    rng = random.Random(3)
    q[300:400] = q[300]                                            # stuck for 100 samples
    q[450:470] += np.array([[rng.uniform(-200, 200) * dq, 0.0] for _ in range(20)])  # a noise burst
    p = dataclasses.replace(c.plausibility, max_accel=(800.0, 900.0))
    two = EncoderMonitor(p, c.model, c.rate_hz, dq, c.torque_limit)
    many = EncoderMonitorN(p, TwoLinkN(c.model), c.rate_hz, dq, c.torque_limit, p.max_speed, p.max_accel,
                           p.residual_limit)
    two.reset(q[0, 0], q[0, 1], (0.1, -0.2))
    many.reset(q[0].tolist(), [0.1, -0.2])
    seen = set()
    for k in range(1, len(q)):
        a = two.check(k, q[k, 0], q[k, 1])
        b = many.check(k, q[k].tolist())
        assert a == b, k
        if a == OK:
            a = two.step(q[k, 0], q[k, 1], tau[k, 0], tau[k, 1])
            b = many.step(q[k].tolist(), tau[k].tolist())
            assert a == b and tuple(many.residual) == two.st.residual, k
        else:
            two.coast()
            many.coast()
        if two.st.implausible:  # (the fault test reads the ring of implausible indices: none yet, nothing to read)
            assert two.implausible_fault == many.implausible_fault, k
        seen.add(a)
    assert {OK, IMPLAUSIBLE, RESIDUAL} <= seen  # the stream exercised every verdict
    assert many.residual_max == two.st.residual_max and many.implausible == two.st.implausible


@pytest.fixture(scope="module")
def puma():
    pytest.importorskip("pinocchio")
    from hil_contracts.arm_scenario import parse_arm_scenario

    path = ARM / "puma560-3dof-1k.yaml"
    return parse_arm_scenario(yaml.safe_load(path.read_text()), str(path))


def _sim_n(sc, seconds: float):
    from tools.sim.simulator_n import simulate_arm

    return simulate_arm(dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=seconds)))


@pytest.mark.parametrize("mass", [0.8, 1.2])
def test_a_healthy_urdf_arm_with_20pct_link_errors_does_not_trip_it(puma, mass):
    from hil_contracts.arm_scenario import LinkFactors

    links = {name: LinkFactors(mass=mass, inertia=mass) for name in ("link1", "link2", "link3")}
    sc = dataclasses.replace(puma, plant=dataclasses.replace(puma.plant, links=links))
    res = _sim_n(sc, 1.5)
    p = res.plausibility
    print(p)
    assert p["would_fault_at_s"] is None and p["implausible_samples"] == 0
    assert all(m < 1.0 for m in np.array(p["residual_max"]) / np.array(p["residual_limit"]))


def _closed_loop(sc, seconds: float, tamper):
    """The N-joint firmware's tick policy (firmware_py.arm_law, with the scenario's monitor) against the in-process
    plant, one sample per tick in sim order; `tamper(k, q) -> q` alters the measured positions. The fault (tick,
    its line) or (None, the residual maxima)."""
    from firmware_py.arm_law import law_for
    from firmware_py.core.controller_n import ControllerN
    from plant_emulator.plant_n import EmulatedDriveN
    from tools.sim.simulator_n import models

    c = sc.controller
    nominal, true = models(sc)
    drive = EmulatedDriveN(true, [pl.disturbance for pl in sc.joint_plant], sc.plant.rate_hz,
                           [p.q0 for p in sc.joint_plant], [p.dq0 for p in sc.joint_plant],
                           [jp.torque_limit for jp in sc.joints], sc.sensors, 1.0 / c.rate_hz, sc.run.seed)
    info = {"stale": 0, "lost": 0, "misses": 0, "fault": None}
    law = law_for(sc, ControllerN(c, sc.joints, nominal), False, info)
    for k in range(int(seconds * c.rate_hz)):
        counts, _ = drive.encoder_for_tick(k)
        tau = law.sample(1, 0.0, tamper(k, [drive.encoder.to_rad(x) for x in counts]))
        if info["fault"] is not None:
            return k, info["fault"]
        if tau is not None:
            drive.command(k, tau)
    return None, law.plausibility_report()


def test_a_stuck_and_a_noisy_encoder_on_a_urdf_arm_are_caught(puma):
    k, why = _closed_loop(puma, 0.8, lambda k, q: q)
    assert k is None, why                                         # untampered: no fault
    held: list[float] = []

    def stuck(k, q):                                              # joint 1 frozen from 0.3 s (it moves there)
        if k == 300:
            held.append(q[0])
        return [held[0], *q[1:]] if k >= 300 else q

    k, why = _closed_loop(puma, 0.8, stuck)
    print("stuck:", k, why)
    assert why.startswith("MODEL_RESIDUAL") and 300 < k <= 360 and "joint 1" in why
    rng = np.random.default_rng(5)
    dq = 2.0 * math.pi / puma.sensors.encoder_cpr

    def noisy(k, q):                                              # +-200 counts on joint 2 from 0.4 s
        return [q[0], q[1] + int(rng.integers(-200, 201)) * dq, *q[2:]] if 400 <= k < 450 else q

    k, why = _closed_loop(puma, 0.8, noisy)
    print("noise:", k, why)
    assert why.startswith("ENCODER_IMPLAUSIBLE") and 400 <= k <= 410 and "joint 2" in why


def test_auto_max_accel_grows_with_the_torque_limit_and_is_deterministic(puma):
    from firmware_py.core.arm import make_model

    dyn = make_model("urdf", puma.nominal_spec())
    lo = auto_max_accel_n(dyn, [10.0] * 3, [1.0] * 3)
    hi = auto_max_accel_n(dyn, [100.0] * 3, [1.0] * 3)
    assert all(h > lo_ > 0 for h, lo_ in zip(hi, lo, strict=True))
    assert auto_max_accel_n(dyn, [10.0] * 3, [1.0] * 3) == lo


def test_per_joint_limits_are_checked_and_pairs_refused(puma):
    from hil_contracts.arm_scenario import parse_arm_scenario

    raw = yaml.safe_load((ARM / "puma560-3dof-1k.yaml").read_text())
    src = str(ARM / "puma560-3dof-1k.yaml")
    bad = {**raw, "joints": [{**raw["joints"][0], "max_speed": -1.0}, *raw["joints"][1:]]}
    with pytest.raises(ConfigError, match=r"joints\[0\].max_speed"):
        parse_arm_scenario(bad, src)
    with pytest.raises(ConfigError, match=r"plausibility.residual_limit: per joint"):
        parse_arm_scenario({**raw, "plausibility": {"residual_limit": [1.0, 2.0]}}, src)
    ok = parse_arm_scenario({**raw, "plausibility": {"residual_hold": 5},
                             "joints": [{**raw["joints"][0], "residual_limit": 9.0}, *raw["joints"][1:]]}, src)
    assert ok.controller.plausibility.residual_hold == 5 and ok.joints[0].residual_limit == 9.0
    from firmware_py.core.arm import make_model

    mon = monitor_for(ok.controller, ok.joints, make_model("urdf", ok.nominal_spec()), 1e-5)
    assert mon.lim == [9.0, *(0.25 * j.torque_limit for j in ok.joints[1:])]
    off = parse_arm_scenario({**raw, "plausibility": {"enabled": False}}, src)
    assert monitor_for(off.controller, off.joints, None, 1e-5) is None
