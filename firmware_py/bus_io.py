"""Firmware-side drive IO: the one interface (`DriveIO`) between the Firmware state machine and a bus protocol,
and its implementation for the project's own bus (`BusIO`, profile `bsm-hil`). `firmware_py.profiles.OdriveBusIO`
implements the same interface for ODrive CAN Simple (ros2_control's hardware-interface split: read() classifies
frames into a fresh sample, write() turns torques into frames; the state machine never sees a frame)."""

from __future__ import annotations

from typing import Any, Final, Protocol

import can

from can_dbc import codec
from can_dbc.counter_window import OUT_OF_WINDOW, REPEAT, RESYNC, CounterWindow
from can_dbc.frame_fast import crc_seed, encoder_values, torque_frame
from can_dbc.udp_wire import fast_sender
from firmware_py.operator_frames import handle_operator_frame


class DriveIO(Protocol):
    """What the Firmware needs from a drive profile (BusIO, OdriveBusIO)."""

    bus: can.BusABC
    fresh: bool            # a new complete sample since the Firmware last took it
    sample_index: int      # its unwrapped index
    last_counter: int      # its u8 label (the torque echo); -1 before the first sample
    rx_time: float         # kernel receive time of its oldest part (epoch s)
    has_counter: bool      # samples carry a counter (a world-clock pause is then told from a loss)
    period_s: float | None
    ready: bool
    resynced: bool
    enable_request: int
    enable_wanted: bool
    estop: bool

    OWN_IDS: tuple[int, ...]  # ids this controller sends: dropped before they wake it (udp_multicast BPF)
    RX_IDS: tuple[int, ...]   # the only ids it needs (SocketCAN kernel filters)

    def handle(self, msg: can.Message) -> None: ...
    def drain(self) -> None: ...
    def q(self) -> tuple[float, float]: ...
    def service(self, state: int) -> str | None: ...
    def send_torque(self, tau1: float, tau2: float, echo: int, enabled: bool) -> None: ...
    def send_status(self, state: int, fault_bits: int, overruns: int, missed: int) -> None: ...


class Counters:
    """Every frame is counted once: accepted, or rejected for one reason.

    Each counter is a declared int attribute (not a loop of setattr over __slots__): compiled (mypyc), an
    increment from the tick is a C field update."""

    NAMES = ("encoder_ok", "encoder_bad_crc", "encoder_bad_length", "encoder_repeat", "encoder_out_of_window",
             "encoder_lost", "encoder_superseded", "encoder_stale", "encoder_implausible", "encoder_resync",
             "unknown_id", "own_or_ignored", "enable", "estop", "misses", "torque_sent", "status_sent",
             "send_errors", "heartbeat", "drive_status")

    def __init__(self) -> None:
        self.encoder_ok = 0
        self.encoder_bad_crc = 0
        self.encoder_bad_length = 0
        self.encoder_repeat = 0
        self.encoder_out_of_window = 0
        self.encoder_lost = 0
        self.encoder_superseded = 0
        self.encoder_stale = 0
        self.encoder_implausible = 0
        self.encoder_resync = 0
        self.unknown_id = 0
        self.own_or_ignored = 0
        self.enable = 0
        self.estop = 0
        self.misses = 0
        self.torque_sent = 0
        self.status_sent = 0
        self.send_errors = 0
        self.heartbeat = 0
        self.drive_status = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.NAMES}


_FRAME_OK: Final = int(codec.FrameError.OK)
_BAD_LENGTH: Final = int(codec.FrameError.BAD_LENGTH)
_SEED_ENCODER: Final = crc_seed(int(codec.ENCODER_ID))
_SEED_TORQUE: Final = crc_seed(int(codec.TORQUE_ID))
# the ids as plain ints (Final): compiled, a classification is a C integer compare, not an IntEnum rich compare
_ENCODER_ID: Final = int(codec.ENCODER_ID)
_EMU_STATUS_ID: Final = int(codec.EMU_STATUS_ID)
_TORQUE_ID: Final = int(codec.TORQUE_ID)
_CTRL_STATUS_ID: Final = int(codec.CTRL_STATUS_ID)
RESYNC_RUN = 3  # consecutive in-sequence frames, all out of the old window, that restart the counter


