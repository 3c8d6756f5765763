"""The bsm-hil profile for an N-joint arm: the one place that declares its frames.

Why groups of two: the two-link Encoder (0x100) and Torque (0x110) frames carry two joints in 8 bytes (two
int24 counts; two int16 torques with a counter, the sample's echo and flags), and CAN 2.0 frames hold 8 bytes.
An N-joint arm sends ceil(N / 2) frames each way per control period, group g carrying joints 2g and 2g + 1
(a last group of one leaves its second field zero). The two-link frames are not touched (the two-link goldens
stay bit-identical); the groups have ids of their own:

    EncoderGroup g   0x120 + g   Counts_a int24, Counts_b int24, SampleCounter u8, CRC   (emulator -> controller)
    TorqueGroup g    0x130 + g   Torque_a int16, Torque_b int16, Counter u8, EncoderEcho u8, Flags u8, CRC

Or CAN FD (`--can-fd`), one frame each way, all joints in it (python-can's udp_multicast carries FD, and
SocketCAN with an FD interface):

    EncoderFD        0x128       Counts int24 x N, SampleCounter u8, zero padding, CRC (last byte)
    TorqueFD         0x138       Torque int16 x N, Counter u8, EncoderEcho u8, Flags u8, zero padding, CRC

padded to the next FD length (8, 12, 16, 20, 24, 32, 48, 64), CRC-8/SAE-J1850 over the id (2 bytes LE) and
every byte before the CRC.

Every group of a sample carries the same SampleCounter, every group of an answer the same EncoderEcho: a
sample (an answer) is complete when all its groups have arrived. The torque's LSB is the scenario's
controller.torque_lsb (the law already rounds to it, so the bus is exact): int16 carries
+-32767 x torque_lsb (0.005 N m: +-163.8 N m), and a torque limit beyond that is refused before a run. The
CRC is the contract's (can_dbc.codec.crc8: CRC-8/SAE-J1850 over the id and bytes 0..6), so a frame of one
group cannot pass as another's. Up to 8 groups (16 joints).
"""

from __future__ import annotations

import struct

from can_dbc import bus_load as bus_load_model
from can_dbc.codec import FLAG_ENABLED, FRAME_LEN, crc8, crc8_sae_j1850

ENCODER_GROUP_BASE = 0x120
TORQUE_GROUP_BASE = 0x130
MAX_GROUPS = 8
JOINTS_PER_GROUP = 2
RAW_MAX = 32767
COUNTS_LIMIT = 1 << 23

_ENC = struct.Struct("<IHB")
_ENC_UNPACK = struct.Struct("<Q")
_TQ = struct.Struct("<hhBBB")

__all__ = ["GROUPS", "FD", "layout", "FLAG_ENABLED", "groups", "encoder_ids", "torque_ids", "torque_range_problem",
           "encode_samples", "decode_sample_group", "encode_torques", "decode_torque_group", "bus_load"]


def groups(n_joints: int) -> int:
    return (n_joints + JOINTS_PER_GROUP - 1) // JOINTS_PER_GROUP


def encoder_ids(n_joints: int) -> tuple[int, ...]:
    return tuple(ENCODER_GROUP_BASE + g for g in range(groups(n_joints)))


def torque_ids(n_joints: int) -> tuple[int, ...]:
    return tuple(TORQUE_GROUP_BASE + g for g in range(groups(n_joints)))


def torque_range_problem(names: list[str], limits: list[float], lsb: float) -> str | None:
    """One line naming the joint whose torque limit the int16 field cannot carry at this LSB, else None."""
    if groups(len(names)) > MAX_GROUPS:
        return (f"joints: {len(names)} joints need {groups(len(names))} frame groups, the bsm-hil profile has "
                f"{MAX_GROUPS}")
    if not lsb or lsb <= 0.0:
        return "controller.torque_lsb: the bsm-hil arm profile needs a torque LSB > 0 (its int16 torque counts)"
    for name, lim in zip(names, limits, strict=True):
        if lim > RAW_MAX * lsb:
            return (f"joints.{name}.torque_limit: {lim:g} N m does not fit the bus' int16 torque at "
                    f"controller.torque_lsb {lsb:g} (max {RAW_MAX * lsb:.4g} N m); raise torque_lsb to >= "
                    f"{lim / RAW_MAX:.3g}")
    return None


