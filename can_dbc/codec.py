"""Fast codecs for the bsm-hil bus contract (can_dbc/bsm_hil.dbc).

The DBC is the contract; cantools reads it for tools, logs and the tests. The controller and the
emulator run at 1 kHz, where a cantools encode (4-6 us) or decode (1.5-1.8 us) per frame is too much
of the tick budget, so the tick path uses the hand-written `struct` codecs below. tests/test_codec.py
proves them bit-identical with cantools on the DBC.

Every frame is 8 bytes; byte 7 is a CRC-8/SAE-J1850 over the 2-byte little-endian arbitration ID
followed by bytes 0..6 (the ID acts like AUTOSAR E2E's data ID: a payload moved to another ID fails).

Decoders never raise for any bytes-like input: the `*_checked` variants return `(FrameError, value)`
so a receiver can count rejections by reason without exceptions; the plain variants return the
value or None. Decoders check only length and CRC; enum values, counters and flags are returned raw
and judged by the receiver (an EStop with a valid CRC must stop, whatever its Source says).

(Over 400 lines on purpose: one encode/decode pair per frame of the contract, each hand-unrolled for the 1 kHz
path and checked against cantools.)
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Callable
from enum import IntEnum, IntFlag
from functools import cache
from pathlib import Path
from typing import Any

from can_dbc import frame_fast as _ff
from can_dbc.lsb import quantize_torque as _lsb_quantize

DBC_PATH = Path(__file__).parent / "bsm_hil.dbc"


# --- frame identifiers (11-bit) ------------------------------------------------------------------
class FrameId(IntEnum):
    """The contract's frame ids (DBC BO_ lines)."""

    ESTOP = 0x010
    ENABLE = 0x020
    ENCODER = 0x100
    TORQUE = 0x110
    CTRL_STATUS = 0x180
    EMU_STATUS = 0x190


ESTOP_ID, ENABLE_ID, ENCODER_ID, TORQUE_ID, CTRL_STATUS_ID, EMU_STATUS_ID = FrameId
FRAME_IDS = tuple(FrameId)
FRAME_LEN = 8


# --- value tables (mirrors of the DBC VAL_ lines; a test checks they agree) ----------------------
class Source(IntEnum):
    OPERATOR = 0
    CTRL = 1
    EMU = 2
    LAUNCHER = 3


class Request(IntEnum):
    DISABLE = 0
    ENABLE = 1
    CLEAR_FAULT_AND_ENABLE = 2


class State(IntEnum):
    """CtrlStatus.State: the controller's state machine."""

    INIT = 0
    WAITING_ENCODER = 1
    ENABLED = 2
    FAULT = 3
    ESTOPPED = 4


class Watchdog(IntEnum):
    """EmuStatus.Watchdog."""

    OK = 0
    TRIPPED = 1
    WAITING = 2


class Fault(IntFlag):
    """CtrlStatus.FaultBits."""

    ENCODER_TIMEOUT = 1 << 0
    ENCODER_CRC = 1 << 1
    ENCODER_COUNTER = 1 << 2      # replay (repeat) or skip (jump) of Encoder.SampleCounter
    NONFINITE = 1 << 3
    ESTOP = 1 << 4
    OVERRUN_LIMIT = 1 << 5
    TORQUE_LIMIT_CONFIG = 1 << 6
    DRIVE = 1 << 7                # a real drive reported an error or did not reach closed loop (drive profiles)
    ENCODER_IMPLAUSIBLE = 1 << 8  # valid frames whose positions break the joints' speed/acceleration limits
    MODEL_RESIDUAL = 1 << 9       # measured motion does not match the torque sent (stuck encoder, jammed joint)


