"""The fast codecs against cantools on the DBC, the CRC, rejection of malformed frames, counters."""

from __future__ import annotations

import itertools
import math
import random
import struct
import subprocess
import sys

import pytest

from can_dbc import codec as c

N_CASES = 3000  # per message, for every cantools comparison
N_FUZZ = 20000  # random payloads of random length, per decoder


@pytest.fixture(scope="module")
def db():
    return c.load_database()


ENCODERS = {
    c.ESTOP_ID: c.encode_estop,
    c.ENABLE_ID: c.encode_enable,
    c.ENCODER_ID: c.encode_encoder,
    c.TORQUE_ID: c.encode_torque,
    c.CTRL_STATUS_ID: c.encode_ctrl_status,
    c.EMU_STATUS_ID: c.encode_emu_status,
}
PLAIN_DECODERS = {
    c.ESTOP_ID: c.decode_estop,
    c.ENABLE_ID: c.decode_enable,
    c.ENCODER_ID: c.decode_encoder,
    c.TORQUE_ID: c.decode_torque,
    c.CTRL_STATUS_ID: c.decode_ctrl_status,
    c.EMU_STATUS_ID: c.decode_emu_status,
}


def _random_torque(rng: random.Random) -> float:
    """A torque inside the DBC range, mixing plain floats, exact LSB multiples and exact half-LSB ties."""
    kind = rng.randrange(4)
    if kind == 0:
        return rng.uniform(-c.TORQUE_MAX, c.TORQUE_MAX)
    if kind == 1:
        return rng.randint(-32767, 32767) * 0.001
    if kind == 2:
        return (rng.randint(-32767, 32766) + 0.5) * 0.001
    return rng.uniform(-0.01, 0.01)


def _random_args(rng: random.Random, frame_id: int) -> tuple:
    """Encoder arguments in the DBC ranges (cantools encodes strictly)."""
    u8 = rng.randrange(256)
    if frame_id == c.ESTOP_ID:
        return rng.randrange(8), rng.randrange(256), u8
    if frame_id == c.ENABLE_ID:
        return rng.randrange(3), u8
    if frame_id == c.ENCODER_ID:
        edge = (c.COUNTS_MIN, c.COUNTS_MAX, 0, -1)
        a = rng.choice(edge) if rng.random() < 0.1 else rng.randint(c.COUNTS_MIN, c.COUNTS_MAX)
        return a, rng.randint(c.COUNTS_MIN, c.COUNTS_MAX), u8
    if frame_id == c.TORQUE_ID:
        return _random_torque(rng), _random_torque(rng), u8, rng.randrange(256), rng.randrange(256)
    if frame_id == c.CTRL_STATUS_ID:
        return rng.randrange(5), rng.randrange(1 << 16), rng.randrange(1 << 16), rng.randrange(256), u8
    if frame_id == c.EMU_STATUS_ID:
        return rng.randrange(3), rng.randrange(1 << 16), rng.randrange(256), u8
    raise AssertionError(frame_id)


def _crc8_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 the slow way, independent of the module's table."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _with_crc(frame_id: int, first7: bytes) -> bytes:
    return first7 + bytes((c.crc8(first7, frame_id),))


# --- the DBC itself ------------------------------------------------------------------------------
def test_cantools_dump_runs_clean():
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(c.DBC_PATH)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("EStop", "Enable", "Encoder", "Torque", "CtrlStatus", "EmuStatus"):
        assert name in proc.stdout


def test_database_is_cached_and_next_to_module():
    assert c.DBC_PATH.is_file() and c.DBC_PATH.parent.name == "can_dbc"
    assert c.load_database() is c.load_database()


