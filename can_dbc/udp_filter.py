"""A kernel filter for python-can's udp_multicast: drop the frames a process sent itself, and any ids it never
needs, before they wake it.

Own frames: every socket on the multicast group receives the group's datagrams, its own included
(IP_MULTICAST_LOOP). python-can sends from its receiving socket (port 43113, shared by every process in the
namespace), so a process cannot tell its own datagrams from another's. `can_dbc.udp_bus.NoEchoUdpBus` sends from
a socket of its own instead (an ephemeral port, unique in the namespace): the filter drops every datagram whose
UDP source port is that one (offset 0 of what the filter sees, the UDP header), exactly and only the process'
own, as a SocketCAN socket does not receive its own frames.

Unneeded ids: python-can packs a frame as a msgpack map whose first keys have a fixed layout when the timestamp
is a float (as in every can.Message):

    0x8b | 0xa9 "timestamp" | 0xcb f64 | 0xae "arbitration_id" | id | 0xae "is_extended_id" | 0xc2/0xc3

the id at payload offset 35 in msgpack's shortest form: a positive fixint (the byte itself, ids < 0x80), 0xcc u8
(0x80-0xff), 0xcd u16 big-endian (0x100-0xffff) or 0xce u32 (0x10000 and up: extended ids). The filter decodes
each form and then checks the is_extended_id flag that follows (its offset depends on the form), so a standard
id in the drop list drops only standard frames, an extended one only extended frames. The filter sees the
datagram from its UDP header (8 bytes). Anything that does not match that layout exactly, or is too short for
it (classic BPF drops a packet on a load past its end, so the length is checked first), is accepted
(fail-open): the process then classifies it (and counts it malformed if it does not decode). Linux only;
`attach` returns False where it cannot attach.
"""

from __future__ import annotations

import ctypes
import socket
import struct

SO_ATTACH_FILTER = 26
UDP_HDR = 8
ID_AT = 35  # payload offset of the id's first byte (its marker, or the fixint itself)
# classic BPF opcodes (linux/filter.h)
_LD_W_ABS, _LD_H_ABS, _LD_B_ABS, _LD_W_LEN = 0x20, 0x28, 0x30, 0x80
_JEQ_K, _JGE_K = 0x15, 0x35
_RET_K = 0x06
_TAX, _TXA = 0x07, 0x87
ACCEPT, DROP = 0xFFFFFFFF, 0
MSGPACK_FALSE, MSGPACK_TRUE = 0xC2, 0xC3
# id forms: (marker byte or None for a fixint, load opcode of the value, its offset, its size in bytes)
_FORMS = ((0xCC, _LD_B_ABS, 1), (0xCD, _LD_H_ABS, 2), (0xCE, _LD_W_ABS, 4))
_EXT_KEY = 15  # 0xae + "is_extended_id": the flag's value follows the id by this many bytes
MIN_FRAME = ID_AT + 1 + 4 + _EXT_KEY + 1  # payload bytes the longest form needs (a frame is longer still)


class _Asm:
    """Classic BPF with symbolic labels (jumps are resolved at the end, forward only, as BPF requires)."""

    def __init__(self) -> None:
        self.code: list[tuple[int, object, object, int]] = []
        self.labels: dict[str, int] = {}

    def op(self, code: int, k: int = 0, jt: object = 0, jf: object = 0) -> None:
        self.code.append((code, jt, jf, k))

    def label(self, name: str) -> None:
        self.labels[name] = len(self.code)

    def assemble(self) -> list[bytes]:
        out = []
        for i, (code, jt, jf, k) in enumerate(self.code):
            rel = [self.labels[j] - i - 1 if isinstance(j, str) else j for j in (jt, jf)]
            if any(not 0 <= r <= 255 for r in rel):
                raise ValueError("BPF jump out of range")
            out.append(struct.pack("HBBI", code, rel[0], rel[1], k))
        return out


def program(drop_ids: tuple[int, ...] = (), own_port: int | None = None,
            drop_extended: tuple[int, ...] = ()) -> list[bytes]:
    """The filter: drop datagrams from UDP source port `own_port` (the process' own), and frames whose layout
    matches and whose standard id is in `drop_ids` (or extended id in `drop_extended`); accept the rest."""
    std = sorted({i for i in drop_ids if 0 <= i <= 0x7FF})
    ext = sorted({i for i in drop_extended if 0 <= i <= 0x1FFF_FFFF})
    a = _Asm()
    if own_port is not None:
        a.op(_LD_H_ABS, 0)                               # UDP source port
        a.op(_JEQ_K, own_port, "drop", 0)
    if std or ext:
        a.op(_LD_W_LEN)                                  # a load past the end would drop: shorter ones pass
        a.op(_JGE_K, UDP_HDR + MIN_FRAME, 0, "accept")
        for off, val in ((0, 0x8B), (1, 0xA9), (11, 0xCB), (20, 0xAE)):
            a.op(_LD_B_ABS, UDP_HDR + off)
            a.op(_JEQ_K, val, 0, "accept")
        a.op(_LD_B_ABS, UDP_HDR + ID_AT)
        a.op(_JGE_K, 0x80, 0, "fixint")
        for marker, _, _ in _FORMS:
            a.op(_JEQ_K, marker, f"form{marker:x}", 0)
        a.op(_RET_K, ACCEPT)
        forms = [("fixint", None, 0)] + [(f"form{m:x}", (ld, n), n) for m, ld, n in _FORMS]
        for name, load, n in forms:
            a.label(name)
            if load is not None:
                a.op(load[0], UDP_HDR + ID_AT + 1)       # the id's value after its marker
            a.op(_TAX)                                   # X = id
            a.op(_LD_B_ABS, UDP_HDR + ID_AT + 1 + n + _EXT_KEY)  # the is_extended_id flag
            a.op(_JEQ_K, MSGPACK_FALSE, f"{name}std", 0)
            a.op(_JEQ_K, MSGPACK_TRUE, f"{name}ext", "accept")
            for kind, ids in (("std", std), ("ext", ext)):
                a.label(f"{name}{kind}")
                a.op(_TXA)
                for fid in ids:
                    a.op(_JEQ_K, fid, "drop", 0)
                a.op(_RET_K, ACCEPT)
    a.label("accept")
    a.op(_RET_K, ACCEPT)
    a.label("drop")
    a.op(_RET_K, DROP)
    return a.assemble()


def attach(sock: socket.socket, prog: list[bytes]) -> bool:
    """Attach (replacing any earlier) filter program to a socket; False if the kernel refused it."""
    code = b"".join(prog)
    buf = ctypes.create_string_buffer(code)
    fprog = struct.pack("HL", len(code) // 8, ctypes.addressof(buf))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    return True


def attach_drop_ids(bus: object, drop_ids: tuple[int, ...]) -> bool:
    """Attach the id filter to a python-can UdpMulticastBus' socket, keeping a NoEchoUdpBus' own-frame drop;
    False if this is not one or it failed."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket) or not drop_ids:
        return False
    if not attach(sock, program(drop_ids, getattr(bus, "echo_port", None))):
        return False
    bus.drop_ids = tuple(drop_ids)  # type: ignore[attr-defined] - what the kernel drops now (bus_report)
    return True