# the flat names the hot paths use (a module global is one dict lookup; each is the enum member itself)
SOURCE_OPERATOR, SOURCE_CTRL, SOURCE_EMU, SOURCE_LAUNCHER = Source
REQUEST_DISABLE, REQUEST_ENABLE, REQUEST_CLEAR_FAULT_AND_ENABLE = Request
STATE_INIT, STATE_WAITING_ENCODER, STATE_ENABLED, STATE_FAULT, STATE_ESTOPPED = State
WATCHDOG_OK, WATCHDOG_TRIPPED, WATCHDOG_WAITING = Watchdog
(FAULT_ENCODER_TIMEOUT, FAULT_ENCODER_CRC, FAULT_ENCODER_COUNTER, FAULT_NONFINITE, FAULT_ESTOP, FAULT_OVERRUN_LIMIT,
 FAULT_TORQUE_LIMIT_CONFIG, FAULT_DRIVE, FAULT_ENCODER_IMPLAUSIBLE, FAULT_MODEL_RESIDUAL) = Fault
FAULT_NAMES: dict[int, str] = {int(f): str(f.name) for f in Fault}
STATE_NAMES: dict[int, str] = {int(s): s.name for s in State}

# --- Torque.Flags ---------------------------------------------------------------------------------
FLAG_ENABLED = 1 << 0

# --- scaling and ranges --------------------------------------------------------------------------
TORQUE_LSB = 0.001  # N.m per raw count, the DBC factor
TORQUE_RAW_MAX = 32767  # symmetric saturation: raw -32768 is never sent (but decoded if received)
TORQUE_MAX = TORQUE_RAW_MAX * TORQUE_LSB  # 32.767 N.m
COUNTS_MIN = -(1 << 23)
COUNTS_MAX = (1 << 23) - 1
U16_MAX = 0xFFFF
U8_MAX = 0xFF


def fault_names(bits: int) -> list[str]:
    """Names of the fault bits set in `bits`, low bit first (for logs and reports)."""
    return [name for bit, name in FAULT_NAMES.items() if bits & bit]


@cache
def load_database() -> Any:
    """The cantools database of DBC_PATH, loaded once (imported lazily: not needed on the tick path)."""
    import cantools

    return cantools.database.load_file(str(DBC_PATH))


# --- CRC-8/SAE-J1850 -----------------------------------------------------------------------------
_index = operator.index  # an int or a numpy integer as its int; a float raises TypeError, as `x & 0xFF` did
_CRC_TABLE = _ff.CRC_TABLE  # (the table, the seed and the 7-byte CRC: can_dbc.frame_fast, compiled)
_CRC_INIT = 0xFF
_CRC_XOROUT = 0xFF


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """Plain CRC-8/SAE-J1850 of `data` (poly 0x1D, init 0xFF, no reflection, xorout 0xFF; check 0x4B)."""
    t = _CRC_TABLE
    c = _CRC_INIT
    for b in data:
        c = t[c ^ b]
    return c ^ _CRC_XOROUT


def _crc_seed(frame_id: int) -> int:
    """CRC register after the 2-byte little-endian ID, so frames only pay for their 7 data bytes."""
    return _ff.crc_seed(_index(frame_id))


def crc8(data: bytes | bytearray | memoryview, frame_id: int) -> int:
    """Frame CRC: CRC-8/SAE-J1850 over `frame_id` (2 bytes LE) then bytes 0..6 of `data`.

    `data` may be the 7-byte prefix or the whole 8-byte frame (byte 7, the CRC slot, is ignored), so
    `crc8(frame, fid) == frame[7]` checks a received frame.
    """
    t = _CRC_TABLE
    c = _crc_seed(frame_id)
    for b in data[:7]:
        c = t[c ^ b]
    return c ^ _CRC_XOROUT


_SEED_ESTOP = _crc_seed(ESTOP_ID)
_SEED_ENABLE = _crc_seed(ENABLE_ID)
_SEED_ENCODER = _crc_seed(ENCODER_ID)
_SEED_TORQUE = _crc_seed(TORQUE_ID)
_SEED_CTRL_STATUS = _crc_seed(CTRL_STATUS_ID)
_SEED_EMU_STATUS = _crc_seed(EMU_STATUS_ID)


_crc7 = _ff.crc7  # bytes 0..6 from a seed, unrolled (compiled)


# --- rejection reasons and rolling counters ------------------------------------------------------
class FrameError(IntEnum):
    """Why a decoder rejected a payload; an int, so `rejected[code] += 1` counts by reason."""

    OK = 0
    BAD_LENGTH = 1
    BAD_CRC = 2


