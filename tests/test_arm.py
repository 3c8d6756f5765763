"""Bring your own arm (docs/arm.md): the N-joint model interface, the URDF model, the per-joint law and plant.

What could fail here: the URDF reading of the paper's arm could disagree with the built-in model (an axis sign,
a centre of mass, gravity); the N-joint path could reorder an operation and drift from the two-link goldens;
the loader could let a branching chain or an undrivable joint through, or name the wrong key.
"""

from __future__ import annotations

import copy
import json
import random

import numpy as np
import pytest
import yaml

from firmware_py.core.arm import make_model
from firmware_py.core.model import ArmModel
from hil_contracts.scenario import ConfigError, load_scenario, parse_scenario
from tests.helpers import CONFIG, run_cli
from tools.sim.metrics import compute_metrics
from tools.sim.simulator import COLUMNS, simulate

pytestmark = pytest.mark.unit
ARM = CONFIG / "arm"
PAPER_URDF = ARM / "urdf" / "paper_two_link.urdf"


def _pin():
    return pytest.importorskip("pinocchio", reason="Pinocchio (PyPI pin, bsm-hil[urdf]) is not installed")


def _paper_arm():
    _pin()
    from hil_contracts.urdf_model import UrdfSpec

    return make_model("urdf", UrdfSpec(str(PAPER_URDF), "base", "tool0", (0.0, 0.0, -9.8)))


def test_paper_urdf_equals_the_builtin_model_at_1000_random_states():
    urdf, builtin = _paper_arm(), make_model("two-link", ArmModel())
    assert urdf.n == 2 and urdf.joint_names == ("alpha", "beta")
    rng = random.Random(24)
    worst = {"M": 0.0, "C": 0.0, "G": 0.0, "Minv_rel": 0.0, "accel_rel": 0.0}
    for _ in range(1000):
        q = [rng.uniform(-np.pi, np.pi) for _ in range(2)]
        dq = [rng.uniform(-5.0, 5.0) for _ in range(2)]
        r = [rng.uniform(-20.0, 20.0) for _ in range(2)]
        worst["M"] = max(worst["M"], np.abs(np.subtract(urdf.mass_matrix(q), builtin.mass_matrix(q))).max())
        worst["C"] = max(worst["C"], np.abs(np.subtract(urdf.coriolis(q, dq), builtin.coriolis(q, dq))).max())
        worst["G"] = max(worst["G"], np.abs(np.subtract(urdf.gravity(q), builtin.gravity(q))).max())
        b = np.array(builtin.inverse_mass(q))
        worst["Minv_rel"] = max(worst["Minv_rel"], np.abs(np.array(urdf.inverse_mass(q)) - b).max() / np.abs(b).max())
        a = np.array(builtin.accel(q, dq, r))
        worst["accel_rel"] = max(worst["accel_rel"], np.abs(np.array(urdf.accel(q, dq, r)) - a).max()
                                 / max(np.abs(a).max(), 1.0))
    print("paper arm, URDF vs built-in, worst over 1000 states:", {k: f"{v:.2e}" for k, v in worst.items()})
    assert worst["M"] < 1e-12 and worst["C"] < 1e-12 and worst["G"] < 1e-12
    assert worst["Minv_rel"] < 1e-10 and worst["accel_rel"] < 1e-10


def test_the_builtin_model_through_the_interface_is_the_two_link_dynamics():
    from firmware_py.core.dynamics import ArmDynamics

    m = ArmModel(m2=0.9, l1=0.5)
    n, d = make_model("two-link", m), ArmDynamics(m)
    q, dq, r = [0.3, -1.1], [0.7, -2.0], [1.5, -0.4]
    assert n.accel(q, dq, r) == list(d.accel(*q, *dq, *r))
    assert n.bias(q, dq) == list(d.bias(*q, *dq))
    assert np.allclose(np.add(n.coriolis(q, dq), n.gravity(q)), n.bias(q, dq), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="unknown arm model 'scara'"):
        make_model("scara", None)


# --- the N-joint path on the built-in model: the two-link arithmetic, bit for bit --------------------------
def arm_raw(raw: dict, urdf: str = "urdf/paper_two_link.urdf") -> dict:
    """The N-joint scenario of a two-link scenario's raw mapping: its per-joint pairs (as the loader parsed
    them, defaults included) become joints: entries; the scalar sections are kept as written."""
    two = parse_scenario(copy.deepcopy(raw))
    c, p, ref, dg = two.controller, two.plant, two.controller.reference, two.controller.digital
    joints = [{"name": name, "kb1": c.kb1[j], "kb2": c.kb2[j], "rho": c.rho[j], "epsilon": c.epsilon[j],
               "smc_gain": c.smc_gain[j], "torque_limit": c.torque_limit[j], "ref_amp": ref.amp[j],
               "ref_omega": ref.omega[j], "ref_phase": ref.phase[j], "ref_offset": ref.offset[j],
               "gain_floor": dg.gain_floor[j], "horizon_factor": dg.horizon_factor[j], "q0": p.q0[j],
               "dq0": p.dq0[j], "drive_limit": p.torque_limit[j],
               "disturbance": [{"amp": d.amp, "omega": d.omega, "phase": d.phase} for d in p.disturbance[j]]}
              for j, name in enumerate(("alpha", "beta"))]
    out = {k: copy.deepcopy(v) for k, v in raw.items() if k in ("name", "observer", "digital", "sensors", "run")}
    out["controller"] = {k: v for k, v in (raw.get("controller") or {}).items()
                         if k not in ("kb1", "kb2", "rho", "epsilon", "smc_gain", "torque_limit")}
    for k in ("gain_floor", "horizon_factor"):
        (out.get("digital") or {}).pop(k, None)
    out.update(joints=joints, plant={"rate_hz": p.rate_hz},
               model={"urdf": str(ARM / urdf), "base": "base", "tip": "tool0", "gravity": [0, 0, -9.8]})
    return out


