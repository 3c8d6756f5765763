"""Sensor and transport models of the emulated drive: encoder counts, sampling instants.

What is modelled (all seeded, deterministic for a given seed):
- encoder quantisation: q -> round(q / (2 pi) * counts_per_rev) counts;
- sampling jitter: the encoder sample for control tick m is taken at
  m*T - delay_up - j_m with j_m ~ U[0, jitter_max], so it reaches the controller just in
  time for tick m after the upstream transport delay;
- transport delay downstream: a torque computed at tick m acts from m*T + delay_down.
Torque LSB quantisation is the bus codec's (can_dbc); saturation is the drive's (ArmPlant).
"""

from __future__ import annotations

import math
import random

TWO_PI = 2.0 * math.pi


class Encoder:
    """Absolute multi-turn encoder with `counts_per_rev` counts per revolution."""

    __slots__ = ("cpr", "rad_per_count", "counts_per_rad")

    def __init__(self, counts_per_rev: int) -> None:
        self.cpr = int(counts_per_rev)
        self.rad_per_count = TWO_PI / self.cpr
        self.counts_per_rad = self.cpr / TWO_PI

    def to_counts(self, q: float) -> int:
        return round(q * self.counts_per_rad)

    def to_rad(self, counts: int) -> float:
        return counts * self.rad_per_count


class SampleSchedule:
    """Instants at which the encoder is sampled for each control tick (monotonic in m)."""

    __slots__ = ("period", "delay_up", "jitter_max", "_rng")

    def __init__(self, period: float, delay_up: float, jitter_max: float, seed: int) -> None:
        if jitter_max >= period:
            raise ValueError("sampling jitter must be shorter than the control period")
        self.period = period
        self.delay_up = delay_up
        self.jitter_max = jitter_max
        self._rng = random.Random(f"bsm-hil/jitter/{seed}")

    def next_jitter(self) -> float:
        """The next sample's jitter j_m in [0, jitter_max] (draws from the seeded stream)."""
        # random.Random.uniform(0.0, jitter_max)'s own formula, written out: that method is interpreted, and the
        # compiled loop called it once a tick (the same draws, bit for bit)
        return 0.0 + (self.jitter_max - 0.0) * self._rng.random() if self.jitter_max > 0.0 else 0.0

    def sample_time(self, m: int) -> float:
        """Call with m = 0, 1, 2, ... in order: each call draws the next jitter value."""
        return m * self.period - self.delay_up - self.next_jitter()