_OK = FrameError.OK
_BAD_LENGTH = FrameError.BAD_LENGTH
_BAD_CRC = FrameError.BAD_CRC
_REJECT_LENGTH = (_BAD_LENGTH, None)
_REJECT_CRC = (_BAD_CRC, None)


class CounterStatus(IntEnum):
    """Rolling-counter verdict of a new frame against the last accepted one."""

    NEXT = 0  # last + 1 mod 256: in sequence
    REPEAT = 1  # same value: duplicate or replay
    JUMP = 2  # anything else: gap - 1 frames lost (or, for a gap near 256, an old frame replayed)


def next_counter(counter: int) -> int:
    """The counter value that follows `counter` (mod 256)."""
    return (counter + 1) & 0xFF


def counter_gap(last: int, new: int) -> int:
    """Modular distance from `last` to `new` (0..255): 1 in sequence, 0 repeat, n > 1 after n - 1 losses."""
    return (new - last) & 0xFF


MAX_COUNTER_GAP = 8  # receivers reject a jump beyond this as out of sequence (a replayed old frame), not loss


def classify_counter(last: int, new: int) -> tuple[CounterStatus, int]:
    """(status, gap) of `new` against the last accepted counter; gap as in counter_gap.

    The receiver picks its own tolerance (e.g. accept JUMP with gap <= 3 and count the gap - 1 lost
    frames, fault beyond); a REPEAT must not be applied twice.
    """
    gap = (new - last) & 0xFF
    if gap == 1:
        return CounterStatus.NEXT, 1
    if gap == 0:
        return CounterStatus.REPEAT, 0
    return CounterStatus.JUMP, gap


# --- precompiled layouts (little-endian, 7 data bytes; the CRC byte is appended) -----------------
_BYTE = tuple(bytes((i,)) for i in range(256))
_PACK_ESTOP = struct.Struct("<BB4xB").pack  # Source, Reason, 4 zero bytes, Counter
_PACK_ENABLE = struct.Struct("<B5xB").pack  # Request, 5 zero bytes, Counter
_PACK_ENCODER = struct.Struct("<IHB").pack  # int24 pair split as u32 + u16, SampleCounter
_PACK_CTRL_STATUS = struct.Struct("<BHHBB").pack  # State, FaultBits, Overruns, MissedEncoder, Counter
_PACK_EMU_STATUS = struct.Struct("<BHBHB").pack  # Watchdog, RejectedFrames, AppliedTorqueCounter, Reserved, Counter
_UNPACK_ESTOP = struct.Struct("<BB4xB").unpack_from
_UNPACK_ENABLE = struct.Struct("<B5xB").unpack_from
_UNPACK_TORQUE = struct.Struct("<hhBBB").unpack_from
_UNPACK_CTRL_STATUS = struct.Struct("<BHHBB").unpack_from
_UNPACK_EMU_STATUS = struct.Struct("<BHB2xB").unpack_from  # Reserved skipped


# --- torque quantisation -------------------------------------------------------------------------
def torque_to_raw(tau: float) -> int:
    """Nearest raw count of `tau` N.m, half-even (Python round of tau / LSB, as cantools computes it),
    saturated to +-TORQUE_RAW_MAX. +-inf saturates; NaN raises ValueError (no nearest value: the
    controller must fault NONFINITE before encoding)."""
    r = tau / 0.001
    if r >= 32767.0:
        return 32767
    if r <= -32767.0:
        return -32767
    return round(r)


def torque_from_raw(raw: int) -> float:
    """Physical torque of a raw count, with the decoder's arithmetic (raw * 0.001)."""
    return raw * 0.001


def quantize_torque(tau: float) -> float:
    """Exactly decode(encode(tau)) (can_dbc.lsb, compiled with the core; the in-process simulator calls it there so
    it is bit-identical with the bus). Any real number: a numpy scalar or an int is taken as its double."""
    return _lsb_quantize(tau if type(tau) is float else float(tau))


