"""The scenario of an arm of N joints from a URDF: `model: {urdf, base, tip}` and one `joints:` entry per joint.

A scenario file with a `joints:` list is this kind (hil_contracts.scenario.parse_scenario hands it here); the
two-link files are unchanged. The same strict loader rules hold: every key declared once with its check
(firmware_py.core.fields), unknown keys and bad values are one-line ConfigErrors naming the key, and the URDF is
checked before anything runs (hil_contracts.urdf_model.check_chain: unknown link, a chain that is not serial, a
missing inertia, a joint kind the law cannot drive, and here: a joint list that is not the chain's joints in
order). The controller's scalar settings (`controller`, `observer`, `digital`) are the two-link scenario's own
sections; what is per joint there (pairs) is per joint here, in `joints:`.

    model: {urdf: urdf/arm.urdf, base: base_link, tip: tool0, gravity: [0, 0, -9.81]}
    joints:
      - {name: shoulder, kb1: 0.1, kb2: 0.3, torque_limit: 150, ref_amp: 0.5, q0: 0.01, dq0: 0.5}
    plant: {rate_hz: 10000, links: {upper_arm: {mass: 1.1}}, payload_kg: 0.5}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.core.controller_n import JointParams
from firmware_py.core.fields import ANY, ListOf, Real, Section, Text, param
from firmware_py.core.params import ControllerParams, DigitalParams, ObserverParams, PlausibilityParams
from hil_contracts.arm_bus import arm_bus_schema, check_arm_bus, parse_arm_bus
from hil_contracts.scenario import (
    _TOP,
    MAX_RATE_HZ,
    RunConfig,
    SensorConfig,
    Sinusoid,
    override_controller_and_run,
)
from hil_contracts.schema import ConfigError, check_value, declared, mapping, parse_fields, section_schema
from hil_contracts.urdf_model import LinkPerturbation, UrdfError, UrdfSpec, read_chain

MAX_JOINTS = 12
VEC3 = ListOf(ANY, 3)


@dataclass(frozen=True, slots=True)
class ModelSection:
    """Which arm: a URDF file (relative to the scenario file), and the chain of it that is driven."""

    urdf: str = param(check=Text(1000), doc="the URDF file, relative to the scenario file")
    base: str = param(check=Text(200), doc="the chain's base link (fixed to the world)")
    tip: str = param(check=Text(200), doc="the chain's last link (the tool; a payload is fixed to it)")
    gravity: tuple[float, ...] = param((0.0, 0.0, -9.81), VEC3, "gravity in the base frame", "m/s^2")


@dataclass(frozen=True, slots=True)
class JointPlant:
    """One joint of the true world: its start, its drive's torque limit, its disturbance."""

    q0: float = param(0.0, Real(ge=-100.0, le=100.0), "initial position", "rad")
    dq0: float = param(0.0, Real(ge=-1e3, le=1e3), "initial velocity", "rad/s")
    drive_limit: float | None = param(None, Real(gt=0.0, le=1e5), "the drive's torque limit (default: "
                                      "torque_limit)", "N m")
    disturbance: tuple[Sinusoid, ...] = param((), ListOf(Section(Sinusoid), 32), "xi_j(t): sum of sinusoids")
    armature: float = param(0.0, Real(ge=0.0, le=1e3), "reflected rotor inertia (motor rotor x gear ratio^2), added "
                            "to M's diagonal in the nominal model and the plant alike", "kg m^2")


@dataclass(frozen=True, slots=True)
class LinkFactors:
    """The true link against the nominal one (the controller keeps the nominal URDF)."""

    mass: float = param(1.0, Real(ge=0.1, le=10.0), "mass factor")
    inertia: float = param(1.0, Real(ge=0.1, le=10.0), "rotational inertia factor")
    com: tuple[float, ...] = param((0.0, 0.0, 0.0), ListOf(Real(ge=-1.0, le=1.0), 3),
                                   "centre-of-mass offset in the link frame", "m")


@dataclass(frozen=True, slots=True)
class PlantNConfig:
    rate_hz: float = param(10000.0, Real(gt=0.0, le=MAX_RATE_HZ), "plant integration rate", "Hz")
    links: Mapping[str, LinkFactors] = param(default_factory=dict, check=None,
                                             doc="per link name: mass / inertia factors and a com offset")
    payload_kg: float = param(0.0, Real(ge=0.0, le=1000.0), "a point mass fixed to the tip", "kg")
    payload_com: tuple[float, ...] = param((0.0, 0.0, 0.0), ListOf(Real(ge=-2.0, le=2.0), 3),
                                           "where, in the tip frame", "m")
    disturbance_scale: float = param(1.0, Real(ge=0.0, le=100.0), "every disturbance amplitude x this")


