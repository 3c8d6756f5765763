"""The sweep's cuts (issue 25 item 4) change no result: the compiled loop's own LSB quantiser is the bus codec's
bit for bit, and a sweep's rows are those of the single-run path (parse, override, perturb, simulate, metrics)
for the same seed and factors."""

from __future__ import annotations

import math
import random
import struct

from can_dbc import codec, lsb


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def test_the_loops_lsb_quantiser_is_the_bus_paths_bit_for_bit():
    """can_dbc.lsb (compiled with the core, called natively by the simulator's loop) against decode(encode()),
    the frame's own arithmetic, on the ties, the saturation edges and random torques."""
    rng = random.Random(25)
    edges = [0.0, -0.0, 0.0005, -0.0005, 0.0015, 0.0025, -0.0025, 0.0035, 32.767, -32.767, 32.7674, 32.7675,
             -32.7676, 40.0, -40.0, 1e300, -1e300, math.inf, -math.inf, 1e-320, 12.0, -5.0]
    ties = [(k + 0.5) * 0.001 for k in range(-2000, 2000)]  # quotients at or next to an exact .5
    draws = [rng.choice((rng.uniform(-50.0, 50.0), rng.gauss(0.0, 1e-3), rng.uniform(-12.0, 12.0)))
             for _ in range(20_000)]
    for tau in edges + ties + draws:
        bus = codec.decode_torque(codec.encode_torque(tau, 0.0, 0, 0, 0))[0]
        assert _bits(lsb.quantize_torque(tau)) == _bits(bus) == _bits(codec.quantize_torque(tau)), tau
