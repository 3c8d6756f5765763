"""`udp_netns`: python-can's udp_multicast as a SocketCAN-like bus, for every process on the project's
udp-netns bus and for any python-can program that joins it (canopen, ODrive's examples, `can.viewer`).

    can.Bus(interface="udp_netns", channel="239.74.163.2")     # registered under python-can's `can.interface`
    python -m can.viewer -i udp_netns -c 239.74.163.2

Why not plain `udp_multicast`: python-can's udp_multicast hands every frame back to the process that sent it
(multicast loopback, and one shared port, so it cannot tell its own datagrams from another's). On SocketCAN a
socket does not receive its own frames (unless it asks, CAN_RAW_RECV_OWN_MSGS), and CAN clients are written for
that: canopen's BaseNode402 takes its own RPDO1 for a periodic PDO and never sends the third controlword. This
bus differs from udp_multicast in exactly two ways, and is wire-compatible with it (the same datagrams, the
same group and port: plain udp_multicast programs on the group see its frames and it sees theirs):

- it sends from a socket of its own (an ephemeral UDP port, unique in the namespace), and a kernel filter on
  its receiving socket drops the datagrams from that port (can_dbc.udp_filter): no echo, before it wakes the
  process; `receive_own_messages=True` keeps the echo, as on SocketCAN;
- a datagram that is not a python-can frame (random bytes, msgpack of another shape, a cut frame) is counted in
  `malformed` and skipped, where udp_multicast raises CanOperationError out of recv() and kills its reader.

Refused outside a private network namespace made by the project (tools.hil.netns: `bsm-hil run --bus
udp-netns`, or `python -m tools.hil.netns CMD` for one's own client): multicast never leaves from the host's
own namespace.
"""

from __future__ import annotations

import socket
import struct
import time
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import unpack_message

from can_dbc import udp_filter

DEFAULT_GROUP = UdpMulticastBus.DEFAULT_GROUP_IPv4


class NoEchoUdpBus(UdpMulticastBus):
    """udp_multicast without the echo of this bus' own frames, and with malformed datagrams counted, not raised."""

    def __init__(self, channel: str = DEFAULT_GROUP, port: int = 43113, hop_limit: int = 1,
                 receive_own_messages: bool = False, fd: bool = True, **kwargs: Any) -> None:
        from can_dbc.transport import in_private_netns

        if not in_private_netns():
            raise can.CanInitializationError(
                "udp_netns: refusing multicast outside a private network namespace made by the project "
                "(run the client through `python -m tools.hil.netns CMD`, beside `bsm-hil run --bus udp-netns`)")
        super().__init__(channel, port, hop_limit, False, fd, **kwargs)
        self.malformed = 0            # datagrams that were not a python-can frame (skipped)
        self.drop_ids: tuple[int, ...] = ()
        mc = self._multicast
        family = socket.AF_INET if mc.ip_version == 4 else socket.AF_INET6
        tx = socket.socket(family, socket.SOCK_DGRAM)
        try:
            ttl = struct.pack("@I", hop_limit)
            if mc.ip_version == 4:
                tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
            else:
                tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, ttl)
            tx.bind(("", 0))
        except OSError as e:
            tx.close()
            mc.shutdown()
            raise can.CanInitializationError(f"udp_netns: cannot open the sending socket ({e})") from e
        self._tx = tx
        self._tx_timeout: float | None = -1.0
        self._dest = mc._send_destination
        # the port our datagrams come from: the kernel drops them at our receiving socket (None: echo kept)
        self.echo_port: int | None = None if receive_own_messages else tx.getsockname()[1]
        self.echo_filtered = self.echo_port is None or udp_filter.attach(mc._socket,
                                                                        udp_filter.program((), self.echo_port))
        self.channel_info = f"udp_netns {channel} (udp_multicast without echo)"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        from can.interfaces.udp_multicast.utils import pack_message

        if timeout != self._tx_timeout:
            self._tx_timeout = timeout
            self._tx.settimeout(timeout)
        try:
            self._tx.sendto(pack_message(msg), self._dest)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as e:
            raise can.CanOperationError(f"udp_netns: failed to send ({e})") from e

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                result = self._multicast.recv(timeout)
            except can.CanOperationError:
                self.malformed += 1  # (a datagram without its receive time: python-can refuses it)
                result = None
            if result:
                data, sender, timestamp = result
                if self.echo_port is not None and not self.echo_filtered and sender[1] == self.echo_port:
                    pass  # our own frame (the kernel filter could not be attached here)
                else:
                    try:
                        msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
                    except Exception:  # noqa: BLE001 - whatever msgpack or can.Message raise on a foreign datagram
                        self.malformed += 1
                    else:
                        if self._can_protocol is can.CanProtocol.CAN_FD or not msg.is_fd:
                            return msg, False
            elif timeout is not None and time.monotonic() >= end:
                return None, False
            if end is not None:
                timeout = max(0.0, end - time.monotonic())

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._tx.close()
        except OSError:
            pass

    @staticmethod
    def _detect_available_configs() -> list:
        return []  # (only inside a private namespace: never offered by python-can's auto-detection)