# the two-link sections' per-joint (pair) fields: here they are per joint in `joints:`
_PAIR_FIELDS = ("rho", "kb1", "kb2", "epsilon", "smc_gain", "torque_limit")
_NESTED = ("model", "reference", "observer", "digital", "plausibility")
_DIGITAL_PER_JOINT = ("horizon_factor", "gain_floor")
_PLAUSIBILITY_PER_JOINT = ("max_speed", "max_accel", "residual_limit")
_SECTIONS = ("model", "joints", "controller", "observer", "digital", "plausibility", "plant", "sensors", "run", "bus")


@dataclass(frozen=True, slots=True)
class ArmScenario:
    name: str
    description: str
    model: ModelSection
    joints: tuple[JointParams, ...]
    joint_plant: tuple[JointPlant, ...]
    controller: ControllerParams
    plant: PlantNConfig
    sensors: SensorConfig
    run: RunConfig
    source: str = ""
    urdf_path: str = ""
    bus: Any = None  # hil_contracts.arm_bus.ArmBusConfig: one drive node per joint (None: no drive bus declared)

    @property
    def n(self) -> int:
        return len(self.joints)

    def nominal_spec(self) -> UrdfSpec:
        return UrdfSpec(self.urdf_path, self.model.base, self.model.tip, tuple(self.model.gravity),
                        armature=tuple(p.armature for p in self.joint_plant))

    def plant_spec(self) -> UrdfSpec:
        """The true arm: the nominal URDF with `plant.links` and the payload applied."""
        links = {k: LinkPerturbation(v.mass, v.inertia, tuple(v.com)) for k, v in self.plant.links.items()}
        return dataclasses.replace(self.nominal_spec(), links=links, payload_kg=self.plant.payload_kg,
                                   payload_com=tuple(self.plant.payload_com))

    def with_overrides(self, *, law: str | None = None, ctrl_hz: float | None = None,
                       seed: int | None = None, duration_s: float | None = None) -> ArmScenario:
        c, r = override_controller_and_run(self.controller, self.run, law, ctrl_hz, seed, duration_s)
        out = dataclasses.replace(self, controller=c, run=r)
        _cross_checks(out)
        return out


def _links(raw: Any) -> dict[str, LinkFactors]:
    sec = mapping("plant.links", raw, set(raw) if isinstance(raw, dict) else set())
    return {str(k): LinkFactors(**parse_fields(LinkFactors, f"plant.links.{k}", v)) for k, v in sec.items()}


def _joint(i: int, raw: Any) -> tuple[JointParams, JointPlant]:
    law_keys, plant_keys = set(declared(JointParams)), set(declared(JointPlant))
    sec = mapping(f"joints[{i}]", raw, law_keys | plant_keys)
    jp = JointParams(**parse_fields(JointParams, f"joints[{i}]", {k: v for k, v in sec.items() if k in law_keys}))
    pl = JointPlant(**parse_fields(JointPlant, f"joints[{i}]", {k: v for k, v in sec.items() if k in plant_keys}))
    return jp, pl


def parse_arm_scenario(raw: dict[str, Any], source: str = "") -> ArmScenario:
    """Validate an N-joint scenario (a parsed YAML mapping with `joints:`) and check its URDF."""
    raw = mapping("", raw, set(_TOP) | set(_SECTIONS))
    top = {k: check_value(t, k, raw[k]) for k, t in _TOP.items() if k in raw}
    if "model" not in raw:
        raise ConfigError("model: needs urdf, base and tip (an N-joint scenario's arm)")
    model = ModelSection(**parse_fields(ModelSection, "model", raw["model"]))
    joints_raw = raw.get("joints")
    if not isinstance(joints_raw, list) or not joints_raw:
        raise ConfigError("joints: expected a list with one entry per joint of the chain")
    if len(joints_raw) > MAX_JOINTS:
        raise ConfigError(f"joints: at most {MAX_JOINTS} joints (got {len(joints_raw)})")
    parsed = [_joint(i, x) for i, x in enumerate(joints_raw)]
    ctrl_raw = raw.get("controller") or {}
    for k in _PAIR_FIELDS:
        if isinstance(ctrl_raw, dict) and k in ctrl_raw:
            raise ConfigError(f"controller.{k}: per joint in an N-joint scenario (joints[i].{k})")
    dig_raw = raw.get("digital") or {}
    for k in _DIGITAL_PER_JOINT:
        if isinstance(dig_raw, dict) and k in dig_raw:
            raise ConfigError(f"digital.{k}: per joint in an N-joint scenario (joints[i].{k})")
    plaus_raw = raw.get("plausibility") or {}
    for k in _PLAUSIBILITY_PER_JOINT:
        if isinstance(plaus_raw, dict) and k in plaus_raw:
            raise ConfigError(f"plausibility.{k}: per joint in an N-joint scenario (joints[i].{k})")
    plausibility = PlausibilityParams(**parse_fields(PlausibilityParams, "plausibility", plaus_raw,
                                                     skip=_PLAUSIBILITY_PER_JOINT))
    observer = ObserverParams(**parse_fields(ObserverParams, "observer", raw.get("observer")))
    digital = DigitalParams(**parse_fields(DigitalParams, "digital", dig_raw, skip=_DIGITAL_PER_JOINT))
    controller = ControllerParams(observer=observer, digital=digital, plausibility=plausibility,
                                  **parse_fields(ControllerParams, "controller", ctrl_raw,
                                                 skip=_NESTED + _PAIR_FIELDS))
    plant_raw = dict(mapping("plant", raw.get("plant"), set(declared(PlantNConfig)) | {"links"}))
    links = _links(plant_raw.pop("links", None))
    plant = PlantNConfig(links=links, **parse_fields(PlantNConfig, "plant", plant_raw, skip=("links",)))
    sensors = SensorConfig(**parse_fields(SensorConfig, "sensors", raw.get("sensors")))
    run = RunConfig(**parse_fields(RunConfig, "run", raw.get("run")))
    urdf = Path(model.urdf)
    if not urdf.is_absolute():
        urdf = (Path(source).parent if source else Path.cwd()) / urdf
    sc = ArmScenario(top.get("name", Path(source).stem or "arm"), top.get("description", ""), model,
                     tuple(p[0] for p in parsed), tuple(p[1] for p in parsed), controller, plant, sensors, run,
                     source, str(urdf), parse_arm_bus(raw["bus"], len(parsed)) if "bus" in raw else None)
    _check_urdf(sc)
    _cross_checks(sc)
    return sc


