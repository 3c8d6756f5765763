"""Opening the CAN bus: one spec string -> a python-can `BusABC`, whatever the transport.

Spec strings (command line `--bus`, config, or python-can's CAN_INTERFACE/CAN_CHANNEL):
    auto                    env if CAN_INTERFACE is set, else socketcan:vcan0 when SocketCAN
                            works here, else udp-netns
    socketcan:CHANNEL       real SocketCAN (vcan0, can0)
    udp-netns[:GROUP]       python-can udp_multicast without the echo of one's own frames
                            (can_dbc.udp_bus, python-can interface `udp_netns`), ONLY inside a
                            private network namespace made by the launcher (tools.hil.netns)
    virtual[:CHANNEL]       python-can's in-process virtual bus (unit tests)
    env                     python-can's own configuration (CAN_INTERFACE, CAN_CHANNEL, ~/can.ini)
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from can_dbc.netns_id import HOST_NETNS_ENV, NETNS_ENV, current_netns, in_private_netns  # noqa: F401

if TYPE_CHECKING:
    import can

# python-can is imported where a bus is opened or a frame built, not with this module: a process that only parses a
# spec (the recorder on the udp-netns bus: tools.recording.host.listen_socket) never pays its ~0.14 CPU-s import

IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # linux/in.h; Python 3.11 lacks the name
DEFAULT_UDP_GROUP = "239.74.163.2"  # IPv4 multicast, routed to lo inside the private namespace


class BusSpecError(ValueError):
    """A bus spec that cannot be used here; str() is a one-line explanation."""


@dataclass(frozen=True)
class BusSpec:
    kind: str      # socketcan | udp-netns | virtual | env
    channel: str

    def __str__(self) -> str:
        return f"{self.kind}:{self.channel}" if self.channel else self.kind


def socketcan_available(channel: str = "vcan0") -> tuple[bool, str]:
    """Can this process open a raw CAN socket on `channel`? (False, reason) otherwise."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return False, f"the kernel refuses AF_CAN ({e.strerror})"
    s.close()
    if not Path(f"/sys/class/net/{channel}").exists():
        return False, f"no interface {channel}"
    return True, ""


def parse_bus_spec(spec: str) -> BusSpec:
    kind, _, channel = spec.partition(":")
    if kind == "auto":
        if os.environ.get("CAN_INTERFACE"):  # python-can's convention: the environment decides
            return BusSpec("env", "")
        ok, _ = socketcan_available("vcan0")
        return BusSpec("socketcan", "vcan0") if ok else BusSpec("udp-netns", DEFAULT_UDP_GROUP)
    if kind == "socketcan":
        return BusSpec(kind, channel or "vcan0")
    if kind in ("udp-netns", "udp_multicast"):
        return BusSpec("udp-netns", channel or DEFAULT_UDP_GROUP)
    if kind == "virtual":
        return BusSpec(kind, channel or "bsm-hil")
    if kind == "env":
        return BusSpec(kind, "")
    raise BusSpecError(f"--bus: unknown bus {spec!r} (auto, socketcan:CHANNEL, udp-netns, virtual, env)")


def open_bus(spec: BusSpec | str, receive_own_messages: bool = False, fd: bool = False) -> can.BusABC:
    """Open the bus; every failure is a one-line BusSpecError. fd: SocketCAN in CAN FD mode (udp_multicast
    carries FD frames always)."""
    import can

    if isinstance(spec, str):
        spec = parse_bus_spec(spec)
    try:
        if spec.kind == "socketcan":
            ok, why = socketcan_available(spec.channel)
            if not ok:
                raise BusSpecError(f"socketcan:{spec.channel}: not available here ({why})")
            return can.Bus(interface="socketcan", channel=spec.channel,
                           receive_own_messages=receive_own_messages, **({"fd": True} if fd else {}))
        if spec.kind == "udp-netns":
            if not in_private_netns():
                raise BusSpecError("udp-netns: refusing to send multicast from this network namespace; "
                                   "run through `bsm-hil run`, which makes a private one")
            from can_dbc.udp_bus import NoEchoUdpBus

            return NoEchoUdpBus(channel=spec.channel, receive_own_messages=receive_own_messages)
        if spec.kind == "virtual":
            return can.Bus(interface="virtual", channel=spec.channel,
                           receive_own_messages=receive_own_messages)
        bus = can.Bus()  # python-can's own configuration
        if getattr(bus, "channel_info", "").startswith("udp_multicast") and not in_private_netns():
            bus.shutdown()
            raise BusSpecError("env: python-can config selects udp_multicast outside a private namespace")
        return bus
    except BusSpecError:
        raise
    except (can.CanError, OSError, ValueError, ImportError) as e:
        raise BusSpecError(f"{spec}: cannot open ({e})") from None


