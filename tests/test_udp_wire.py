"""The project's own udp datagram reader and writer (can_dbc.udp_wire) against python-can's: the sender writes
the bytes pack_message writes, and the reader gives the frame msgpack's generic path gives, or declines (None)
for every other datagram, so that path (with its checks) still decides."""

from __future__ import annotations

import random

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message

from can_dbc.transport import Frame
from can_dbc.udp_wire import _parts, fast_sender, parse_standard

FIELDS = ("arbitration_id", "data", "timestamp", "is_extended_id", "is_error_frame", "is_remote_frame", "is_fd",
          "dlc")


def _generic(datagram: bytes, ts: float) -> Frame:
    d = msgpack.unpackb(datagram, raw=False)
    f = Frame(d, ts)
    f.is_extended_id, f.is_error_frame = d["is_extended_id"] is True, d["is_error_frame"] is True
    f.is_remote_frame, f.is_fd = d["is_remote_frame"] is True, d.get("is_fd") is True
    return f


def test_sender_writes_pack_messages_bytes_for_every_id_form_and_length():
    rng = random.Random(5)
    for fid in (0x000, 0x010, 0x07F, 0x080, 0x0FF, 0x100, 0x200, 0x582, 0x7FF):
        for n in range(9):
            data = bytes(rng.randrange(256) for _ in range(n))
            prefix, suffix = _parts(fid, n)
            want = pack_message(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            assert prefix + data + suffix == want, (hex(fid), n)


def test_reader_gives_the_generic_paths_frame_or_declines():
    rng = random.Random(7)
    msgs = [can.Message(arbitration_id=fid, data=bytes(rng.randrange(256) for _ in range(n)), is_extended_id=False,
                        timestamp=rng.random() * 1e9)
            for fid in (0x000, 0x07F, 0x080, 0x100, 0x7FF) for n in (0, 1, 7, 8)]
    msgs += [can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True),
             can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
             can.Message(arbitration_id=0x123, is_error_frame=True, is_extended_id=False),
             can.Message(arbitration_id=0x12345, data=b"\x01", is_extended_id=True)]
    for m in msgs:
        dg = pack_message(m)
        f = parse_standard(dg, 12.5)
        assert f is not None, m
        g = _generic(dg, 12.5)
        assert [getattr(f, k) for k in FIELDS] == [getattr(g, k) for k in FIELDS], m
    declined = [pack_message(can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True, is_extended_id=False)),
                pack_message(can.Message(arbitration_id=0x100, data=b"\x01", channel="can0", is_extended_id=False)),
                pack_message(can.Message(arbitration_id=0x800, data=b"\x01", is_extended_id=False)),  # not 11 bits
                msgpack.packb({"arbitration_id": 0x100, "data": b"\x01"}), b"", b"\x8b" * 200,
                pack_message(can.Message(arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False))[:-1],
                pack_message(can.Message(arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False)) + b"\x00"]
    for dg in declined:
        assert parse_standard(dg, 0.0) is None, dg[:40]
    for _ in range(2000):  # random bytes and random cuts of a good datagram: never raises
        good = pack_message(msgs[rng.randrange(len(msgs))])
        bad = bytearray(good)
        bad[rng.randrange(len(bad))] = rng.randrange(256)
        f = parse_standard(bytes(bad), 0.0)
        if f is not None:  # a flipped data byte or a value that is still a valid frame: the generic path agrees
            g = _generic(bytes(bad), 0.0)
            assert [getattr(f, k) for k in FIELDS] == [getattr(g, k) for k in FIELDS]
        assert parse_standard(good[:rng.randrange(len(good))], 0.0) is None


def test_sender_on_another_bus_is_python_cans_send():
    bus = can.Bus(interface="virtual", channel="udp-wire-test", receive_own_messages=True)
    try:
        fast_sender(bus)(0x200, b"\x01\x02")
        m = bus.recv(1.0)
        assert m is not None and m.arbitration_id == 0x200 and bytes(m.data) == b"\x01\x02"
    finally:
        bus.shutdown()
