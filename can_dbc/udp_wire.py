"""The project's own reads and writes of its udp bus' datagrams, without can.Message and msgpack's generic map on
the realtime path (issue 25 item 1; docs/architecture.md, "The bus edge").

python-can's udp_multicast carries one msgpack map per frame, always the same eleven keys in the same order
(`can.interfaces.udp_multicast.utils.pack_message`). Building a can.Message and packing that map costs ~19 us
per frame on this VM, unpacking it into a dict ~13 us; for a standard frame only the id and the data differ, so:

- `fast_sender(bus)`: `send(fid, data)` writes the very bytes pack_message would (a prefix and a suffix per id
  and length, computed once from pack_message itself) with the bus' own sending socket; any other bus (SocketCAN,
  PCAN, ... a real drive's) gets can.Message through its `send`, unchanged.
- `parse_standard(datagram, timestamp)`: a datagram in exactly that layout (a classic CAN frame, no channel) ->
  a `Frame`; anything else (FD, a channel name, another sender's map order, a foreign datagram) -> None, and the
  caller takes msgpack's generic path with all its checks (can_dbc.transport.fast_receiver).
Both are bit-for-bit the python-can forms (tests/test_udp_wire.py), so plain udp_multicast programs on the group
and the recorder read them as before.
"""

from __future__ import annotations

import select
import struct
import time
from collections.abc import Callable
from typing import Any

import can
import msgpack

from can_dbc.transport import Frame

_K_TS = b"\x8b\xa9timestamp\xcb"          # map of 11, "timestamp": float64 (8 bytes follow)
_K_ID = b"\xaearbitration_id"
# after the id: "is_extended_id", "is_remote_frame", "is_error_frame" (each a bool), "channel": nil, "dlc"
_K_EXT, _K_RTR, _K_ERR = b"\xaeis_extended_id", b"\xafis_remote_frame", b"\xaeis_error_frame"
_K_CHAN_DLC = b"\xa7channel\xc0\xa3dlc"
_K_DATA = b"\xa4data\xc4"                 # "data": bin 8 (length byte, then the bytes)
_TAIL = b"\xa5is_fd\xc2\xaebitrate_switch\xc2\xb5error_state_indicator\xc2"  # classic CAN: all False
_TRUE = 0xC3
_MIN = 36 + 70 + len(_TAIL)  # the shortest such datagram: a fixint id and no data


def _parts(fid: int, n: int) -> tuple[bytes, bytes]:
    """pack_message's datagram for a standard frame `fid` with n data bytes, split around the data."""
    from can.interfaces.udp_multicast.utils import pack_message

    full = pack_message(can.Message(arbitration_id=fid, data=bytes(n), is_extended_id=False))
    k = full.rindex(_K_DATA) + len(_K_DATA) + 1  # past the bin length byte
    return full[:k], full[k + n:]


def fast_sender(bus: Any, timeout: float = 0.0005) -> Callable[[int, bytes], None]:
    """send(fid, data) of a standard frame; raises can.CanError when it cannot be sent (as bus.send does).
    (`bus` is Any: a can.BusABC or the dry run's ListenOnlyBus; compiled, an annotation is a runtime check.)"""
    tx, dest = getattr(bus, "_tx", None), getattr(bus, "_dest", None)
    if tx is None or dest is None:  # not the project's udp bus: python-can's own send
        def send(fid: int, data: bytes) -> None:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=timeout)

        return send
    tx.settimeout(timeout)
    bus._tx_timeout = timeout  # (NoEchoUdpBus.send compares against it before setting its own)
    parts: dict[int, tuple[bytes, bytes]] = {}
    sendto = tx.sendto

    def send_udp(fid: int, data: bytes) -> None:
        key = fid << 4 | len(data)
        p = parts.get(key)
        if p is None:
            p = parts[key] = _parts(fid, len(data))
        try:
            sendto(p[0] + data + p[1], dest)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as e:
            raise can.CanOperationError(f"udp_netns: failed to send ({e})") from e

    return send_udp


