"""The bus torque LSB (1 mN m) as arithmetic: decode(encode(tau)) without the frame, the one definition.

Why a module of its own: it is compiled with the control core (firmware_py.core.implementation), so that the
in-process simulator's loop calls it natively twice a tick, not as a call into the interpreted codec (with the
other loop cuts of issue 25 item 4: the loop 0.87-0.90x of its CPU before, docs/benchmarks.md).
can_dbc.codec.quantize_torque is this function for any number a caller passes.
"""

from __future__ import annotations


def quantize_torque(tau: float) -> float:
    """Exactly decode(encode(tau)): round half to even to the 0.001 N m LSB, saturated to +-32.767 N m; NaN raises
    ValueError (a torque that cannot be sent)."""
    r = tau / 0.001
    if r >= 32767.0:
        return 32767 * 0.001
    if r <= -32767.0:
        return -32767 * 0.001
    return round(r) * 0.001