class BusIO:
    """The hardware interface: drains the bus, validates frames, sends torque and status.

    Counter window: a frame 1..8 ahead of the last accepted one is taken (a gap counted as lost); a repeat or
    a jump > 8 is rejected (a replay). After an outage longer than 8 frames every new frame is out of that
    window, so RESYNC_RUN (3) consecutive in-sequence frames restart the count (`encoder_resync`; the gap is
    unknown). A resync while ENABLED faults (ENCODER_COUNTER): the samples in between are lost."""

    RX_IGNORED: frozenset[int] = frozenset({codec.TORQUE_ID, codec.CTRL_STATUS_ID})

    ready = True  # no drive to bring up on the project's own bus
    OWN_IDS = (codec.TORQUE_ID, codec.CTRL_STATUS_ID)  # what this controller sends (dropped in the kernel on udp)
    RX_IDS = (codec.ENCODER_ID, codec.EMU_STATUS_ID, codec.ENABLE_ID, codec.ESTOP_ID)  # all it needs (SocketCAN)
    has_counter = True
    period_s: float | None = None  # samples are indexed by their counter (profiles without one index by receive time)

    def __init__(self, bus: Any, counters: Counters, rad_per_count: float = 1.0) -> None:
        # (Any: a can.BusABC, or the dry run's ListenOnlyBus; compiled, an annotation is also a runtime check)
        self.bus: Any = bus
        # the process binds a faster reader of the same bus (can_dbc.transport.fast_receiver)
        self.recv: Any = bus.recv
        self.send_frame: Any = fast_sender(bus)  # the project's udp bus: its datagram without can.Message
        self.c = counters
        self.rad_per_count = rad_per_count
        self.last_counter = -1            # last accepted encoder SampleCounter (u8)
        self.sample_index = -1            # unwrapped sample index of the last accepted frame
        self.fresh = False                # a new accepted sample since the last take()
        self.counts = (0, 0)
        self.rx_time = 0.0                # kernel receive time of that frame (epoch seconds)
        self.enable_request = -1
        self.enable_wanted = False        # an Enable request is pending or in force
        self.estop = False
        self.resynced = False             # the counter restarted since the last tick (see the class docstring)
        self.drive_tripped = False        # EmuStatus showed the drive's watchdog trip since the last tick
        self._drive_watchdog = -1
        self.window = CounterWindow(RESYNC_RUN)
        self.burst_s = 0.0     # world clock: a sample arriving sooner than this after the last one came in a burst
        self.bursting = 0      # consecutive samples that arrived in a burst (delayed in transport, not paused)
        self._torque_counter = 0
        self._status_counter = 0

    def handle(self, msg: Any) -> None:
        """Classify one received frame (a can.Message or a can_dbc.transport.Frame); never raises."""
        fid: int = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.c.unknown_id += 1
            return
        if fid == _ENCODER_ID:
            self._encoder(msg)
        elif fid == _EMU_STATUS_ID:
            self._drive_status(msg)
        elif handle_operator_frame(self, msg):
            pass
        elif fid in self.RX_IGNORED:
            self.c.own_or_ignored += 1
        else:
            self.c.unknown_id += 1

    def _encoder(self, msg: Any) -> None:
        status, value = encoder_values(msg.data, _SEED_ENCODER)  # (codec.decode_encoder_checked's, compiled)
        if status != _FRAME_OK or value is None:
            if status == _BAD_LENGTH:
                self.c.encoder_bad_length += 1
            else:
                self.c.encoder_bad_crc += 1
            return
        c1, c2, counter = value
        first = self.window.last < 0
        verdict, step = self.window.check(counter)
        if verdict == REPEAT:
            self.c.encoder_repeat += 1
            return
        if verdict == OUT_OF_WINDOW:  # far out of sequence: a replayed old frame (or the start of a resync run)
            self.c.encoder_out_of_window += 1
            return
        if verdict == RESYNC:  # a new stream after a long outage: the gap is unknown, indexed one wrap on
            self.c.encoder_resync += 1
            self.resynced = True
        elif not first:
            self.c.encoder_lost += step - 1
        if self.fresh:
            self.c.encoder_superseded += 1  # two in one tick: only the newest is used
        self.c.encoder_ok += 1
        self.last_counter = counter
        self.sample_index += step
        self.counts = (c1, c2)
        if self.burst_s:
            # a paused world resumes one period on; samples on each other's heels were held up on the way
            self.bursting = self.bursting + 1 if 0.0 < msg.timestamp - self.rx_time < self.burst_s else 0
        self.rx_time = msg.timestamp
        self.fresh = True

    def _drive_status(self, msg: Any) -> None:
        """The drive's status: a watchdog that has just tripped means our torque is not arriving (lost on the
        way, or we were too slow) while we may believe we are controlling: an edge, reported by service()."""
        v = codec.decode_emu_status(msg.data)
        if v is None:
            self.c.own_or_ignored += 1  # a damaged status frame: nothing to act on (counted with the ignored)
            return
        self.c.drive_status += 1
        if v[0] == codec.WATCHDOG_TRIPPED and self._drive_watchdog != codec.WATCHDOG_TRIPPED:
            self.drive_tripped = True
        self._drive_watchdog = v[0]

    def q(self) -> tuple[float, float]:
        """Joint angles [rad] of the last accepted sample."""
        r = self.rad_per_count
        return self.counts[0] * r, self.counts[1] * r

    def service(self, state: int) -> str | None:
        """Drive supervision per tick: the drive's watchdog tripping while ENABLED faults (DRIVE)."""
        tripped, self.drive_tripped = self.drive_tripped, False
        if tripped and state == codec.STATE_ENABLED:
            return "the drive's watchdog tripped (EmuStatus): our torque commands are not arriving"
        return None

    def drain(self) -> None:
        """read(): everything queued now, without blocking."""
        recv = self.recv
        while (msg := recv(0.0)) is not None:
            self.handle(msg)

    def send_torque(self, tau1: float, tau2: float, echo: int, enabled: bool) -> None:
        # (codec.encode_torque's, compiled: the frame without the interpreted codec's coercions)
        data = torque_frame(tau1, tau2, self._torque_counter, echo & 0xFF, 1 if enabled else 0, _SEED_TORQUE)
        self._torque_counter = (self._torque_counter + 1) & 0xFF
        self._send(_TORQUE_ID, data)
        self.c.torque_sent += 1

    def send_status(self, state: int, fault_bits: int, overruns: int, missed: int) -> None:
        data = codec.encode_ctrl_status(state, fault_bits, min(overruns, 0xFFFF), min(missed, 0xFF),
                                        self._status_counter)
        self._status_counter = (self._status_counter + 1) & 0xFF
        self._send(_CTRL_STATUS_ID, data)
        self.c.status_sent += 1

    def _send(self, fid: int, data: bytes) -> None:
        try:
            self.send_frame(fid, data)
        except can.CanError:
            self.c.send_errors += 1


