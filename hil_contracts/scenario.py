"""The scenario: one YAML file that both processes and every tool read, validated before anything runs.

The controller's sections (`controller`, `model`, `reference`, `observer`, `digital`, `plausibility`)
are the control core's own structs (firmware_py.core.params); the world's (`plant`, `sensors`) and the
run's (`run`, `bus`) are declared here. Every field carries its check (firmware_py.core.fields);
`hil_contracts.schema` turns that into validation, one-line errors and `bsm-hil schema`.
Cross-field rules that no single field can state live in `_cross_checks`, each naming the field at fault.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from can_dbc import bus_load, codec
from firmware_py.core.fields import (
    NONNEG,
    Custom,
    Factors,
    Int,
    ListOf,
    Maybe,
    OneOf,
    Pair,
    Real,
    Section,
    Text,
    param,
)
from firmware_py.core.model import ArmModel
from firmware_py.core.params import (
    PAIR_ANY,
    PAIR_POS,
    ControllerParams,
    DigitalParams,
    Law,
    ObserverParams,
    PlausibilityParams,
    ReferenceParams,
)
from hil_contracts.injection_spec import InjectionError
from hil_contracts.injection_spec import parse as parse_injection
from hil_contracts.schema import (
    ConfigError,
    check_value,
    mapping,
    parse_fields,
    parse_yaml_text,
    read_yaml,
    section_schema,
)

MAX_DURATION_S = 3600.0   # the logs are preallocated for the run: an hour at 1 kHz is ~0.5 GB of tick rows
MAX_RATE_HZ = 100_000.0


@dataclass(frozen=True, slots=True)
class Sinusoid:
    """One term amp * sin(omega t + phase) of the disturbance xi(t)."""

    amp: float = param(check=Real(ge=-1e4, le=1e4), doc="amplitude", unit="N m")
    omega: float = param(check=Real(ge=-1e5, le=1e5), doc="angular frequency", unit="rad/s")
    phase: float = param(0.0, Real(ge=-1e3, le=1e3), "phase", "rad")


@dataclass(frozen=True, slots=True)
class Disturbances:
    joint1: tuple[Sinusoid, ...] = param((), ListOf(Section(Sinusoid), 32), "xi_1(t): sum of sinusoids")
    joint2: tuple[Sinusoid, ...] = param((), ListOf(Section(Sinusoid), 32), "xi_2(t): sum of sinusoids")


def _disturbance(d: Disturbances) -> tuple[tuple[Sinusoid, ...], tuple[Sinusoid, ...]]:
    return (d.joint1, d.joint2)


@dataclass(frozen=True, slots=True)
class PlantConfig:
    """The emulated arm: its integration rate, start, actuator limits and disturbance (the true world)."""

    rate_hz: float = param(10000.0, Real(gt=0.0, le=MAX_RATE_HZ), "plant integration rate", "Hz")
    perturb: Mapping[str, float] = param(default_factory=dict,
                                         check=Factors(("m1", "m2", "l1", "l2", "g"), Real(ge=0.1, le=10.0)),
                                         doc="multiplicative factors on the true plant only (the controller "
                                             "keeps the nominal model)")
    q0: tuple[float, float] = param((0.0, 0.0), Pair(Real(ge=-100.0, le=100.0)), "initial joint positions", "rad")
    dq0: tuple[float, float] = param((0.0, 0.0), Pair(Real(ge=-1e3, le=1e3)), "initial joint velocities", "rad/s")
    torque_limit: tuple[float, float] = param((50.0, 50.0), PAIR_POS, "the actuators' torque limits", "N m")
    disturbance: tuple[tuple[Sinusoid, ...], tuple[Sinusoid, ...]] = param(
        ((), ()), Custom(_disturbance, {}, Section(Disturbances)), "xi(t) per joint")


@dataclass(frozen=True, slots=True)
class SensorConfig:
    encoder_cpr: int = param(1 << 24, Int(16, 1 << 30), "encoder counts per revolution")
    delay_up_s: float = param(0.0, Real(ge=0.0, le=0.1), "sample -> encoder frame on the bus", "s")
    delay_down_s: float = param(0.0, Real(ge=0.0, le=0.1), "torque frame received -> torque applied", "s")
    jitter_s: float = param(0.0, NONNEG, "sampling instant jitter, uniform in [0, jitter_s]", "s")


def _injection(v: str) -> str:
    try:
        parse_injection(v)
    except InjectionError as e:
        raise ValueError(str(e).removeprefix("--inject ")) from None
    return v


@dataclass(frozen=True, slots=True)
class RunConfig:
    duration_s: float = param(20.0, Real(gt=0.0, le=MAX_DURATION_S), "length of the run", "s")
    seed: int = param(0, Int(0, 2**63 - 1), "seed of the jitter and of random injections")
    inject: tuple[str, ...] = param((), ListOf(Custom(_injection, {}, Text(200)), 64),
                                    "fault injection specs such as 'drop-burst@0.8:n=3' (bsm-hil run)")


class BusProfile(StrEnum):
    BSM_HIL = "bsm-hil"
    ODRIVE_CANSIMPLE = "odrive-cansimple"
    CIA402 = "cia402"


ODRIVE_RESERVED_NODES = (0, 1)  # ids 0x000-0x03F: the launcher's E-stop 0x010 and Enable 0x020 live there
# physical ranges of a joint drive: gearboxes run from a 1:100 overdrive to 1:10000 (multi-stage harmonic); a motor's
# rated torque from 1 mN m; the cross-checks (_bus_checks) add what the bus's integer fields can carry
GEAR_MIN, GEAR_MAX = 0.01, 10_000.0
RATED_MIN_NM = 1e-3
TORQUE_STEPS_MIN = 100  # cia402: the controller's torque limit spans at least this many per-mille steps


def _node_id(n: int) -> int:
    if n == 0:
        raise ValueError("node id 0 addresses every node (CANopen NMT broadcast; ODrive: reserved): not a drive's id")
    return n


# the field takes a CANopen node id (1..127; 0 addresses every node); each profile narrows it in _bus_checks:
# ODrive CANSimple 2..62 (6 bits, 63 = 0x3F broadcast, 0 and 1 reserved), CiA 402 1..126 (127 is this controller's)
_NODE_ID = Custom(_node_id, {"not": {"enum": [0]}}, Int(0, 127))
ODRIVE_NODE_MAX = 62


def _node_ids(ids: tuple[int, int]) -> tuple[int, int]:
    if ids[0] == ids[1]:
        raise ValueError(f"the two axes need different node ids (got {ids[0]} twice)")
    return ids


def _direction(v: float) -> float:
    if v not in (1.0, -1.0):
        raise ValueError(f"must be 1 or -1 (got {v:g})")
    return v


@dataclass(frozen=True, slots=True)
class BusProfileConfig:
    """Which protocol the controller and the emulator speak (docs/deploy.md)."""

    profile: BusProfile = param(BusProfile.BSM_HIL, OneOf(BusProfile), "the protocol on the bus")
    node_ids: tuple[int, int] = param((2, 3), Custom(_node_ids, {}, Pair(_NODE_ID)),
                                      "odrive-cansimple: one axis per joint")
    gear_ratio: tuple[float, float] = param((1.0, 1.0), Pair(Real(ge=GEAR_MIN, le=GEAR_MAX)), "motor rev per joint "
                                            "rev (a gearbox's physical range)")
    direction: tuple[float, float] = param((1.0, 1.0), Pair(Custom(_direction, {"enum": [1, -1]}, Real())),
                                           "+1 or -1: motor sense relative to the joint")
    heartbeat_hz: float = param(10.0, Real(gt=0.0, le=1000.0), "the drive's heartbeat rate (emulator)", "Hz")
    watchdog_s: float = param(0.02, Real(gt=0.0, le=10.0), "the drive's axis watchdog timeout (emulator)", "s")
    startup_timeout_s: float = param(1.0, Real(gt=0.0, le=60.0), "heartbeats must show closed loop within this", "s")
    absolute_position_rad: tuple[float, float] | None = param(
        None, Maybe(PAIR_ANY), "odrive-cansimple: joint angles told to the drives by Set_Absolute_Position at "
        "start-up, before closed loop (null: not sent; docs/deploy.md)", "rad")
    encoder_increments: int = param(1 << 17, Int(16, 1 << 24), "cia402: position actual increments per motor rev "
                                    "(0x608F)")
    rated_torque_nm: float = param(1.0, Real(ge=RATED_MIN_NM, le=1000.0), "cia402: motor rated torque 0x6076 "
                                   "(target torque is per mille of it)", "N m")
    sync_loss_cycles: int = param(3, Int(1, 100), "cia402: the drive faults after this many cycle periods "
                                  "without SYNC")
    bitrate_bps: float = param(1e6, Real(ge=1e4, le=1e6), "the CAN bus' (nominal) bit rate: the cycle's worst-case "
                               "load must fit it (can_dbc.bus_load)", "bit/s")
    data_bitrate_bps: float | None = param(None, Maybe(Real(ge=1e4, le=1.2e7)), "CAN FD's data phase bit rate "
                                           "(null: classic CAN; bsm-hil profile only)", "bit/s")


# the YAML's top-level sections and the struct each one is
_CONTROLLER_SECTIONS = {"model": ArmModel, "reference": ReferenceParams, "observer": ObserverParams,
                        "digital": DigitalParams, "plausibility": PlausibilityParams}
_SECTIONS = {"controller": ControllerParams, **_CONTROLLER_SECTIONS, "plant": PlantConfig, "sensors": SensorConfig,
             "run": RunConfig, "bus": BusProfileConfig}
_TOP = {"name": Text(200), "description": Text(2000)}


def override_controller_and_run(c: Any, r: Any, law: str | None, ctrl_hz: float | None, seed: int | None,
                                duration_s: float | None) -> tuple[Any, Any]:
    """The command line's --law, --ctrl-hz, --seed and --duration applied to a scenario's controller and run
    sections, each checked by its field's own declaration (the error names the option); two-link and N-joint."""
    declared = {f.name: f.metadata["check"] for f in dataclasses.fields(ControllerParams) if "check" in f.metadata}
    run_checks = {f.name: f.metadata["check"] for f in dataclasses.fields(RunConfig)}
    if law is not None:
        c = dataclasses.replace(c, law=check_value(declared["law"], "--law", law))
    if ctrl_hz is not None:
        c = dataclasses.replace(c, rate_hz=check_value(declared["rate_hz"], "--ctrl-hz", ctrl_hz))
    if seed is not None:
        r = dataclasses.replace(r, seed=check_value(run_checks["seed"], "--seed", seed))
    if duration_s is not None:
        r = dataclasses.replace(r, duration_s=check_value(run_checks["duration_s"], "--duration", duration_s))
    return c, r

