"""The frame arithmetic on the controller's tick: the CRC-8 of every frame, the torque frame it sends and the
encoder frame it receives, one definition each (can_dbc.codec calls these too).

Why a module of its own: it is compiled with the control core (firmware_py.core.implementation), so that the tick's
decode and encode are C (measured interpreted: ~1 us each a frame on a quiet host, 2 us under load, and the
interpreter's unrolled CRC dominated both). The codec itself stays interpreted: compiled `int` parameters refuse
the numpy integers its callers may pass, so its public functions coerce and call these (as with can_dbc.lsb).
"""

from __future__ import annotations

import struct
from typing import Any, Final

CRC_INIT: Final = 0xFF
CRC_XOROUT: Final = 0xFF
OK: Final = 0           # codec.FrameError's values, as plain ints
BAD_LENGTH: Final = 1
BAD_CRC: Final = 2


def make_crc_table() -> tuple[int, ...]:
    """CRC-8/SAE-J1850's table (poly 0x1D, MSB first)."""
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


CRC_TABLE: Final = make_crc_table()
_BYTE: Final = tuple(bytes((i,)) for i in range(256))
_PACK_TORQUE = struct.Struct("<hhBBB").pack  # Torque1, Torque2, Counter, EncoderEcho, Flags
_UNPACK_ENCODER = struct.Struct("<Q").unpack_from


def crc_seed(frame_id: int) -> int:
    """CRC register after the 2-byte little-endian ID, so frames only pay for their 7 data bytes."""
    if not 0 <= frame_id <= 0x7FF:
        raise ValueError(f"frame id {frame_id!r} is not an 11-bit identifier")
    t = CRC_TABLE
    return t[t[CRC_INIT ^ (frame_id & 0xFF)] ^ (frame_id >> 8)]


def crc7(d: Any, s: int) -> int:
    """The frame CRC over bytes 0..6 of `d` (any bytes-like) from seed `s`, unrolled."""
    t = CRC_TABLE
    return t[t[t[t[t[t[t[s ^ d[0]] ^ d[1]] ^ d[2]] ^ d[3]] ^ d[4]] ^ d[5]] ^ d[6]] ^ CRC_XOROUT


def torque_frame(tau1: float, tau2: float, counter: int, echo: int, flags: int, seed: int) -> bytes:
    """Torque frame (0x110; `seed` its crc_seed). Torques rounded half-even to 0.001 N.m and saturated to
    +-32.767 N.m; NaN raises ValueError (the controller faults NONFINITE before it encodes)."""
    r1 = tau1 / 0.001
    r2 = tau2 / 0.001
    # Saturate before round(): an inf never reaches round(); NaN fails both tests and round raises.
    raw1 = 32767 if r1 >= 32767.0 else -32767 if r1 <= -32767.0 else round(r1)
    raw2 = 32767 if r2 >= 32767.0 else -32767 if r2 <= -32767.0 else round(r2)
    p: bytes = _PACK_TORQUE(raw1, raw2, counter & 0xFF, echo & 0xFF, flags)
    return p + _BYTE[crc7(p, seed)]


def encoder_values(data: Any, seed: int) -> tuple[int, tuple[int, int, int] | None]:
    """Encoder frame (0x100; `seed` its crc_seed) -> (OK, (counts1, counts2, sample_counter)), or (BAD_LENGTH or
    BAD_CRC, None). Never raises for bytes-like input: the length first, so the CRC's indexing cannot fail."""
    if len(data) != 8:
        return BAD_LENGTH, None
    if crc7(data, seed) != data[7]:
        return BAD_CRC, None
    v: int = _UNPACK_ENCODER(data)[0]
    # Sign-extend each 24-bit field: (x ^ 0x800000) - 0x800000.
    return OK, (((v & 0xFFFFFF) ^ 0x800000) - 0x800000, (((v >> 24) & 0xFFFFFF) ^ 0x800000) - 0x800000,
                (v >> 48) & 0xFF)