# --- encoders: 8 bytes with the CRC filled in; rolling counters are taken mod 256 ----------------
def encode_torque(tau1: float, tau2: float, counter: int, echo: int, flags: int) -> bytes:
    """Torque frame (0x110). Torques rounded half-even to 0.001 N.m and saturated to +-32.767 N.m."""
    # (can_dbc.frame_fast, compiled: a numpy scalar is taken as its double, a numpy integer as its int)
    return _ff.torque_frame(tau1 if type(tau1) is float else float(tau1), tau2 if type(tau2) is float else float(tau2),
                            _index(counter), _index(echo), _index(flags), _SEED_TORQUE)


def encode_encoder(counts1: int, counts2: int, sample_counter: int) -> bytes:
    """Encoder frame (0x100). Raises ValueError for counts outside int24 (the emulator checks at config time)."""
    if not (-8388608 <= counts1 <= 8388607 and -8388608 <= counts2 <= 8388607):
        raise ValueError(f"encoder counts ({counts1}, {counts2}) outside int24 [{COUNTS_MIN}, {COUNTS_MAX}]")
    p = _PACK_ENCODER((counts1 & 0xFFFFFF) | ((counts2 & 0xFF) << 24), (counts2 >> 8) & 0xFFFF, sample_counter & 0xFF)
    return p + _BYTE[_crc7(p, _SEED_ENCODER)]


def encode_ctrl_status(state: int, fault_bits: int, overruns: int, missed_encoder: int, counter: int) -> bytes:
    """CtrlStatus frame (0x180). Overruns and missed_encoder saturate (pass the unbounded counts)."""
    p = _PACK_CTRL_STATUS(state, fault_bits, min(overruns, 0xFFFF), min(missed_encoder, 0xFF), counter & 0xFF)
    return p + _BYTE[_crc7(p, _SEED_CTRL_STATUS)]


def encode_emu_status(watchdog: int, rejected_frames: int, applied_torque_counter: int, counter: int) -> bytes:
    """EmuStatus frame (0x190). rejected_frames saturates; Reserved is zero."""
    p = _PACK_EMU_STATUS(watchdog, min(rejected_frames, 0xFFFF), applied_torque_counter & 0xFF, 0, counter & 0xFF)
    return p + _BYTE[_crc7(p, _SEED_EMU_STATUS)]


def encode_enable(request: int, counter: int) -> bytes:
    """Enable frame (0x020); bytes 1..5 zero."""
    p = _PACK_ENABLE(request, counter & 0xFF)
    return p + _BYTE[_crc7(p, _SEED_ENABLE)]


def encode_estop(source: int, reason: int, counter: int) -> bytes:
    """EStop frame (0x010); bytes 2..5 zero."""
    p = _PACK_ESTOP(source, reason, counter & 0xFF)
    return p + _BYTE[_crc7(p, _SEED_ESTOP)]


# --- decoders: (FrameError, value | None), never raising for bytes-like input --------------------
# Each checks the length first (so the CRC indexing cannot fail), then the CRC, then unpacks.
def decode_encoder_checked(data: bytes | bytearray | memoryview) -> tuple[FrameError, tuple[int, int, int] | None]:
    """Encoder frame -> (code, (counts1, counts2, sample_counter) or None) (can_dbc.frame_fast, compiled)."""
    code, v = _ff.encoder_values(data, _SEED_ENCODER)
    return (_OK, v) if code == 0 else _REJECT_LENGTH if code == 1 else _REJECT_CRC


def decode_torque_checked(
    data: bytes | bytearray | memoryview,
) -> tuple[FrameError, tuple[float, float, int, int, int] | None]:
    """Torque frame -> (code, (tau1, tau2, counter, echo, flags) or None); tau = raw * 0.001 N.m."""
    if len(data) != 8:
        return _REJECT_LENGTH
    if _crc7(data, _SEED_TORQUE) != data[7]:
        return _REJECT_CRC
    r1, r2, counter, echo, flags = _UNPACK_TORQUE(data)
    return _OK, (r1 * 0.001, r2 * 0.001, counter, echo, flags)


def decode_ctrl_status_checked(
    data: bytes | bytearray | memoryview,
) -> tuple[FrameError, tuple[int, int, int, int, int] | None]:
    """CtrlStatus frame -> (code, (state, fault_bits, overruns, missed_encoder, counter) or None)."""
    if len(data) != 8:
        return _REJECT_LENGTH
    if _crc7(data, _SEED_CTRL_STATUS) != data[7]:
        return _REJECT_CRC
    return _OK, _UNPACK_CTRL_STATUS(data)


