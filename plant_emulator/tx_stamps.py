"""When the emulator's newest frame went onto the bus: the kernel's software transmit timestamp of its socket.

Why: on the world clock a sample's frame is meant to be on the bus `delay_up` after its sampling instant; what the
emulator's own send path adds to that (the wake-up, the code, the system call up to the device) is slipped out of
the world (plant_emulator.world_clock, `WorldClock.slip`). Measured at the call, the system call's own share stays
in: on this VM a multicast sendto takes 5-6 us of CPU and reaches the device 13-20 us after the call under load,
the same instant every receiver's SO_TIMESTAMPNS shows within ~1 us (measured 0.6 us p50, 1.7 us p99). The kernel
says when the frame left: SO_TIMESTAMPING with SOF_TIMESTAMPING_TX_SOFTWARE queues that instant on the socket's
error queue (the loopback driver stamps in its transmit, where the receivers' stamps are taken too), read after the
send, off the loop's critical path (the controller, woken by the frame, runs first). A bus without such a socket
(SocketCAN, python-can's own buses) returns None and the caller falls back to the call's time.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Callable

SO_TIMESTAMPING = getattr(socket, "SO_TIMESTAMPING", 37)  # Linux (asm-generic): timespec stamps
SCM_TIMESTAMPING = SO_TIMESTAMPING
# SOF_TIMESTAMPING_TX_SOFTWARE | SOF_TIMESTAMPING_SOFTWARE | SOF_TIMESTAMPING_OPT_TSONLY (no copy of the datagram)
TX_FLAGS = (1 << 1) | (1 << 4) | (1 << 11)
_TS = struct.Struct("@ll")  # the first of scm_timestamping's three timespecs: the software stamp


def tx_stamper(send: object, epoch_minus_mono: float) -> Callable[[float], float | None] | None:
    """For a sender with a `socket` (can_dbc.transport.fast_sender on the udp bus): a function `sent_since(t)`
    returning the CLOCK_MONOTONIC time [s] of the first frame it transmitted at or after monotonic `t` (None if
    none), dropping the older stamps queued before it (status frames sent since the last call). One system call in
    most periods: the queue is read in order until that frame's stamp, never polled. None when the socket or the
    kernel gives no transmit stamps."""
    sock = getattr(send, "socket", None)
    errqueue = getattr(socket, "MSG_ERRQUEUE", None)
    if not isinstance(sock, socket.socket) or errqueue is None:
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPING, TX_FLAGS)
    except OSError:
        return None
    recvmsg = sock.recvmsg

    def sent_since(since: float) -> float | None:
        for _ in range(64):  # (a bound: one stamp a frame sent since the last call, a few a period)
            try:
                _, anc, _, _ = recvmsg(0, 128, errqueue)
            except OSError:  # nothing (more) queued: BlockingIOError, an error queue never blocks
                return None
            for level, kind, v in anc:
                if level == socket.SOL_SOCKET and kind == SCM_TIMESTAMPING and len(v) >= _TS.size:
                    sec, nsec = _TS.unpack_from(v)
                    t = sec + nsec * 1e-9 - epoch_minus_mono
                    if t >= since - 1e-6:  # (the float conversion's rounding, not a margin: an older frame left
                        return t           # an iteration of the loop before the call at least)
        return None

    return sent_since
