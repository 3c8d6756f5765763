"""Typed parameters of the emulated plant and its sensors: plain frozen data."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from plant_emulator.plant import Sinusoid


@dataclass(frozen=True, slots=True)
class PlantConfig:
    rate_hz: float = 10000.0
    perturb: Mapping[str, float] = field(default_factory=dict)  # multiplicative, plant only
    q0: tuple[float, float] = (0.0, 0.0)
    dq0: tuple[float, float] = (0.0, 0.0)
    torque_limit: tuple[float, float] = (50.0, 50.0)
    disturbance: tuple[tuple[Sinusoid, ...], tuple[Sinusoid, ...]] = ((), ())


@dataclass(frozen=True, slots=True)
class SensorConfig:
    encoder_cpr: int = 1 << 24
    delay_up_s: float = 0.0
    delay_down_s: float = 0.0
    jitter_s: float = 0.0