EXPECTED_LAYOUT = {
    # id: (name, senders, {signal: (start, length, signed)})
    0x010: ("EStop", {"OPERATOR", "CTRL", "EMU"}, {"Source": (0, 8, False), "Reason": (8, 8, False)}),
    0x020: ("Enable", {"OPERATOR"}, {"Request": (0, 8, False)}),
    0x100: ("Encoder", {"EMU"}, {"Counts1": (0, 24, True), "Counts2": (24, 24, True), "SampleCounter": (48, 8, False)}),
    0x110: (
        "Torque",
        {"CTRL"},
        {
            "Torque1": (0, 16, True),
            "Torque2": (16, 16, True),
            "Counter": (32, 8, False),
            "EncoderEcho": (40, 8, False),
            "Flags": (48, 8, False),
        },
    ),
    0x180: (
        "CtrlStatus",
        {"CTRL"},
        {
            "State": (0, 8, False),
            "FaultBits": (8, 16, False),
            "Overruns": (24, 16, False),
            "MissedEncoder": (40, 8, False),
        },
    ),
    0x190: (
        "EmuStatus",
        {"EMU"},
        {
            "Watchdog": (0, 8, False),
            "RejectedFrames": (8, 16, False),
            "AppliedTorqueCounter": (24, 8, False),
            "Reserved": (32, 16, False),
        },
    ),
}


def test_dbc_matches_contract(db):
    assert {n.name for n in db.nodes} == {"CTRL", "EMU", "OPERATOR"}
    assert sorted(m.frame_id for m in db.messages) == sorted(c.FRAME_IDS)
    for fid, (name, senders, signals) in EXPECTED_LAYOUT.items():
        msg = db.get_message_by_frame_id(fid)
        assert msg.name == name and msg.length == 8 and not msg.is_extended_frame
        assert set(msg.senders) == senders
        assert msg.comment
        by_name = {s.name: s for s in msg.signals}
        if fid not in (c.TORQUE_ID, c.ENCODER_ID):
            signals = {**signals, "Counter": (48, 8, False)}
        signals = {**signals, "CRC": (56, 8, False)}
        assert set(by_name) == set(signals)
        for sig_name, (start, length, signed) in signals.items():
            s = by_name[sig_name]
            assert (s.start, s.length, s.is_signed, s.byte_order) == (start, length, signed, "little_endian")
            assert s.comment, (name, sig_name)
        # field order of the fast decoders is the DBC's, minus CRC and Reserved
        assert c.FIELDS[fid] == tuple(n for n in by_name if n not in ("CRC", "Reserved"))
    enc = db.get_message_by_name("Encoder")
    assert enc.get_signal_by_name("Counts1").unit == "count"
    tq = db.get_message_by_name("Torque")
    for s in ("Torque1", "Torque2"):
        assert tq.get_signal_by_name(s).unit == "N.m" and tq.get_signal_by_name(s).scale == c.TORQUE_LSB
    fault_comment = db.get_message_by_name("CtrlStatus").get_signal_by_name("FaultBits").comment
    for bit, fname in c.FAULT_NAMES.items():
        assert f"bit{bit.bit_length() - 1} {fname}" in fault_comment


def test_value_tables_match_constants(db):
    def choices(msg: str, sig: str) -> dict[int, str]:
        return {int(k): str(v) for k, v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}

    assert choices("EStop", "Source") == {
        c.SOURCE_OPERATOR: "OPERATOR",
        c.SOURCE_CTRL: "CTRL",
        c.SOURCE_EMU: "EMU",
        c.SOURCE_LAUNCHER: "LAUNCHER",
    }
    assert choices("Enable", "Request") == {
        c.REQUEST_DISABLE: "DISABLE",
        c.REQUEST_ENABLE: "ENABLE",
        c.REQUEST_CLEAR_FAULT_AND_ENABLE: "CLEAR_FAULT_AND_ENABLE",
    }
    assert choices("CtrlStatus", "State") == {
        c.STATE_INIT: "INIT",
        c.STATE_WAITING_ENCODER: "WAITING_ENCODER",
        c.STATE_ENABLED: "ENABLED",
        c.STATE_FAULT: "FAULT",
        c.STATE_ESTOPPED: "ESTOPPED",
    }
    assert choices("EmuStatus", "Watchdog") == {
        c.WATCHDOG_OK: "OK",
        c.WATCHDOG_TRIPPED: "TRIPPED",
        c.WATCHDOG_WAITING: "WAITING",
    }


