"""The records on the pipe from the recorder's receive process to its writer process."""

from __future__ import annotations

import struct
import time
from typing import Any

# pipe records: kind, payload length, receive time (CLOCK_REALTIME ns); frames add mono_ns, id, flags, dlc
PIPE_REC = struct.Struct("<BIq")
PIPE_FRAME = struct.Struct("<qIBB")
K_FRAME, K_DGRAM, K_NOTE, K_META, K_END = 0, 1, 2, 3, 4
STATS_LINE = "STATS "  # the writer's statistics on stdout, when its --stats-out file cannot be written
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32


def pipe_record(kind: int, t_ns: int, payload: bytes) -> bytes:
    return PIPE_REC.pack(kind, len(payload), t_ns) + payload


def pipe_frame(msg: Any) -> bytes:
    """A python-can Message: its float timestamp converted to ns once (round; ~0.24 us steps at today's epoch).
    The recorder reads udp_multicast and SocketCAN itself, with the kernel's ns (tools.recording.rx_ns)."""
    ts = msg.timestamp
    flags = ((F_EXT if msg.is_extended_id else 0) | (F_RTR if msg.is_remote_frame else 0)
             | (F_ERR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
             | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data)
    dlc = _len_to_dlc(len(data)) if msg.is_fd else msg.dlc
    return pipe_frame_fields(round(ts * 1e9) if ts else time.time_ns(), msg.arbitration_id, flags, dlc, data)


def pipe_frame_fields(t_ns: int, fid: int, flags: int, dlc: int, data: bytes) -> bytes:
    """One frame record: receive time (CLOCK_REALTIME ns), then mono_ns, id, flags, dlc, data (PIPE_REC then
    PIPE_FRAME, packed as one struct: the receive process's per-frame work)."""
    return _FRAME_RECORD.pack(K_FRAME, _FRAME_SIZE + len(data), t_ns, _mono(), fid, flags, dlc) + data


_FRAME_RECORD = struct.Struct("<" + PIPE_REC.format.lstrip("<") + PIPE_FRAME.format.lstrip("<"))
_FRAME_SIZE = PIPE_FRAME.size
_mono = time.monotonic_ns


def _len_to_dlc(n: int) -> int:
    from tools.recording.format import len_to_dlc

    return len_to_dlc(n)


def parse_nodes(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())