def _digital_eso() -> dict:
    """digital-1k with the ESO in place of the Kalman observer: implicit switching, computed torque,
    feed-forward, actuator scaling, gain floor, horizon factors, delay compensation: most branches of the law."""
    raw = yaml.safe_load((CONFIG / "digital-1k.yaml").read_text())
    raw["observer"] = {"kind": "eso", "eso_order": 2, "eso_bandwidth": 150.0, "input_term": "model"}
    raw["digital"].update(delay_compensation_s=0.0003, sample_delay_s=0.0, actuator_delay_s=0.0,
                          observer_input_delay_s=0.0005)
    raw["plausibility"] = {"enabled": False}
    return raw


@pytest.mark.parametrize("name", ["paper", "paper-printed", "digital-eso"])
def test_the_n_joint_path_on_the_builtin_model_is_bit_identical_to_the_two_link_path(name):
    from tools.sim.simulator_n import simulate_arm

    pytest.importorskip("pinocchio", reason="the N-joint loader checks the URDF with it")
    raw = _digital_eso() if name == "digital-eso" else yaml.safe_load((CONFIG / f"{name}.yaml").read_text())
    raw.setdefault("run", {})["duration_s"] = 0.5
    two = parse_scenario(raw)
    arm = parse_scenario(arm_raw(raw))
    builtin = (make_model("two-link", two.model), make_model("two-link", two.plant_model))
    a, b = simulate(two), simulate_arm(arm, arms=builtin)
    cols = [b.columns.index(c) for c in COLUMNS]
    assert a.series.shape == b.series[:, cols].shape
    assert np.array_equal(a.series, b.series[:, cols])
    assert a.barrier_hits == b.barrier_hits and a.faults == b.faults


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for i, x in enumerate(v):
                out.update(_flat(x, f"{prefix}{k}[{i}]."))
        else:
            out[prefix + k] = v
    return out


def test_sim_from_the_paper_urdf_gives_paper_yaml_metrics():
    """1 s of config/paper.yaml against its URDF twin: every metric to 1e-9. (Over the full 20 s the paper's
    explicit sign(s) at 10 kHz turns the models' 1e-16 round-off differences into other switching sequences;
    docs/arm.md gives the measured spread.)"""
    _pin()
    from tools.sim.simulator_n import simulate_arm

    a = compute_metrics(simulate(load_scenario(CONFIG / "paper.yaml").with_overrides(duration_s=1.0)))
    b = compute_metrics(simulate_arm(load_scenario(ARM / "paper-urdf.yaml").with_overrides(duration_s=1.0)))
    fa, fb = _flat(a), _flat(b)
    shared = [k for k in fa if k in fb and not k.startswith("plausibility")]
    assert len(shared) > 40
    for k in shared:
        if isinstance(fa[k], float):
            assert fb[k] == pytest.approx(fa[k], rel=1e-9, abs=1e-9), k
        else:
            assert fb[k] == fa[k], k


# --- the URDF check: one line naming what is wrong --------------------------------------------------------
LINK = ('<link name="{n}"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>'
        '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')


def _joint(name, parent, child, kind="revolute", limit=True):
    lim = '<limit lower="-3" upper="3" effort="50" velocity="5"/>' if limit else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>{lim}</joint>')


def _scenario(tmp_path, body: str, joints=("j1", "j2"), tip="l2", extra: dict | None = None):
    (tmp_path / "a.urdf").write_text(f'<robot name="t"><link name="base"/>{body}</robot>')
    raw = {"name": "t", "model": {"urdf": "a.urdf", "base": "base", "tip": tip},
           "joints": [{"name": j, "kb1": 0.1, "kb2": 0.3, "torque_limit": 20.0} for j in joints],
           "controller": {"rate_hz": 1000}, **(extra or {})}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


SERIAL = LINK.format(n="l1") + LINK.format(n="l2") + _joint("j1", "base", "l1") + _joint("j2", "l1", "l2")


