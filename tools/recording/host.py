"""What the recorder asks of the host: the clock offset, package versions, socket receive buffers and
drop counters, the Unix datagram queue length and a real-time priority."""

from __future__ import annotations

import fcntl
import os
import platform
import socket
import struct
import time
from pathlib import Path
from typing import Any

SO_TIMESTAMPNS = 35          # Linux; also SCM_TIMESTAMPNS
SO_RCVBUFFORCE = 33
F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
BUS_RCVBUF = 32 << 20        # bytes asked for the bus socket (the kernel doubles it)
TELEMETRY_RCVBUF = 16 << 20
PIPE_SIZE = 1 << 20          # receive -> writer pipe (fs.pipe-max-size allows 1 MiB by default)
UNIX_QLEN = 65536            # net.unix.max_dgram_qlen inside a private namespace (default 10)
TIMESPEC = struct.Struct("@qq")   # struct timespec


def realtime_minus_monotonic_ns(samples: int = 7) -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC, from the tightest of a few bracketed readings."""
    best = None
    for _ in range(samples):
        a = time.monotonic_ns()
        r = time.time_ns()
        b = time.monotonic_ns()
        if best is None or b - a < best[0]:
            best = (b - a, r - (a + b) // 2)
    return best[1]


def versions() -> dict[str, str]:
    from importlib import metadata as importlib_metadata  # (~0.04 CPU-s: only where versions are recorded)

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("bsm-hil", "python-can", "cantools", "mcap", "numpy", "zstandard", "msgpack"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out



def enlarge_rcvbuf(sock: socket.socket | None, size: int) -> int:
    """Ask for a large receive buffer (FORCE needs CAP_NET_ADMIN); returns what the kernel granted."""
    if sock is None:
        return 0
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    try:
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        return 0


def bus_socket(bus: Any) -> socket.socket | None:
    """The kernel socket under a python-can bus, where there is one (socketcan, udp_multicast)."""
    s = getattr(bus, "socket", None)
    if isinstance(s, socket.socket):
        return s
    mc = getattr(bus, "_multicast", None)
    s = getattr(mc, "_socket", None)
    return s if isinstance(s, socket.socket) else None


def udp_drops(sock: socket.socket | None) -> int | None:
    """The kernel's drop counter of a UDP socket (/proc/net/udp, this namespace), None if unknown."""
    if sock is None or sock.type != socket.SOCK_DGRAM or sock.family not in (socket.AF_INET, socket.AF_INET6):
        return None
    inode = str(os.fstat(sock.fileno()).st_ino)
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) >= 13 and parts[9] == inode:
                return int(parts[-1])
    return None


def raise_unix_qlen(qlen: int = UNIX_QLEN) -> int | None:
    """Raise net.unix.max_dgram_qlen, but ONLY inside the launcher's private network namespace (the
    sysctl is per namespace; the host's own is never touched). Returns the value in force."""
    from can_dbc.transport import in_private_netns

    path = Path("/proc/sys/net/unix/max_dgram_qlen")
    try:
        cur = int(path.read_text())
    except (OSError, ValueError):
        return None
    if in_private_netns() and cur < qlen:
        try:
            path.write_text(str(qlen))
            cur = qlen
        except OSError:
            pass
    return cur


def raise_priority(rt_priority: int) -> str:
    """SCHED_FIFO at `rt_priority` for the whole recorder (threads inherit it), below the controller (80)
    and the emulator (70), so they always preempt it; else nice -10; else unchanged. Why: the senders'
    socket buffers hold only ~160 telemetry datagrams (~10 ms of a lockstep run), so the receive
    thread must get the CPU at once even when other work fills both vCPUs."""
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            return f"SCHED_FIFO {rt_priority}"
        except (OSError, AttributeError):
            pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        return "nice -10"
    except OSError:
        return "unchanged (no permission)"


class ListenSocket:
    """The udp-netns bus as the recorder hears it, without python-can: one UDP socket joined to the group with the
    options python-can's udp_multicast sets on its own (SO_REUSEADDR and SO_REUSEPORT, SO_TIMESTAMPNS, bound to the
    group's port, IP_ADD_MEMBERSHIP), and nothing sent. Why: the receive process reads that socket directly
    (rx_ns.ns_reader, through `_multicast._socket` as on python-can's bus), so python-can would be imported (~0.14
    CPU-s, a third of the process's start) only to open it. Only inside a private namespace, as open_bus."""

    def __init__(self, group: str, port: int = 43113) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.bind(("", port))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_pton(socket.AF_INET, group) + struct.pack("@I", socket.INADDR_ANY))
        except OSError:
            sock.close()
            raise
        self._multicast = type("Multicast", (), {"_socket": sock, "group": group, "ip_version": 4,
                                                  "timestamp_nanosecond": True})()
        self.channel_info = f"udp_netns {group} (listen only, the recorder's)"

    def fileno(self) -> int:
        return self._multicast._socket.fileno()

    def recv(self, timeout: float | None = None) -> None:  # noqa: ARG002 - (read through ns_reader, never here)
        raise OSError("the recorder's udp-netns socket is read through its kernel-timestamp reader")

    def shutdown(self) -> None:
        self._multicast._socket.close()


def listen_socket(spec: Any) -> ListenSocket | None:
    """A ListenSocket for a udp-netns spec with an IPv4 group (msgpack there to parse its datagrams), else None
    (the caller opens the bus with python-can, can_dbc.transport.open_bus)."""
    from can_dbc.transport import DEFAULT_UDP_GROUP, in_private_netns

    if getattr(spec, "kind", None) != "udp-netns" or not in_private_netns():
        return None  # (outside a private namespace open_bus refuses, with its one line)
    try:
        import msgpack  # noqa: F401 - rx_ns parses the datagrams with it
    except ImportError:
        return None
    group = spec.channel or DEFAULT_UDP_GROUP
    try:
        socket.inet_pton(socket.AF_INET, group)
    except OSError:
        return None  # an IPv6 group: python-can's bus
    return ListenSocket(group)