def send_only(bus: can.BusABC) -> None:
    """Make `bus` transmit-only, so the kernel drops every frame before it would wake or queue for this
    process: on udp_multicast the socket leaves the group (sending to a group needs no membership); on
    SocketCAN a filter that matches nothing we use (extended id 0). Best effort: a bus without either is left."""
    import struct

    import can

    mc = getattr(bus, "_multicast", None)
    sock = getattr(mc, "_socket", None)
    if sock is not None and getattr(mc, "ip_version", 4) == 4:
        req = socket.inet_pton(socket.AF_INET, mc.group) + struct.pack("@I", socket.INADDR_ANY)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, req)
            # leaving is not enough on Linux: a socket bound to the group's port still gets every datagram of
            # any group another socket joined on that interface (IP_MULTICAST_ALL, on by default). Unread, that
            # queue filled and every sender paid the kernel's copy to it (a send 6.8 µs with one member, 14.0 µs
            # with four; docs/benchmarks.md)
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        except OSError:
            pass
        return
    if getattr(bus, "channel_info", "").startswith("socketcan") or type(bus).__name__ == "SocketcanBus":
        try:
            bus.set_filters([{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}])
        except (can.CanError, OSError, ValueError):
            pass


def receive_only(bus: can.BusABC, ids: tuple[int, ...]) -> bool:
    """Kernel receive filters where the bus has them (SocketCAN can_filters): only these standard ids reach
    the process. Returns whether a filter was set (udp_multicast and the virtual bus have none)."""
    import can

    if not (getattr(bus, "channel_info", "").startswith("socketcan") or type(bus).__name__ == "SocketcanBus"):
        return False
    try:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
    except (can.CanError, OSError, ValueError):
        return False
    return True


def filter_bus(bus: can.BusABC, own_ids: tuple[int, ...], rx_ids: tuple[int, ...]) -> str:
    """Drop what this process does not need as early as the bus allows; returns what was set, in words."""
    if receive_only(bus, rx_ids):
        return f"SocketCAN can_filters: only {', '.join(f'0x{i:03x}' for i in rx_ids)}"
    from can_dbc.udp_filter import attach_drop_ids

    if attach_drop_ids(bus, own_ids):
        return f"udp_multicast BPF: own/unneeded {', '.join(f'0x{i:03x}' for i in own_ids)} dropped in the kernel"
    return "none on this bus"


class Frame:
    """A received frame with the fields the controller and the emulator read (a lighter can.Message)."""

    __slots__ = ("arbitration_id", "data", "timestamp", "is_extended_id", "is_error_frame", "is_remote_frame",
                 "is_fd", "dlc")

    def __init__(self, d: dict, timestamp: float) -> None:
        self.arbitration_id = d["arbitration_id"]
        self.data = d["data"]
        self.timestamp = timestamp
        self.is_extended_id = d["is_extended_id"]
        self.is_error_frame = d["is_error_frame"]
        self.is_remote_frame = d["is_remote_frame"]
        self.is_fd = d.get("is_fd", False)
        self.dlc = d.get("dlc", len(self.data))


def bus_report(bus: can.BusABC) -> dict:
    """What the bus itself rejected or dropped, for the process' JSON (`bus_rx`)."""
    out: dict = {"malformed": getattr(bus, "malformed", None)}  # None: a bus that cannot count them
    if getattr(bus, "echo_port", None) is not None:
        out["own_frames_dropped_in_kernel"] = bool(getattr(bus, "echo_filtered", False))
    return out