@pytest.mark.parametrize("body,joints,tip,extra,expect", [
    (SERIAL, ("j1", "jx"), "l2", None, r"joints\[1\]\.name: unknown joint 'jx' \(the chain base -> l2 has j1, j2\)"),
    (SERIAL, ("j2", "j1"), "l2", None, r"joints: must be the chain's joints in order, j1, j2"),
    (SERIAL, ("j1", "j2"), "l9", None, r"model\.tip: unknown link 'l9'"),
    (SERIAL + LINK.format(n="l3") + _joint("j3", "l1", "l3"), ("j1", "j2"), "l2", None,
     r"joint 'j3' \(revolute\) branches off the chain base -> l2: not a serial chain"),
    ('<link name="l1"/>' + LINK.format(n="l2") + _joint("j1", "base", "l1") + _joint("j2", "l1", "l2"),
     ("j1", "j2"), "l2", None, r"link 'l1': missing <inertial>"),
    (SERIAL.replace('name="j2" type="revolute"', 'name="j2" type="continuous"'), ("j1", "j2"), "l2", None,
     r"joint 'j2': continuous \(no limits\)"),
    (LINK.format(n="l1") + _joint("j1", "base", "l1", "floating", False), ("j1",), "l1", None,
     r"joint 'j1': floating"),
    (LINK.format(n="l1") + _joint("j1", "base", "l1", "planar", False), ("j1",), "l1", None, r"joint 'j1': planar"),
    (SERIAL, ("j1", "j2"), "l2", {"observer": {"kind": "kalman"}}, r"observer\.kind: kalman is two-link only"),
    (SERIAL, ("j1", "j2"), "l2", {"controller": {"kb1": [0.1, 0.1]}}, r"controller\.kb1: per joint"),
    (SERIAL, ("j1", "j2"), "l2", {"plant": {"links": {"l7": {"mass": 1.2}}}}, r"plant\.links\.l7: unknown link"),
    (SERIAL, ("j1", "j2"), "l2", {"plant": {"links": {"l1": {"mas": 1.2}}}}, r"plant\.links\.l1\.mas: unknown key"),
])
def test_the_loader_refuses_an_arm_the_law_cannot_drive_in_one_line(tmp_path, body, joints, tip, extra, expect):
    _pin()
    path = _scenario(tmp_path, body, joints, tip, extra)
    with pytest.raises(ConfigError, match=expect) as e:
        load_scenario(path)
    assert "\n" not in str(e.value)


def test_joints_beyond_the_tip_are_held_and_a_prismatic_joint_is_driven(tmp_path):
    _pin()
    body = (SERIAL.replace('name="j2" type="revolute"', 'name="j2" type="prismatic"') + LINK.format(n="l3")
            + _joint("j3", "l2", "l3"))
    sc = load_scenario(_scenario(tmp_path, body))
    from tools.sim.simulator_n import models

    nominal, _ = models(sc)
    assert nominal.joint_names == ("j1", "j2") and nominal.chain.locked == ("j3",)


def test_a_link_perturbation_and_a_payload_change_the_true_arm_only():
    """mass x1.2 on link2 of the paper's arm = the built-in model with m2 x 1.2; a payload at the tip adds m2."""
    _pin()
    raw = yaml.safe_load((ARM / "paper-urdf.yaml").read_text())
    raw["model"]["urdf"] = str(PAPER_URDF)
    raw["plant"]["links"] = {"link2": {"mass": 1.2}}
    raw["plant"]["payload_kg"] = 0.3
    from tools.sim.simulator_n import models

    nominal, true = models(parse_scenario(raw))
    q, dq = [0.4, -0.9], [1.0, 0.5]
    expect_true = make_model("two-link", ArmModel(m2=0.6 * 1.2 + 0.3))
    assert np.allclose(true.mass_matrix(q), expect_true.mass_matrix(q), rtol=0, atol=1e-12)
    assert np.allclose(true.bias(q, dq), expect_true.bias(q, dq), rtol=0, atol=1e-12)
    assert np.allclose(nominal.bias(q, dq), make_model("two-link", ArmModel()).bias(q, dq), rtol=0, atol=1e-12)


def test_bsm_hil_sim_on_the_6_dof_arm_end_to_end(tmp_path):
    _pin()
    rc, out, err = run_cli("sim", "--config", str(ARM / "ur5-1k.yaml"), "--duration", "0.3", "--no-compare",
                           "--out", str(tmp_path / "o"), "--quiet")
    assert rc == 0, err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert len(m["joints"]) == 6 and m["settings"]["model"]["joints"][0] == "shoulder_pan"
    assert m["controller_faults"] == 0 and m["all_constraints_held"] is True
    with np.load(tmp_path / "o" / "timeseries.npz") as ts:  # the columnar series (CSV only with --csv)
        header = list(ts.files)
    assert header[:3] == ["t", "q1", "q2"] and "tau6" in header


def test_the_n_joint_scenario_schema_accepts_the_shipped_arms(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    from hil_contracts.scenario import scenario_json_schema

    v = jsonschema.Draft202012Validator(scenario_json_schema())
    for f in sorted(ARM.glob("*.yaml")):
        v.validate(yaml.safe_load(f.read_text()))
    bad = yaml.safe_load((ARM / "ur5-1k.yaml").read_text())
    bad["joints"][0]["kb9"] = 1
    assert any("kb9" in e.message for e in v.iter_errors(bad))