def publish_axis_pair(io, index: int | None = None) -> None:  # noqa: ANN001 - a per-axis drive IO (OdriveBusIO, Cia402BusIO)
    """Every axis' position of one sample is in (both of a two-link arm, N of an N-joint one): publish them as
    one fresh sample, as old as its oldest part.

    Drive protocols with one frame per axis and no sample counter (ODrive CAN Simple) show a pair that never
    came only in the receive times, and the plausibility monitor must know how many periods passed. A SYNC
    master (CiA 402) knows better: the pair answers its SYNC number `index`."""
    if io.fresh:
        io.c.encoder_superseded += 1
    new = io._new
    for j in range(len(new)):
        new[j] = False
    io.positions = tuple(io._pos)
    rx = min(io._t)
    if index is not None:
        if io.sample_index >= 0:
            io.c.encoder_lost += max(0, index - io.sample_index - 1)
        io.sample_index = index
    else:
        step = 1
        # (getattr: the CiA 402 IO comes here in lockstep and before its first SYNC, without ODrive's world fields)
        if io.period_s and io.sample_index >= 0 and not getattr(io, "count_pairs", False):
            step = max(1, round((rx - io.rx_time) / io.period_s))
            io.c.encoder_lost += step - 1
        io.sample_index += step
        if getattr(io, "burst_s", 0.0):
            io.bursting = io.bursting + 1 if 0.0 < rx - io.rx_time < io.burst_s else 0
    io.rx_time = rx
    io.last_counter = io.sample_index & 0xFF
    io.fresh = True


def node_list(nodes: tuple[int, ...]) -> str:
    """'2 and 3' (the two-link events' wording, unchanged), or '2, 3, 4, 5' for N nodes."""
    return f"{nodes[0]} and {nodes[1]}" if len(nodes) == 2 else ", ".join(map(str, nodes))