def parse_standard(d: bytes, timestamp: float) -> Frame | None:
    """The Frame of a datagram in pack_message's layout for a classic CAN frame, else None (see the module)."""
    if len(d) < _MIN or d[:12] != _K_TS or d[20:35] != _K_ID:
        return None
    m = d[35]
    if m < 0x80:
        fid, p = m, 36
    elif m == 0xCC:
        fid, p = d[36], 37
    elif m == 0xCD:
        fid, p = d[36] << 8 | d[37], 38
    elif m == 0xCE:
        fid, p = int.from_bytes(d[36:40], "big"), 40
    else:
        return None
    if len(d) < p + 70 + len(_TAIL):
        return None
    ext, rtr, err, n = d[p + 15], d[p + 32], d[p + 48], d[p + 69]
    if (d[p:p + 15] != _K_EXT or d[p + 16:p + 32] != _K_RTR or d[p + 33:p + 48] != _K_ERR
            or d[p + 49:p + 62] != _K_CHAN_DLC or d[p + 63:p + 69] != _K_DATA or n > 8
            or d[p + 70 + n:] != _TAIL or ext | 1 != _TRUE or rtr | 1 != _TRUE or err | 1 != _TRUE):
        return None
    dlc = d[p + 62]
    if dlc >= 0x80 or fid > (0x1FFFFFFF if ext == _TRUE else 0x7FF):
        return None
    f = _new(Frame)
    f.arbitration_id, f.data, f.timestamp, f.dlc = fid, d[p + 70:p + 70 + n], timestamp, dlc
    f.is_extended_id, f.is_remote_frame, f.is_error_frame, f.is_fd = ext == _TRUE, rtr == _TRUE, err == _TRUE, False
    return f


_new = object.__new__


class UdpReceiver:
    """`recv(timeout)` of can_dbc.transport.fast_receiver: the bus' datagrams read from a duplicate of its socket
    (`rsock`, non-blocking), each a `Frame` with the kernel's receive time (SO_TIMESTAMPNS, `ts` its layout), own
    frames (`echo`: our sending port, where the kernel does not drop them) skipped, foreign datagrams counted in
    `bus.malformed`. Compiled with the core: it runs two or three times a tick in both processes.

    poll(0) to drain and select to wait come first, and recvmsg only on a queued datagram, so that the empty queue
    of every drain and wait is not a BlockingIOError: building one calls strerror (gettext, a locale decode),
    measured as ~1 % of the controller's CPU in perf, twice a tick."""

    def __init__(self, bus: Any, rsock: Any, anc: int, ts: Any, echo: int | None) -> None:
        self.bus = bus
        self.rsock = rsock
        self.anc = anc
        self.ts = ts
        self.ts_size: int = ts.size
        self.echo = echo
        self.poller: Any = select.poll()
        self.poller.register(rsock, select.POLLIN)

    def __call__(self, timeout: float | None = None) -> Any:
        end = -1.0
        rsock = self.rsock
        while True:
            if timeout is not None and timeout == 0.0:
                if not self.poller.poll(0):
                    return None
            else:
                if end < 0.0 and timeout is not None:
                    end = time.monotonic() + timeout
                wait = None if timeout is None else max(0.0, end - time.monotonic())
                if not select.select((rsock,), (), (), wait)[0]:
                    return None
            try:
                data, ancdata, _, addr = rsock.recvmsg(4096, self.anc)
            except BlockingIOError:  # (taken by a reader of the same socket in between)
                if timeout is not None and timeout == 0.0:
                    return None
                continue
            f = parse_standard(data, 0.0)  # python-can's own layout of a classic frame: no dict
            if f is not None and len(ancdata) == 1 and len(ancdata[0][2]) == self.ts_size:
                sec, nsec = self.ts.unpack(ancdata[0][2])
                f.timestamp = sec + nsec * 1e-9
                if self.echo is None or addr[1] != self.echo:
                    return f
                continue
            g = self._generic(data, ancdata)
            if g is not None and (self.echo is None or addr[1] != self.echo):
                return g

    def _generic(self, data: bytes, ancdata: Any) -> Frame | None:
        """msgpack's map with the checks the profiles rely on (types and ranges of id and data), or None (counted)."""
        try:
            d = msgpack.unpackb(data, raw=False)
            fid, payload = d["arbitration_id"], d["data"]
            ext = d["is_extended_id"] is True
            if (type(fid) is not int or type(payload) is not bytes or len(payload) > 64
                    or not 0 <= fid <= (0x1FFFFFFF if ext else 0x7FF)):
                raise ValueError("not a CAN frame")
            sec, nsec = self.ts.unpack(ancdata[0][2])
            f = Frame(d, sec + nsec * 1e-9)
            f.is_extended_id = ext
            f.is_error_frame = d["is_error_frame"] is True
            f.is_remote_frame = d["is_remote_frame"] is True
            f.is_fd = d.get("is_fd") is True
            return f
        except (IndexError, KeyError, TypeError, ValueError, AttributeError, struct.error, msgpack.UnpackException):
            self.bus.malformed += 1  # a foreign datagram: counted, skipped
            return None