def fast_receiver(bus: can.BusABC):  # noqa: ANN201 - recv(timeout) -> Frame | can.Message | None
    """`bus.recv`, or for python-can's udp_multicast the same datagrams read straight from its socket: poll(0)
    to drain, select to wait, recvmsg only on a queued datagram (no exception per empty queue), the kernel receive
    time from SO_TIMESTAMPNS as python-can reads it, and msgpack's map into a `Frame` with only the checks the
    profiles rely on (the types and ranges of id and data; each profile checks the fields it uses). A datagram
    that is not a python-can frame (a foreign sender: random bytes, msgpack of another shape) is counted in
    `bus.malformed` and skipped; the wait goes on for the rest of `timeout`."""
    import struct

    mc = getattr(bus, "_multicast", None)
    sock = getattr(mc, "_socket", None)
    if not isinstance(sock, socket.socket) or not getattr(mc, "timestamp_nanosecond", False):
        return bus.recv
    try:
        import msgpack  # noqa: F401 - the reader's generic path (can_dbc.udp_wire.UdpReceiver)
    except ImportError:
        return bus.recv
    if not hasattr(bus, "malformed"):
        bus.malformed = 0  # type: ignore[attr-defined]
    rsock = socket.socket(fileno=os.dup(sock.fileno()))
    rsock.settimeout(0.0)
    anc = mc.received_ancillary_buffer_size
    ts = struct.Struct(mc.received_timestamp_struct)
    from can_dbc.udp_wire import UdpReceiver

    echo = getattr(bus, "echo_port", None) if not getattr(bus, "echo_filtered", True) else None
    return UdpReceiver(bus, rsock, anc, ts, echo)  # (can_dbc.udp_wire, compiled with the core)


def fast_sender(bus: can.BusABC, timeout: float | None = None):  # noqa: ANN201 - send(fid, data) -> None
    """send(fid, data): one standard data frame, as `bus.send(can.Message(...), timeout)` would send it. On the
    udp_netns bus (can_dbc.udp_bus) the datagram python-can's udp_multicast would write is written straight from
    the id and the data (the same msgpack map, byte for byte: tests/test_udp_bus.py; a prefix and a suffix per id
    and length, computed once, as can_dbc.udp_wire does) from a duplicate of the bus' own sending socket (the same
    source port, so the echo filter still drops it at home). Why: building a can.Message and its dict costs 3-4
    times the pack itself, once a frame, and a drive profile sends two to four frames a period. That socket is
    non-blocking whatever `timeout` says: Python polls before every sendto on a socket with a timeout (a syscall
    a frame), and a multicast send on loopback never waits (the kernel hands the datagram to every member at
    once); a full send buffer would be a failed send. Any other bus: the plain path with `timeout`. A failed send
    raises can.CanError, as there."""
    import can

    tx, dest = getattr(bus, "_tx", None), getattr(bus, "_dest", None)
    if not isinstance(tx, socket.socket) or dest is None:
        def send(fid: int, data: bytes) -> None:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=timeout)

        return send
    from can_dbc.udp_wire import _parts

    sock = socket.socket(tx.family, tx.type, fileno=os.dup(tx.fileno()))
    sock.settimeout(0.0)
    parts: dict[int, tuple[bytes, bytes]] = {}  # (id << 4 | length) -> pack_message's bytes around the data
    sendto = sock.sendto

    def send(fid: int, data: bytes) -> None:
        p = parts.get(fid << 4 | len(data))
        if p is None:
            if len(data) > 8:
                raise can.CanOperationError(f"udp_netns: {len(data)} data bytes in a classic frame")
            p = parts[fid << 4 | len(data)] = _parts(fid, len(data))
        try:
            sendto(p[0] + data + p[1], dest)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as e:
            raise can.CanOperationError(f"udp_netns: failed to send ({e})") from e

    send.socket = sock  # type: ignore[attr-defined] - closed with the process
    return send