def test_fault_bits():
    assert [b.bit_length() - 1 for b in c.FAULT_NAMES] == list(range(10))
    assert c.fault_names(c.FAULT_DRIVE) == ["DRIVE"]
    assert c.fault_names(c.FAULT_ESTOP | c.FAULT_ENCODER_TIMEOUT) == ["ENCODER_TIMEOUT", "ESTOP"]
    assert c.fault_names(0) == []


# --- CRC -----------------------------------------------------------------------------------------
def test_crc_check_value():
    assert c.crc8_sae_j1850(b"123456789") == 0x4B
    assert _crc8_bitwise(b"123456789") == 0x4B


def test_crc_table_matches_bitwise_definition():
    rng = random.Random(1)
    for _ in range(2000):
        fid = rng.randrange(0x800)
        data = bytes(rng.randrange(256) for _ in range(7))
        expected = _crc8_bitwise(fid.to_bytes(2, "little") + data)
        assert c.crc8(data, fid) == expected
        assert c.crc8(data + b"\xaa", fid) == expected  # byte 7 (the CRC slot) is ignored
        assert c.crc8(memoryview(bytearray(data)), fid) == expected
    with pytest.raises(ValueError):
        c.crc8(bytes(7), 0x800)


def test_crc_catches_every_single_bit_flip_of_an_encoder_frame():
    frame = c.encode_encoder(123456, -654321, 77)
    assert c.decode_encoder_checked(frame)[0] is c.FrameError.OK
    for bit in range(64):
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert c.decode_encoder_checked(bytes(flipped)) == (c.FrameError.BAD_CRC, None), bit
        assert c.decode_encoder(flipped) is None


def test_payload_moved_to_another_id_fails():
    rng = random.Random(2)
    checked = c.DECODERS_CHECKED
    for fid in c.FRAME_IDS:
        for _ in range(200):
            frame = ENCODERS[fid](*_random_args(rng, fid))
            assert checked[fid](frame)[0] is c.FrameError.OK
            for other in c.FRAME_IDS:
                if other != fid:
                    assert checked[other](frame) == (c.FrameError.BAD_CRC, None), (hex(fid), hex(other))
    # The CRC is affine, so crc(id_a, d) ^ crc(id_b, d) depends only on the IDs: distinct non-zero
    # differences for every pair of contract IDs mean a move between them is caught for every payload.
    zero = bytes(7)
    for a, b in itertools.combinations(c.FRAME_IDS, 2):
        diff = c.crc8(zero, a) ^ c.crc8(zero, b)
        assert diff != 0
        d = bytes(rng.randrange(256) for _ in range(7))
        assert c.crc8(d, a) ^ c.crc8(d, b) == diff


# --- fast codecs == cantools ---------------------------------------------------------------------
@pytest.mark.parametrize("fid", c.FRAME_IDS, ids=hex)
def test_fast_encoder_matches_cantools_bit_for_bit(db, fid):
    rng = random.Random(fid)
    names = c.FIELDS[fid]
    for _ in range(N_CASES):
        args = _random_args(rng, fid)
        fast = ENCODERS[fid](*args)
        assert type(fast) is bytes and len(fast) == 8
        values = dict(zip(names, args[: len(names)], strict=True))
        values["CRC"] = c.crc8(fast, fid)
        if fid == c.EMU_STATUS_ID:
            values["Reserved"] = 0
        ref = db.encode_message(fid, values, strict=True)
        assert fast == ref, (args, fast.hex(), ref.hex())
        assert fast[7] == values["CRC"]


@pytest.mark.parametrize("fid", c.FRAME_IDS, ids=hex)
def test_fast_decoder_matches_cantools(db, fid):
    """Any 7 payload bytes (so every bit pattern, reserved bytes too) with a valid CRC decode alike."""
    rng = random.Random(1000 + fid)
    names = c.FIELDS[fid]
    checked = c.DECODERS_CHECKED[fid]
    for i in range(N_CASES):
        if i % 2:
            first7 = bytes(rng.randrange(256) for _ in range(7))
            frame = _with_crc(fid, first7)
        else:
            frame = ENCODERS[fid](*_random_args(rng, fid))
        code, fast = checked(frame)
        assert code is c.FrameError.OK
        assert PLAIN_DECODERS[fid](frame) == fast
        ref = db.decode_message(fid, frame, decode_choices=False)
        assert ref["CRC"] == frame[7]
        expected = tuple(ref[n] for n in names)
        # exact equality, floats included: same raw * 0.001 arithmetic, bit for bit
        assert struct.pack("<" + "d" * len(fast), *fast) == struct.pack("<" + "d" * len(expected), *expected)
        assert fast == expected


