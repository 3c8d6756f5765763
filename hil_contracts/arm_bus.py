"""The drive bus of an N-joint scenario: one drive node per joint (ODrive, CiA 402), and its load before a run.

    bus: {profile: cia402, node_ids: [2, 3, 4, 5, 6, 7], bitrate_bps: 1000000}

Why a section of its own beside the two-link `bus:` (hil_contracts.scenario.BusProfileConfig): there, the
per-axis settings are pairs; here they are lists of one entry per joint (node_ids, gear_ratio, direction;
empty: node ids 2, 3, ... in joint order, gear 1, direction +1). Every scalar setting is the two-link section's
own declaration (taken from BusProfileConfig, not written again), so the two cannot drift apart. The load check
is the two-link one (hil_contracts.scenario.bus_load_refusal over can_dbc.bus_load) for N axes, at load time:
a scenario that declares a drive bus runs only over it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from firmware_py.core.fields import ListOf, Real, param
from hil_contracts.scenario import _NODE_ID, BusProfileConfig, _direction, bus_load_refusal, drive_bus_checks
from hil_contracts.schema import ConfigError, parse_fields, section_schema

_PER_AXIS = ("node_ids", "gear_ratio", "direction", "absolute_position_rad")
MAX_AXES = 12
_LISTS = (
    ("node_ids", tuple[int, ...],
     param((), ListOf(_NODE_ID, MAX_AXES), "one drive node per joint, in joint order (empty: 2, 3, ...)")),
    ("gear_ratio", tuple[float, ...],
     param((), ListOf(Real(gt=0.0, le=1e4), MAX_AXES), "motor rev per joint rev, per joint (empty: 1)")),
    ("direction", tuple[float, ...],
     param((), ListOf(Real(ge=-1.0, le=1.0), MAX_AXES), "+1 or -1 per joint: motor sense (empty: +1)")),
)
_SHARED = tuple((f.name, f.type, dataclasses.field(default=f.default, metadata=f.metadata))
                for f in dataclasses.fields(BusProfileConfig) if f.name not in _PER_AXIS)

ArmBusConfig = dataclasses.make_dataclass("ArmBusConfig", (*_SHARED, *_LISTS), frozen=True, slots=True)
ArmBusConfig.__doc__ = "The drive bus of an N-joint scenario (hil_contracts.arm_bus)."
ArmBusConfig.__module__ = __name__


def parse_arm_bus(raw: Any, n: int) -> Any:
    """The `bus:` section of an N-joint scenario, its per-joint lists resolved to n entries; every problem one
    line naming the key."""
    b = ArmBusConfig(**parse_fields(ArmBusConfig, "bus", raw))
    ids = b.node_ids or tuple(range(2, 2 + n))
    gear = b.gear_ratio or (1.0,) * n
    sense = b.direction or (1.0,) * n
    for key, v in (("node_ids", ids), ("gear_ratio", gear), ("direction", sense)):
        if len(v) != n:
            raise ConfigError(f"bus.{key}: one entry per joint, {n} (got {len(v)})")
    if len(set(ids)) != n:
        raise ConfigError(f"bus.node_ids: every joint needs its own node id (got {list(ids)})")
    for i, d in enumerate(sense):
        try:
            _direction(d)
        except ValueError as e:
            raise ConfigError(f"bus.direction[{i}]: {e}") from None
    return dataclasses.replace(b, node_ids=ids, gear_ratio=gear, direction=sense)


def check_arm_bus(b: Any, lim: tuple[float, ...], rate_hz: float) -> None:
    """What the profile's frames can address and carry for each joint's torque limit `lim` (the two-link checks,
    per joint), then the cycle of its axes at rate_hz must fit the bus (one line with the load and the ways out)."""
    drive_bus_checks(b, lim)
    why = bus_load_refusal(b, len(lim), rate_hz)
    if why is not None:
        raise ConfigError(why)


def arm_bus_schema() -> dict:
    return section_schema(ArmBusConfig)