def _pairs(values: list, pad: object) -> list[tuple]:
    vals = list(values) + ([pad] if len(values) % 2 else [])
    return [(vals[i], vals[i + 1]) for i in range(0, len(vals), 2)]


def encode_samples(counts: list[int], sample_counter: int) -> list[tuple[int, bytes]]:
    """One sample of every joint as (id, 8 bytes) per group. Counts outside int24: ValueError."""
    out = []
    for g, (a, b) in enumerate(_pairs(counts, 0)):
        if not (-COUNTS_LIMIT <= a < COUNTS_LIMIT and -COUNTS_LIMIT <= b < COUNTS_LIMIT):
            raise ValueError(f"encoder group {g}: counts ({a}, {b}) outside int24")
        fid = ENCODER_GROUP_BASE + g
        p = _ENC.pack((a & 0xFFFFFF) | ((b & 0xFF) << 24), (b >> 8) & 0xFFFF, sample_counter & 0xFF)
        out.append((fid, p + bytes((crc8(p, fid),))))
    return out


def decode_sample_group(fid: int, data: bytes | bytearray) -> tuple[int, int, int, int] | None:
    """(group, counts_a, counts_b, sample_counter), or None for a bad length or CRC."""
    if len(data) != FRAME_LEN or crc8(data, fid) != data[7]:
        return None
    (v,) = _ENC_UNPACK.unpack_from(data)
    return (fid - ENCODER_GROUP_BASE, ((v & 0xFFFFFF) ^ 0x800000) - 0x800000,
            (((v >> 24) & 0xFFFFFF) ^ 0x800000) - 0x800000, (v >> 48) & 0xFF)


def encode_torques(tau: list[float], lsb: float, counter: int, echo: int, flags: int) -> list[tuple[int, bytes]]:
    """Every joint's torque as (id, 8 bytes) per group: raw = round(tau / lsb), saturated to +-32767 (NaN
    raises: the law must never hand one over)."""
    out = []
    for g, (a, b) in enumerate(_pairs(tau, 0.0)):
        ra, rb = a / lsb, b / lsb
        ra = RAW_MAX if ra >= RAW_MAX else -RAW_MAX if ra <= -RAW_MAX else round(ra)
        rb = RAW_MAX if rb >= RAW_MAX else -RAW_MAX if rb <= -RAW_MAX else round(rb)
        fid = TORQUE_GROUP_BASE + g
        p = _TQ.pack(ra, rb, counter & 0xFF, echo & 0xFF, flags)
        out.append((fid, p + bytes((crc8(p, fid),))))
    return out


def decode_torque_group(fid: int, data: bytes | bytearray,
                        lsb: float) -> tuple[int, float, float, int, int, int] | None:
    """(group, tau_a, tau_b, counter, echo, flags) with tau = raw * lsb, or None for a bad length or CRC."""
    if len(data) != FRAME_LEN or crc8(data, fid) != data[7]:
        return None
    ra, rb, counter, echo, flags = _TQ.unpack_from(data)
    return fid - TORQUE_GROUP_BASE, ra * lsb, rb * lsb, counter, echo, flags


def bus_load(n_joints: int, rate_hz: float, bitrate: float = 1e6, fd: bool = False) -> float:
    """Fraction of a bitrate that the cycle's frames take each way together at rate_hz, worst-case stuffing:
    can_dbc.bus_load's arithmetic (the one place), without the status frames."""
    r = bus_load_model.compute("bsm-hil", n_joints, rate_hz, bitrate, FD_BITRATE_DATA if fd else None)
    return r.cycle_s * rate_hz


# --- CAN FD: one frame each way ------------------------------------------------------------------
FD_ENCODER_ID = 0x128
FD_TORQUE_ID = 0x138
FD_LENGTHS = (8, 12, 16, 20, 24, 32, 48, 64)
FD_BITRATE_DATA = 5e6  # the data phase's bitrate assumed for the load (1 Mbit/s arbitration)


def _fd_len(payload: int) -> int:
    for n in FD_LENGTHS:
        if n >= payload + 1:
            return n
    raise ValueError(f"{payload} bytes do not fit one CAN FD frame")


def _fd_crc(fid: int, body: bytes | bytearray) -> int:
    return crc8_sae_j1850(fid.to_bytes(2, "little") + bytes(body))