def test_fast_codecs_accept_numpy_scalars():
    np = pytest.importorskip("numpy")
    assert c.encode_encoder(np.int64(-5), np.int32(70000), np.uint8(9)) == c.encode_encoder(-5, 70000, 9)
    assert c.encode_torque(np.float64(1.2345), np.float64(-0.5), 1, 2, 1) == c.encode_torque(1.2345, -0.5, 1, 2, 1)
    assert c.quantize_torque(np.float64(1.2345)) == c.quantize_torque(1.2345)


# --- malformed input -----------------------------------------------------------------------------
@pytest.mark.parametrize("fid", c.FRAME_IDS, ids=hex)
def test_decoders_never_raise_on_random_bytes(fid):
    rng = random.Random(5000 + fid)
    checked = c.DECODERS_CHECKED[fid]
    plain = PLAIN_DECODERS[fid]
    counts = [0] * len(c.FrameError)
    for i in range(N_FUZZ):
        n = rng.randrange(65) if i % 4 else 8
        data = bytes(rng.randrange(256) for _ in range(n))
        data = (data, bytearray(data), memoryview(data))[i % 3]
        code, value = checked(data)
        counts[code] += 1
        assert plain(data) == value
        if n != 8:
            assert (code, value) == (c.FrameError.BAD_LENGTH, None)
        elif data[7] == c.crc8(data, fid):
            assert code is c.FrameError.OK and isinstance(value, tuple)
        else:
            assert (code, value) == (c.FrameError.BAD_CRC, None)
    assert counts[c.FrameError.BAD_LENGTH] > 0 and counts[c.FrameError.BAD_CRC] > 0


@pytest.mark.parametrize("fid", c.FRAME_IDS, ids=hex)
def test_wrong_lengths_rejected(fid):
    frame = ENCODERS[fid](*_random_args(random.Random(fid), fid))
    checked = c.DECODERS_CHECKED[fid]
    for bad in (b"", frame[:1], frame[:7], frame + b"\x00", frame * 2, frame + frame[7:8]):
        assert checked(bad) == (c.FrameError.BAD_LENGTH, None)
        assert PLAIN_DECODERS[fid](bad) is None


# --- scaling, limits, counters -------------------------------------------------------------------
def test_torque_lsb_round_trip():
    frame = c.encode_torque(1.0, -1.0, 0, 0, c.FLAG_ENABLED)
    assert frame[0:4] == struct.pack("<hh", 1000, -1000)
    assert c.decode_torque(frame) == (1.0, -1.0, 0, 0, 1)
    assert c.torque_to_raw(0.001) == 1 and c.torque_from_raw(1) == 0.001
    assert c.torque_to_raw(0.0004) == 0 and c.torque_to_raw(0.0006) == 1
    # ties round half to even, like Python's round (checked on values whose quotient is an exact .5)
    assert 0.0025 / 0.001 == 2.5 and c.torque_to_raw(0.0025) == 2
    assert 0.0035 / 0.001 == 3.5 and c.torque_to_raw(0.0035) == 4
    assert -0.0025 / 0.001 == -2.5 and c.torque_to_raw(-0.0025) == -2


def test_torque_saturates_symmetrically():
    for tau, raw in ((32.767, 32767), (32.7674, 32767), (40.0, 32767), (1e300, 32767), (math.inf, 32767)):
        assert c.torque_to_raw(tau) == raw and c.torque_to_raw(-tau) == -raw
        assert c.decode_torque(c.encode_torque(tau, -tau, 0, 0, 0))[:2] == (32.767, -32.767)
        assert c.quantize_torque(tau) == 32.767 and c.quantize_torque(-tau) == -32.767
    assert c.torque_to_raw(-32.768) == -32767
    # raw -32768 is never sent but decodes if received
    assert c.decode_torque(_with_crc(c.TORQUE_ID, struct.pack("<hhBBB", -32768, 0, 0, 0, 0)))[0] == -32.768
    with pytest.raises(ValueError):
        c.encode_torque(math.nan, 0.0, 0, 0, 0)
    with pytest.raises(ValueError):
        c.quantize_torque(math.nan)