def _check_urdf(sc: ArmScenario) -> None:
    try:
        root, chain = read_chain(sc.nominal_spec())
    except UrdfError as e:
        raise ConfigError(str(e)) from None
    names = tuple(j.name for j in sc.joints)
    for i, name in enumerate(names):
        if name not in chain.joints:
            raise ConfigError(f"joints[{i}].name: unknown joint {name!r} (the chain {sc.model.base} -> "
                              f"{sc.model.tip} has {', '.join(chain.joints)})")
    if names != chain.joints:
        raise ConfigError(f"joints: must be the chain's joints in order, {', '.join(chain.joints)} (got "
                          f"{', '.join(names)})")
    for name in sc.plant.links:
        if name not in chain.links:
            raise ConfigError(f"plant.links.{name}: unknown link (links: {', '.join(chain.links)})")
    for i, (jp, pl) in enumerate(zip(sc.joints, sc.joint_plant, strict=True)):
        lo, hi, eff = chain.lower[i], chain.upper[i], chain.effort[i]
        if lo is not None and hi is not None and not lo <= pl.q0 <= hi:
            raise ConfigError(f"joints[{i}].q0: {pl.q0:g} is outside the URDF limits [{lo:g}, {hi:g}] of {jp.name}")
        if eff is not None and eff > 0.0 and jp.torque_limit > eff:
            raise ConfigError(f"joints[{i}].torque_limit: {jp.torque_limit:g} N m exceeds the URDF effort limit "
                              f"{eff:g} of {jp.name}")


def _cross_checks(sc: ArmScenario) -> None:
    c, o, s = sc.controller, sc.controller.observer, sc.sensors
    if o.kind == "kalman":
        raise ConfigError("observer.kind: kalman is two-link only (its in-flight timeline); use eso or "
                          "super_twisting")
    if o.x2_init is not None:
        raise ConfigError("observer.x2_init: not in an N-joint scenario (the observer starts at q*'(t0))")
    if not o.lambda2_min <= o.lambda2_init <= o.lambda2_max:
        raise ConfigError("observer.lambda2_init: must lie in [lambda2_min, lambda2_max]")
    if s.jitter_s >= 1.0 / c.rate_hz:
        raise ConfigError(f"sensors.jitter_s: must be shorter than the control period {1.0 / c.rate_hz:g} s")
    if c.rate_hz > sc.plant.rate_hz:
        raise ConfigError(f"controller.rate_hz: must not exceed plant.rate_hz {sc.plant.rate_hz:g} "
                          f"(got {c.rate_hz:g})")
    if sc.bus is not None:  # a declared drive bus: its cycle must fit it (also after --ctrl-hz)
        check_arm_bus(sc.bus, tuple(jp.torque_limit for jp in sc.joints), c.rate_hz)


def arm_schema() -> dict[str, Any]:
    """The N-joint scenario's JSON Schema fragments: `model` (URDF) and `joints` (law and plant keys merged)."""
    joint = section_schema(JointParams)
    plant_j = section_schema(JointPlant)
    joint["properties"].update(plant_j["properties"])
    plant = section_schema(PlantNConfig, skip=("links",))
    plant["properties"]["links"] = {"type": "object", "additionalProperties": section_schema(LinkFactors),
                                    "description": "per link name: mass / inertia factors and a com offset"}
    return {"model": section_schema(ModelSection), "joints": {"type": "array", "items": joint,
                                                              "minItems": 1, "maxItems": MAX_JOINTS},
            "plant": plant, "bus": arm_bus_schema(),
            "plausibility": section_schema(PlausibilityParams, skip=_PLAUSIBILITY_PER_JOINT)}