@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str
    model: ArmModel
    plant: PlantConfig
    sensors: SensorConfig
    controller: ControllerParams
    run: RunConfig
    source: str = ""
    bus: BusProfileConfig = BusProfileConfig()

    @property
    def plant_model(self) -> ArmModel:
        """The true plant: the nominal model with `plant.perturb` factors applied."""
        scaled = {k: getattr(self.model, k) * f for k, f in self.plant.perturb.items()}
        return dataclasses.replace(self.model, **scaled)

    def with_overrides(self, *, law: str | None = None, ctrl_hz: float | None = None,
                       seed: int | None = None, duration_s: float | None = None) -> Scenario:
        """Command-line overrides, validated like the file (their errors name the option)."""
        c, r = override_controller_and_run(self.controller, self.run, law, ctrl_hz, seed, duration_s)
        out = dataclasses.replace(self, controller=c, run=r)
        _cross_checks(out)
        return out


def parse_scenario(raw: Any, source: str = "") -> Scenario:
    """Validate a parsed YAML document and build the scenario."""
    if raw is None:
        raise ConfigError(f"{source or 'config'}: empty scenario (write at least `name:`; defaults are not a run)")
    if isinstance(raw, dict) and "joints" in raw:  # an arm of N joints from a URDF (docs/arm.md)
        from hil_contracts.arm_scenario import parse_arm_scenario

        return parse_arm_scenario(raw, source)  # type: ignore[return-value]
    raw = mapping("", raw, set(_TOP) | set(_SECTIONS))
    top = {k: check_value(t, k, raw[k]) for k, t in _TOP.items() if k in raw}
    name = top.get("name", Path(source).stem or "scenario")
    parts = {k: raw.get(k) for k in _SECTIONS}
    sec = {k: cls(**parse_fields(cls, k, parts[k])) for k, cls in _SECTIONS.items() if k != "controller"}
    controller = ControllerParams(**{k: sec[k] for k in _CONTROLLER_SECTIONS},
                                  **parse_fields(ControllerParams, "controller", parts["controller"],
                                                 skip=tuple(_CONTROLLER_SECTIONS)))
    sc = Scenario(name, top.get("description", ""), sec["model"], sec["plant"], sec["sensors"], controller,
                  sec["run"], source, sec["bus"])
    _cross_checks(sc)
    return sc


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every problem is a one-line ConfigError."""
    return parse_scenario(read_yaml(path), str(path))


def scenario_from_text(text: str, source: str) -> Scenario:
    """Validate a scenario given as its YAML text (what a sweep sends to its workers instead of a path)."""
    return parse_scenario(parse_yaml_text(text, source), source)


def bus_load_refusal(bus: BusProfileConfig, n_axes: int, rate_hz: float) -> str | None:
    """The one-line refusal of a cycle that does not fit its bus (can_dbc.bus_load), else None. Also refused: CAN
    FD on a classic-CAN profile, a data phase slower than the nominal rate."""
    if bus.data_bitrate_bps is not None:
        if bus.profile not in bus_load.FD_PROFILES:
            return (f"bus.data_bitrate_bps: CAN FD is not for the {bus.profile} profile (a classic CAN protocol; "
                    f"CAN FD: {', '.join(bus_load.FD_PROFILES)})")
        if bus.data_bitrate_bps < bus.bitrate_bps:
            return (f"bus.data_bitrate_bps: must be >= bus.bitrate_bps {bus.bitrate_bps:g} "
                    f"(got {bus.data_bitrate_bps:g})")
    return bus_load.compute(str(bus.profile), n_axes, rate_hz, bus.bitrate_bps, bus.data_bitrate_bps,
                            bus.heartbeat_hz).refusal()


def _cross_checks(sc: Scenario) -> None:
    c, o, s = sc.controller, sc.controller.observer, sc.sensors
    if not o.lambda2_min <= o.lambda2_init <= o.lambda2_max:
        raise ConfigError("observer.lambda2_init: must lie in [lambda2_min, lambda2_max] "
                          f"(got {o.lambda2_init:g} not in [{o.lambda2_min:g}, {o.lambda2_max:g}])")
    if o.eso_order == 3 and o.kind != "kalman":
        raise ConfigError("observer.eso_order: 3 needs observer.kind kalman")
    for j in range(2):
        if c.torque_limit[j] > codec.TORQUE_MAX:
            raise ConfigError(f"controller.torque_limit[{j}]: must be <= {codec.TORQUE_MAX:g} N m, the bus range "
                              f"(got {c.torque_limit[j]:g})")
    period = 1.0 / c.rate_hz
    if sc.run.duration_s < period:  # no tick would run: a verdict on it would judge nothing
        raise ConfigError(f"run.duration_s (--duration): {sc.run.duration_s:g} s is shorter than one control period "
                          f"{period:g} s at {c.rate_hz:g} Hz: no tick would run")
    if s.jitter_s >= period:
        raise ConfigError(f"sensors.jitter_s: must be shorter than the control period {period:g} s "
                          f"(got {s.jitter_s:g})")
    pl = c.plausibility
    if pl.enabled and pl.sample_jitter_s < s.jitter_s:
        raise ConfigError(f"plausibility.sample_jitter_s: must cover sensors.jitter_s {s.jitter_s:g} s "
                          f"(got {pl.sample_jitter_s:g})")
    if pl.enabled and pl.max_implausible > pl.window:
        raise ConfigError(f"plausibility.max_implausible: must not exceed plausibility.window {pl.window} "
                          f"(got {pl.max_implausible})")
    if c.rate_hz > sc.plant.rate_hz:
        raise ConfigError(f"controller.rate_hz: must not exceed plant.rate_hz {sc.plant.rate_hz:g} "
                          f"(got {c.rate_hz:g})")
    _bus_checks(sc)
    # a drive bus is checked here, before anything: its scenarios run only over it. The bsm-hil profile's
    # scenarios also serve the sim at any rate, so its load is checked before a realtime run (tools/hil/launcher)
    if sc.bus.profile != BusProfile.BSM_HIL or sc.bus.data_bitrate_bps is not None:
        why = bus_load_refusal(sc.bus, 2, c.rate_hz)
        if why is not None:
            raise ConfigError(why)
    if c.law is Law.BSM and c.rate_hz * sc.run.duration_s > 3.6e7:
        raise ConfigError(f"run.duration_s: {sc.run.duration_s:g} s at {c.rate_hz:g} Hz is more than 3.6e7 ticks, "
                          "the most one run logs")


def _bus_checks(sc: Scenario) -> None:
    drive_bus_checks(sc.bus, tuple(sc.controller.torque_limit))


def drive_bus_checks(b: Any, lim: tuple[float, ...]) -> None:
    """What the chosen profile's frames can address and carry: node ids per protocol, and (CiA 402) that each
    joint's torque limit `lim[j]` fits the int16 per-mille target torque 0x6071 with a usable resolution. `b`: the
    two-link bus section or an N-joint one (hil_contracts.arm_bus), one node per joint."""
    if b.profile == BusProfile.ODRIVE_CANSIMPLE:
        for j, n in enumerate(b.node_ids):
            if n in ODRIVE_RESERVED_NODES or n > ODRIVE_NODE_MAX:
                raise ConfigError(f"bus.node_ids[{j}]: must be in [2, {ODRIVE_NODE_MAX}] for odrive-cansimple (6 bits, "
                                  f"63 = broadcast; 0 and 1: ids 0x000-0x03F hold the launcher's Enable 0x020 and "
                                  f"E-stop 0x010) (got {n})")
    if b.profile != BusProfile.CIA402:
        return
    from can_dbc.cia402 import MASTER_ID

    for j, n in enumerate(b.node_ids):
        if n == MASTER_ID:
            raise ConfigError(f"bus.node_ids[{j}]: {n} is this controller's own CANopen node id (the master's "
                              f"heartbeat 0x{0x700 + MASTER_ID:03X}); a drive takes 1..{MASTER_ID - 1}")
    for j in range(len(b.node_ids)):
        per_permille = b.rated_torque_nm * b.gear_ratio[j] / 1000.0  # joint N m per 0x6071 step
        if lim[j] / per_permille > 32767:
            raise ConfigError(f"bus.rated_torque_nm: {b.rated_torque_nm:g} N m x gear {b.gear_ratio[j]:g} puts joint "
                              f"{j + 1}'s torque limit {lim[j]:g} N m at {lim[j] / per_permille:.3g} per mille, beyond "
                              "the int16 target torque 0x6071 (32767)")
        if lim[j] / per_permille < TORQUE_STEPS_MIN:
            raise ConfigError(f"bus.gear_ratio[{j}]: {b.gear_ratio[j]:g} x rated torque {b.rated_torque_nm:g} N m "
                              f"makes one per-mille step of 0x6071 {per_permille:.3g} N m at the joint: joint "
                              f"{j + 1}'s torque limit {lim[j]:g} N m would be {lim[j] / per_permille:.3g} steps "
                              f"(needs >= {TORQUE_STEPS_MIN})")
        if b.gear_ratio[j] * b.encoder_increments > 2**31 - 1:
            raise ConfigError(f"bus.gear_ratio[{j}]: {b.gear_ratio[j]:g} x {b.encoder_increments} increments per motor "
                              "rev overflows the int32 position actual 0x6064 within one joint rev")


def scenario_json_schema() -> dict:
    """The JSON Schema of a scenario file (draft 2020-12), derived from the field declarations."""
    props: dict[str, Any] = {k: {"type": "string", "maxLength": t.max_len} for k, t in _TOP.items()}
    for k, cls in _SECTIONS.items():
        props[k] = section_schema(cls, skip=tuple(_CONTROLLER_SECTIONS) if k == "controller" else ())
    from hil_contracts.arm_scenario import arm_schema  # the N-joint scenario's sections (docs/arm.md)

    for k, s in arm_schema().items():
        props[k] = {"anyOf": [props[k], s]} if k in props else s
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "bsm-hil scenario",
            "type": "object", "additionalProperties": False, "properties": props}


def shipped_scenario(name: str) -> Path:
    """A scenario shipped with the package (the checkout's config/, installed as hil_contracts.scenarios), so
    that an installed `bsm-hil` finds its default without a checkout."""
    checkout = Path(__file__).resolve().parent.parent / "config"
    if (checkout / name).is_file():   # a checkout (also an editable install): config/ beside the packages
        return checkout / name
    from importlib.resources import files

    try:
        return Path(str(files("hil_contracts.scenarios") / name))
    except ModuleNotFoundError:
        return checkout / name   # neither: the caller's load reports the missing file in one line