def test_quantize_torque_is_bit_identical_with_the_bus_path():
    rng = random.Random(7)
    for _ in range(N_CASES):
        tau = rng.choice((_random_torque(rng), rng.uniform(-50.0, 50.0), rng.gauss(0.0, 1e-3)))
        q = c.quantize_torque(tau)
        bus = c.decode_torque(c.encode_torque(tau, 0.0, 0, 0, 0))[0]
        assert struct.pack("<d", q) == struct.pack("<d", bus), tau
        assert c.quantize_torque(q) == q


def test_int24_limits():
    frame = c.encode_encoder(c.COUNTS_MAX, c.COUNTS_MIN, 255)
    assert frame[:7] == bytes((0xFF, 0xFF, 0x7F, 0x00, 0x00, 0x80, 0xFF))
    assert c.decode_encoder(frame) == (8388607, -8388608, 255)
    assert c.decode_encoder(c.encode_encoder(-1, 1, 0)) == (-1, 1, 0)
    for bad in ((c.COUNTS_MAX + 1, 0), (0, c.COUNTS_MIN - 1), (c.COUNTS_MIN - 1, 0), (0, 1 << 40)):
        with pytest.raises(ValueError):
            c.encode_encoder(*bad, 0)


def test_counters_wrap_and_status_fields_saturate():
    assert c.decode_encoder(c.encode_encoder(0, 0, 256 + 3)) == (0, 0, 3)
    assert c.decode_torque(c.encode_torque(0.0, 0.0, 257, 511, 1))[2:] == (1, 255, 1)
    assert c.decode_ctrl_status(c.encode_ctrl_status(c.STATE_FAULT, 0x7F, 70000, 300, 9)) == (3, 0x7F, 65535, 255, 9)
    assert c.decode_emu_status(c.encode_emu_status(c.WATCHDOG_TRIPPED, 1 << 20, 42, 258)) == (1, 65535, 42, 2)
    assert c.decode_enable(c.encode_enable(c.REQUEST_ENABLE, 3)) == (1, 3)
    assert c.decode_estop(c.encode_estop(c.SOURCE_LAUNCHER, 17, 4)) == (3, 17, 4)
    assert c.encode_enable(1, 0)[1:6] == bytes(5) and c.encode_estop(0, 0, 0)[2:6] == bytes(4)


def test_counter_classification():
    NEXT, REPEAT, JUMP = c.CounterStatus.NEXT, c.CounterStatus.REPEAT, c.CounterStatus.JUMP
    assert c.classify_counter(5, 6) == (NEXT, 1)
    assert c.classify_counter(255, 0) == (NEXT, 1)
    assert c.classify_counter(7, 7) == (REPEAT, 0)
    assert c.classify_counter(0, 0) == (REPEAT, 0)
    assert c.classify_counter(254, 1) == (JUMP, 3)  # across the wrap: 255 and 0 lost
    assert c.classify_counter(10, 9) == (JUMP, 255)  # a step back: an old frame
    assert c.next_counter(255) == 0 and c.next_counter(41) == 42
    for last in range(256):
        for new in range(256):
            status, gap = c.classify_counter(last, new)
            assert gap == c.counter_gap(last, new) == (new - last) % 256
            assert status == (NEXT if gap == 1 else REPEAT if gap == 0 else JUMP)


def test_rejections_can_be_counted_by_reason():
    rejected = [0] * len(c.FrameError)
    good = c.encode_encoder(1, 2, 3)
    for data in (good, good[:5], good[:7] + bytes((good[7] ^ 1,)), b""):
        code, _ = c.decode_encoder_checked(data)
        rejected[code] += 1
    assert rejected == [1, 2, 1]