def decode_emu_status_checked(
    data: bytes | bytearray | memoryview,
) -> tuple[FrameError, tuple[int, int, int, int] | None]:
    """EmuStatus frame -> (code, (watchdog, rejected_frames, applied_torque_counter, counter) or None)."""
    if len(data) != 8:
        return _REJECT_LENGTH
    if _crc7(data, _SEED_EMU_STATUS) != data[7]:
        return _REJECT_CRC
    return _OK, _UNPACK_EMU_STATUS(data)


def decode_enable_checked(data: bytes | bytearray | memoryview) -> tuple[FrameError, tuple[int, int] | None]:
    """Enable frame -> (code, (request, counter) or None)."""
    if len(data) != 8:
        return _REJECT_LENGTH
    if _crc7(data, _SEED_ENABLE) != data[7]:
        return _REJECT_CRC
    return _OK, _UNPACK_ENABLE(data)


def decode_estop_checked(data: bytes | bytearray | memoryview) -> tuple[FrameError, tuple[int, int, int] | None]:
    """EStop frame -> (code, (source, reason, counter) or None)."""
    if len(data) != 8:
        return _REJECT_LENGTH
    if _crc7(data, _SEED_ESTOP) != data[7]:
        return _REJECT_CRC
    return _OK, _UNPACK_ESTOP(data)


def decode_encoder(data: bytes | bytearray | memoryview) -> tuple[int, int, int] | None:
    """(counts1, counts2, sample_counter), or None for a wrong length or bad CRC."""
    return decode_encoder_checked(data)[1]


def decode_torque(data: bytes | bytearray | memoryview) -> tuple[float, float, int, int, int] | None:
    """(tau1, tau2, counter, echo, flags), or None for a wrong length or bad CRC."""
    return decode_torque_checked(data)[1]


def decode_ctrl_status(data: bytes | bytearray | memoryview) -> tuple[int, int, int, int, int] | None:
    """(state, fault_bits, overruns, missed_encoder, counter), or None for a wrong length or bad CRC."""
    return decode_ctrl_status_checked(data)[1]


def decode_emu_status(data: bytes | bytearray | memoryview) -> tuple[int, int, int, int] | None:
    """(watchdog, rejected_frames, applied_torque_counter, counter), or None for a wrong length or bad CRC."""
    return decode_emu_status_checked(data)[1]


def decode_enable(data: bytes | bytearray | memoryview) -> tuple[int, int] | None:
    """(request, counter), or None for a wrong length or bad CRC."""
    return decode_enable_checked(data)[1]


def decode_estop(data: bytes | bytearray | memoryview) -> tuple[int, int, int] | None:
    """(source, reason, counter), or None for a wrong length or bad CRC."""
    return decode_estop_checked(data)[1]


# Dispatch by arbitration ID (for receivers and log tools); field names are the DBC signal names in
# the order the decoders return them.
DECODERS_CHECKED: dict[int, Callable[[Any], tuple[FrameError, tuple | None]]] = {
    ESTOP_ID: decode_estop_checked,
    ENABLE_ID: decode_enable_checked,
    ENCODER_ID: decode_encoder_checked,
    TORQUE_ID: decode_torque_checked,
    CTRL_STATUS_ID: decode_ctrl_status_checked,
    EMU_STATUS_ID: decode_emu_status_checked,
}
FIELDS: dict[int, tuple[str, ...]] = {
    ESTOP_ID: ("Source", "Reason", "Counter"),
    ENABLE_ID: ("Request", "Counter"),
    ENCODER_ID: ("Counts1", "Counts2", "SampleCounter"),
    TORQUE_ID: ("Torque1", "Torque2", "Counter", "EncoderEcho", "Flags"),
    CTRL_STATUS_ID: ("State", "FaultBits", "Overruns", "MissedEncoder", "Counter"),
    EMU_STATUS_ID: ("Watchdog", "RejectedFrames", "AppliedTorqueCounter", "Counter"),
}
