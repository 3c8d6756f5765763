"""The controller's lean realtime path (issue 25 items 1-2): the compiled frame arithmetic gives the interpreted
codec's bytes and verdicts, the drive IO sends exactly what the codec encodes, the telemetry sender keeps its
drop-and-count contract on a connected socket, and the udp reader never blocks a drain. All in process, no
clock asserted."""

from __future__ import annotations

import math
import os
import random
import socket
import struct

import pytest

from can_dbc import codec
from can_dbc import frame_fast as ff
from hil_contracts.telemetry import CTRL_FIELDS, TelemetrySender, bind_receiver, decode


def _reference_crc7(d: bytes, frame_id: int) -> int:
    """CRC-8/SAE-J1850 over the id (2 bytes LE) and bytes 0..6, bit by bit (no table: independent of frame_fast)."""
    c = 0xFF
    for b in (frame_id & 0xFF, frame_id >> 8, *d[:7]):
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c ^ 0xFF


def _reference_torque(tau1: float, tau2: float, counter: int, echo: int, flags: int) -> bytes:
    raw = [32767 if r >= 32767.0 else -32767 if r <= -32767.0 else round(r) for r in (tau1 / 0.001, tau2 / 0.001)]
    p = struct.pack("<hhBBB", raw[0], raw[1], counter & 0xFF, echo & 0xFF, flags)
    return p + bytes((_reference_crc7(p, codec.TORQUE_ID),))


def test_torque_frame_is_the_reference_encoding_for_any_torque():
    rng = random.Random(25)
    taus = [0.0, -0.0, 0.0005, -0.0005, 0.0015, 32.767, -32.767, 40.0, -1e9, math.inf, -math.inf, 1e-300]
    taus += [rng.uniform(-40.0, 40.0) for _ in range(500)]
    for tau in taus:
        counter, echo = rng.randrange(-300, 600), rng.randrange(600)
        want = _reference_torque(tau, -tau * 0.7, counter, echo, 1)
        assert codec.encode_torque(tau, -tau * 0.7, counter, echo, 1) == want, tau
        assert ff.torque_frame(tau, -tau * 0.7, counter, echo, 1, codec._SEED_TORQUE) == want, tau
    for bad in (math.nan, -math.nan):
        with pytest.raises(ValueError):
            ff.torque_frame(bad, 0.0, 0, 0, 0, codec._SEED_TORQUE)
    with pytest.raises(TypeError):  # a float counter is refused, as `x & 0xFF` refused it in the interpreted codec
        codec.encode_torque(0.0, 0.0, 1.5, 0, 0)


def test_encoder_decode_accepts_any_bytes_like_and_rejects_length_and_crc():
    rng = random.Random(22)
    for _ in range(300):
        c1, c2, k = rng.randrange(-8388608, 8388608), rng.randrange(-8388608, 8388608), rng.randrange(256)
        frame = codec.encode_encoder(c1, c2, k)
        assert frame[7] == _reference_crc7(frame, codec.ENCODER_ID)
        for form in (frame, bytearray(frame), memoryview(frame)):
            assert ff.encoder_values(form, codec._SEED_ENCODER) == (ff.OK, (c1, c2, k))
            assert codec.decode_encoder_checked(form) == (codec.FrameError.OK, (c1, c2, k))
        flipped = bytearray(frame)
        flipped[rng.randrange(8)] ^= 1 << rng.randrange(8)
        assert codec.decode_encoder_checked(bytes(flipped)) == (codec.FrameError.BAD_CRC, None)
        for n in (0, 7, 9):
            assert codec.decode_encoder_checked((frame * 2)[:n]) == (codec.FrameError.BAD_LENGTH, None)


def test_bus_io_sends_the_codecs_torque_frame():
    """The drive IO's compiled encode is byte for byte the codec's, counter and echo included."""
    import can

    from firmware_py.bus_io import BusIO, Counters

    bus = can.Bus(interface="virtual", channel="lean-tick", receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel="lean-tick")
    try:
        io = BusIO(bus, Counters())
        for i, (tau, enabled) in enumerate(((1.2345, True), (-40.0, True), (0.0, False))):
            io.send_torque(tau, -tau, 300 + i, enabled)
            msg = peer.recv(1.0)
            assert msg is not None and msg.arbitration_id == codec.TORQUE_ID
            assert bytes(msg.data) == codec.encode_torque(tau, -tau, i, 300 + i, 1 if enabled else 0)
        assert io.c.torque_sent == 3
    finally:
        bus.shutdown()
        peer.shutdown()


def test_telemetry_connects_drops_without_a_recorder_and_finds_a_new_one(tmp_path):
    """Connected once the recorder is there (no path lookup per datagram); a recorder gone is counted as drops,
    and one bound again at the same path gets the datagrams again, in sequence."""
    path = str(tmp_path / "t.sock")
    tel = TelemetrySender(path)
    vals = tuple(float(i) for i in range(len(CTRL_FIELDS)))
    tel.ctrl(vals)
    assert (tel.sent, tel.dropped, tel.connected) == (0, 1, False)  # nobody bound yet
    rx = bind_receiver(path)
    rx.settimeout(1.0)
    tel.ctrl(vals)
    tel.ctrl(vals)
    assert (tel.sent, tel.connected) == (2, True)
    assert [decode(rx.recv(4096))[1] for _ in range(2)] == [2, 3]
    rx.close()
    os.unlink(path)
    tel.ctrl(vals)  # the recorder went away: dropped, counted, and the next one goes by path again
    assert tel.dropped == 2 and not tel.connected
    rx2 = bind_receiver(path)
    rx2.settimeout(1.0)
    tel.ctrl(vals)
    got = decode(rx2.recv(4096))
    assert got is not None and got[0] == "ctrl" and got[1] == 5 and tel.connected
    rx2.close()
    tel.close()


def test_udp_reader_drains_an_empty_queue_without_waiting_and_skips_foreign_datagrams():
    """UdpReceiver (can_dbc.udp_wire): recv(0) on an empty socket returns None at once (poll, no exception), a
    foreign datagram is counted in bus.malformed and the frame behind it is still read."""
    import can
    from can.interfaces.udp_multicast.utils import pack_message

    from can_dbc.udp_wire import UdpReceiver

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_TIMESTAMPNS", 35), 1)
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    class _Bus:
        malformed = 0

    bus = _Bus()
    ts = struct.Struct("@ll")
    recv = UdpReceiver(bus, rx, socket.CMSG_SPACE(ts.size), ts, None)
    try:
        assert recv(0.0) is None
        tx.sendto(b"\x00not msgpack of a frame", rx.getsockname())
        frame = codec.encode_encoder(1, 2, 3)
        tx.sendto(pack_message(can.Message(arbitration_id=codec.ENCODER_ID, data=frame, is_extended_id=False)),
                  rx.getsockname())
        got = recv(1.0)
        assert got is not None and got.arbitration_id == codec.ENCODER_ID and bytes(got.data) == frame
        assert got.timestamp > 0.0 and bus.malformed == 1
        assert recv(0.0) is None
    finally:
        rx.close()
        tx.close()