def _fd_frame(fid: int, body: bytes) -> bytes:
    body = body + bytes(_fd_len(len(body)) - 1 - len(body))
    return body + bytes((_fd_crc(fid, body),))


def _fd_ok(fid: int, data: bytes | bytearray, n_bytes: int) -> bool:
    return len(data) == _fd_len(n_bytes) and _fd_crc(fid, data[:-1]) == data[-1]


class _Layout:
    """The two layouts behind one interface: each decode gives (part, values, counter[, echo, flags])."""

    fd = False

    def __init__(self, n: int) -> None:
        self.n = n


class _Groups(_Layout):
    def parts(self) -> int:
        return groups(self.n)

    def encoder_ids(self) -> tuple[int, ...]:
        return encoder_ids(self.n)

    def torque_ids(self) -> tuple[int, ...]:
        return torque_ids(self.n)

    def encode_samples(self, counts: list[int], c: int) -> list[tuple[int, bytes]]:
        return encode_samples(counts, c)

    def decode_sample(self, fid: int, data: bytes | bytearray) -> tuple[int, list[int], int] | None:
        d = decode_sample_group(fid, data)
        return None if d is None else (d[0], [d[1], d[2]], d[3])

    def encode_torques(self, tau: list[float], lsb: float, c: int, echo: int, flags: int) -> list[tuple[int, bytes]]:
        return encode_torques(tau, lsb, c, echo, flags)

    def decode_torque(self, fid: int, data: bytes | bytearray, lsb: float) -> tuple[int, list[float], int, int,
                                                                                      int] | None:
        d = decode_torque_group(fid, data, lsb)
        return None if d is None else (d[0], [d[1], d[2]], d[3], d[4], d[5])

    def bus_load(self, rate_hz: float) -> float:
        return bus_load(self.n, rate_hz)


class _Fd(_Layout):
    fd = True

    def parts(self) -> int:
        return 1

    def encoder_ids(self) -> tuple[int, ...]:
        return (FD_ENCODER_ID,)

    def torque_ids(self) -> tuple[int, ...]:
        return (FD_TORQUE_ID,)

    def encode_samples(self, counts: list[int], c: int) -> list[tuple[int, bytes]]:
        body = bytearray()
        for j, x in enumerate(counts):
            if not -COUNTS_LIMIT <= x < COUNTS_LIMIT:
                raise ValueError(f"encoder joint {j + 1}: counts {x} outside int24")
            body += (x & 0xFFFFFF).to_bytes(3, "little")
        body.append(c & 0xFF)
        return [(FD_ENCODER_ID, _fd_frame(FD_ENCODER_ID, bytes(body)))]

    def decode_sample(self, fid: int, data: bytes | bytearray) -> tuple[int, list[int], int] | None:
        n = self.n
        if not _fd_ok(fid, data, 3 * n + 1):
            return None
        vals = [((int.from_bytes(data[3 * j: 3 * j + 3], "little")) ^ 0x800000) - 0x800000 for j in range(n)]
        return 0, vals, data[3 * n]

    def encode_torques(self, tau: list[float], lsb: float, c: int, echo: int, flags: int) -> list[tuple[int, bytes]]:
        raws = []
        for x in tau:
            r = x / lsb
            raws.append(RAW_MAX if r >= RAW_MAX else -RAW_MAX if r <= -RAW_MAX else round(r))
        body = struct.pack(f"<{len(raws)}hBBB", *raws, c & 0xFF, echo & 0xFF, flags)
        return [(FD_TORQUE_ID, _fd_frame(FD_TORQUE_ID, body))]

    def decode_torque(self, fid: int, data: bytes | bytearray, lsb: float) -> tuple[int, list[float], int, int,
                                                                                      int] | None:
        n = self.n
        if not _fd_ok(fid, data, 2 * n + 3):
            return None
        *raws, c, echo, flags = struct.unpack_from(f"<{n}hBBB", data)
        return 0, [r * lsb for r in raws], c, echo, flags

    def bus_load(self, rate_hz: float, bitrate: float = 1e6) -> float:
        return bus_load(self.n, rate_hz, bitrate, fd=True)


GROUPS, FD = "groups", "fd"


def layout(n_joints: int, kind: str = GROUPS) -> _Layout:
    """The arm profile's frames for n joints: per joint group (CAN 2.0) or one CAN FD frame each way."""
    return _Fd(n_joints) if kind == FD else _Groups(n_joints)
