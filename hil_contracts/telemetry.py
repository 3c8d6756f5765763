"""Side channel for loop internals and ground truth: non-blocking Unix datagrams, never on the bus.

The controller and the emulator send one fixed-layout datagram per tick / sample to a Unix
datagram socket that the recorder binds. Sending never blocks the tick: the socket is
non-blocking, and a datagram that does not fit (recorder slow, dead or absent) is dropped
and counted. Unix sockets bound to a path are not network traffic and work across the
launcher's private network namespace.

Datagram kinds (first byte), little-endian doubles after an 8-byte header (kind, pad, seq u32):
    b"C" controller tick: records.CTRL_TICK
    b"T" emulator truth:  records.TRUTH
    b"E" event: UTF-8 JSON {"t": epoch, "source": str, "text": str}
"""

from __future__ import annotations

import json
import os
import socket
import struct
import time

from hil_contracts.records import CTRL_TICK, DATAGRAM_HEADER, TRUTH

CTRL_FIELDS = CTRL_TICK.names
TRUTH_FIELDS = TRUTH.names

_HDR = struct.Struct(DATAGRAM_HEADER)
CTRL_STRUCT = CTRL_TICK.datagram()
TRUTH_STRUCT = TRUTH.datagram()


class TelemetrySender:
    """Fire-and-forget datagrams; `dropped` counts what could not be sent without blocking."""

    __slots__ = ("path", "sock", "seq", "sent", "dropped", "connected")

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.sock: socket.socket | None = None
        self.seq = self.sent = self.dropped = 0
        self.connected = False  # connected to the recorder's bound path (see _send)
        if path:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self.sock.setblocking(False)
            # a few MiB of send buffer: the margin that rides out a recorder's pause (~160 datagrams
            # with the default); FORCE past rmem_max when root, else what the kernel allows
            for opt in (getattr(socket, "SO_SNDBUFFORCE", None), socket.SO_SNDBUF):
                if opt is None:
                    continue
                try:
                    self.sock.setsockopt(socket.SOL_SOCKET, opt, 4 << 20)
                    break
                except OSError:
                    continue

    def send(self, data: bytes) -> None:
        """Connected once the recorder's path is there: a sendto to a path converts it and looks it up in the kernel
        on every datagram (measured in perf: ~4 % of the controller's CPU at 1 kHz). A recorder gone (ECONNREFUSED)
        or replaced falls back to sendto by path, which connects again once it is answered. (Public: the compiled
        firmware packs its tick datagram itself, CTRL_STRUCT with `next_seq()`, without a tuple of 36 values.)"""
        if self.sock is None:
            return
        try:
            if self.connected:
                self.sock.send(data)
            else:
                self.sock.sendto(data, self.path)
                self._connect()
            self.sent += 1
        except BlockingIOError:  # EAGAIN (the recorder's queue is full): drop, never block
            self.dropped += 1
        except OSError:  # ENOENT/ECONNREFUSED (no recorder, or it went): drop; by path again from the next one
            self.dropped += 1
            self.connected = False

    def next_seq(self) -> int:
        """The next datagram's sequence number (u32)."""
        self.seq += 1
        return self.seq & 0xFFFFFFFF

    def _connect(self) -> None:
        if self.sock is None or self.path is None:
            return
        try:
            self.sock.connect(self.path)
            self.connected = True
        except OSError:
            self.connected = False

    def ctrl(self, values: tuple[float, ...]) -> None:
        if self.sock is not None:
            self.seq += 1
            self.send(CTRL_STRUCT.pack(b"C", self.seq & 0xFFFFFFFF, *values))

    def truth(self, values: tuple[float, ...]) -> None:
        if self.sock is not None:
            self.seq += 1
            self.send(TRUTH_STRUCT.pack(b"T", self.seq & 0xFFFFFFFF, *values))

    def event(self, source: str, text: str) -> None:
        if self.sock is not None:
            self.seq += 1
            body = json.dumps({"t": time.time(), "source": source, "text": text}).encode()
            self.send(_HDR.pack(b"E", self.seq & 0xFFFFFFFF) + body)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def decode(datagram: bytes) -> tuple[str, int, dict] | None:
    """(kind, seq, fields) of one datagram, or None if malformed (never raises)."""
    if len(datagram) < _HDR.size:
        return None
    kind, seq = _HDR.unpack_from(datagram)
    try:
        if kind == b"C" and len(datagram) == CTRL_STRUCT.size:
            return "ctrl", seq, dict(zip(CTRL_FIELDS, CTRL_STRUCT.unpack(datagram)[2:], strict=True))
        if kind == b"T" and len(datagram) == TRUTH_STRUCT.size:
            return "truth", seq, dict(zip(TRUTH_FIELDS, TRUTH_STRUCT.unpack(datagram)[2:], strict=True))
        if kind == b"E":
            return "event", seq, json.loads(datagram[_HDR.size:].decode())
    except (ValueError, UnicodeDecodeError):
        return None
    return None


def bind_receiver(path: str, rcvbuf: int = 8 << 20) -> socket.socket:
    """The recorder's end: a bound datagram socket with a large receive buffer."""
    if os.path.exists(path):
        os.unlink(path)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.bind(path)
    return s
