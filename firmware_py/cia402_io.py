"""The controller as a CANopen CiA 402 master (profile `cia402`): CST servo drives, one per joint (two of a
two-link arm; N of an N-joint one, firmware_py.arm_drive_node, with send_torques).

The same DriveIO surface as firmware_py.bus_io.BusIO and firmware_py.profiles.OdriveBusIO. Here the controller
is the bus's clock: it produces SYNC at the control rate; each drive answers with TPDO1 (statusword 0x6041,
position actual 0x6064 in increments); both TPDO1s are a fresh sample; the law runs; RPDO1 (controlword 0x6040,
target torque 0x6071 in per mille of the rated torque 0x6076) goes out before the next SYNC.

- realtime (wall clock, no sample counter on the bus): `cycle()` is the read(): SYNC at the tick, then the two
  TPDO1s are waited for (at most TPDO_WAIT periods); there is no phase lock (the sample is as old as our own
  SYNC). The pair answering SYNC m is sample m (the drive latched its position at that SYNC).
- lockstep: SYNC goes out right after the RPDO1 pair (the emulator advances the plant on the pair, then answers
  the SYNC with the new sample), so a tick is one SYNC.

- realtime on the world clock (emulation): the answers are waited for (awake, up to the dead bound): a late
  answer is the world's pause, not a miss (`_await_world`).

Start-up, supervision and shut-down over SDO/NMT (the rare, blocking part) are firmware_py.cia402_drives, this
class's base; a missing TPDO pair is a miss, the firmware's own ENCODER_TIMEOUT.
A dry run (--dry-run: nothing is sent) starts nothing and produces no SYNC: it follows the real master's SYNC
(sample m answers its SYNC m), decodes the TPDO1s it triggers and logs the torque it would send.

(The codec is can_dbc.cia402.)
"""

from __future__ import annotations

import math
import struct
import time
from typing import Any

from can_dbc import cia402 as co
from can_dbc import codec
from can_dbc.transport import fast_sender
from firmware_py.bus_io import Counters, publish_axis_pair
from firmware_py.cia402_drives import (  # noqa: F401 - re-exported: the names a user of the master imports
    HEARTBEAT_LOST,
    HEARTBEAT_MS,
    PDO_INVALID,
    Cia402Error,
    Cia402Management,
    _interpolation_period,
)
from firmware_py.operator_frames import handle_operator_frame

_WAITING = codec.STATE_WAITING_ENCODER
_TPDO, _EMCY, _SDO, _HB, _OTHER_MASTER = range(5)

# realtime: how long after its SYNC the TPDO1 pair is waited for, in periods. The rest of the period is the law's
# (tens of us, p99 ~0.2 ms on a loaded host) and RPDO1's, before the next SYNC. Measured on udp-netns: the pair
# arrives 0.3 ms (p50) to 0.5 ms (p99) after SYNC (delay_up 0.15 ms + jitter + two transports + the emulator's
# wake-up), up to 0.7 ms now and then on a shared host: half a period missed some
TPDO_WAIT = 0.75
# a SYNC this many periods after its deadline latches off the grid: its sample is not used (cycle). The law
# assumes samples on the period grid (within plausibility.sample_jitter_s, 0.1 ms); a SYNC normally leaves
# within 50 us (p99.9) of its deadline; a quarter period off (at 1 rad/s 0.25 mrad, ~5 LSB) is a host stall
SYNC_LATE = 0.25
_MASTER_HB_ID, _MASTER_HB = co.HEARTBEAT_BASE + co.MASTER_ID, bytes((co.NMT_OPERATIONAL,))  # sent every status
OWN_STALL_S = 0.0005  # world clock: a wake-up later than this past its timeout is this process' own stall

def _no_event(text: str) -> None:
    """The event log of a master made without one."""


def _mono(epoch_s: float, now: float) -> float:
    """A frame's kernel receive time (epoch s) on CLOCK_MONOTONIC (now if unknown or in the future)."""
    if not epoch_s:
        return now
    return min(now, now - (time.time() - epoch_s))


class Cia402BusIO(Cia402Management):
    resynced = False
    has_counter = False
    count_pairs = False  # the SYNC number indexes each pair (publish_axis_pair's index)
    sync_master = True   # the controller produces SYNC: the loop is the bus's clock (firmware_py.loops)
    world = False        # world clock (emulation): set by firmware_py.loops.WallClockTicks(world=True)

    def __init__(self, bus: Any, counters: Counters, cfg: Any, event: Any = None,
                 dry_run: bool = False, period_s: float | None = None,
                 torque_limit: Any = (32.767, 32.767)) -> None:
        self.bus = bus
        self.recv = bus.recv
        # the project's udp bus: its datagram without can.Message, from a non-blocking duplicate of its socket (no
        # poll() before each of the three or four sends a period); any other bus: its send
        self.send_frame = fast_sender(bus, timeout=0.0005)
        self.c = counters
        self.cfg = cfg
        self.period_s: float | None = period_s
        self.cycle_s = float(period_s or 0.001)
        self.nodes = tuple(int(n) for n in cfg.node_ids)
        self.event = event or _no_event
        self.dry_run = dry_run
        self.lockstep = False  # set by firmware_py.loops.LockstepTicks
        na = self.n_axes = len(self.nodes)
        self.rad_per_incr = tuple(2.0 * math.pi * cfg.direction[j] / (cfg.gear_ratio[j] * cfg.encoder_increments)
                                  for j in range(na))
        self.motor_per_joint = tuple(cfg.direction[j] / cfg.gear_ratio[j] for j in range(na))
        self.nm_per_permille = cfg.rated_torque_nm / 1000.0
        self.rated_mnm = round(cfg.rated_torque_nm * 1000.0)
        self.max_permille = tuple(min(0x7FFF, math.ceil(torque_limit[j] / cfg.gear_ratio[j] / self.nm_per_permille)
                                      + 1) for j in range(na))
        self.od = co.load_eds(self.nodes[0])
        self._dispatch: dict[int, tuple[int, int]] = {}
        for j, n in enumerate(self.nodes):
            self._dispatch[co.TPDO1_BASE + n] = (_TPDO, j)
            self._dispatch[co.EMCY_BASE + n] = (_EMCY, j)
            self._dispatch[co.SDO_TX_BASE + n] = (_SDO, j)
            self._dispatch[co.HEARTBEAT_BASE + n] = (_HB, j)
            self._dispatch[co.RPDO1_BASE + n] = (_OTHER_MASTER, j)
            self._dispatch[co.SDO_RX_BASE + n] = (_OTHER_MASTER, j)
        for fid in (co.NMT_ID, co.SYNC_ID, co.HEARTBEAT_BASE + co.MASTER_ID):
            self._dispatch[fid] = (_OTHER_MASTER, -1)
        self._rpdo_id = tuple(co.RPDO1_BASE + n for n in self.nodes)
        # udp_multicast loops our own frames back: the per-cycle ones (SYNC, RPDO1, our heartbeat) are dropped in
        # the kernel (a second master's too, there: only SocketCAN shows those); NMT and SDO requests are rare
        # from us, so they come through and a second master's are counted (our echoes are told by _sent)
        self.OWN_IDS: tuple[int, ...] = () if dry_run else (co.SYNC_ID, co.HEARTBEAT_BASE + co.MASTER_ID,
                                                             *self._rpdo_id)
        # SocketCAN: other masters' ids too
        self.RX_IDS: tuple[int, ...] = (*self._dispatch, codec.ENABLE_ID, codec.ESTOP_ID)
        self._pos = [0] * na
        self._t = [0.0] * na
        self._new = [False] * na
        self.positions = (0,) * na
        self.statusword = [0] * na
        self.drive_state = [co.NOT_READY] * na
        self._tpdo_since_start = [False] * na
        self.hb_state = [-1] * na
        self.hb_mono = [0.0] * na
        # world clock: the controller's own stalls (it was descheduled; monotonic seconds in all, and the list
        # (epoch, s) for controller.json); a watch counts only the silence observed awake, so the stalled total at
        # each heartbeat is kept to subtract
        self.own_stalled_s = 0.0
        self.answer_wait_s = 0.05  # world clock: awake wait for the drives' answers to a SYNC (the dead bound)
        self.world_wait_ns = 0     # world clock: how long the last cycle ran past TPDO_WAIT (the tick source's shift)
        self.silent_cycles = 0     # world clock: SYNCs left unanswered for answer_wait_s awake
        self.reanchor = False      # a blocking step (start-up, shut-down over SDO/NMT) ran: the clock restarts
        self.stalls: list[tuple[float, float]] = []
        self.hb_stalled = [0.0] * na
        self._tpdo_n = [0] * na   # TPDO1s per drive since start-up, and our SYNC count then (world clock indexing)
        self._sync0 = 0
        self._pair_n = 0         # the newest SYNC (since start-up) both drives have answered
        self._ring: list[list[tuple[int, float] | None]] = [[None] * 4 for _ in range(na)]  # (position, time) by count
        self.emcy: list[tuple[int, int, int]] = []   # (node, error code, error register) not yet acted on
        self.other_master = 0                       # NMT/SYNC/RPDO/SDO frames of another master: ignored
        self.cw = [co.CW_SHUTDOWN] * na
        self.last_torque = (0,) * na                 # per mille of the last RPDO1 set
        self.syncs = 0                              # SYNCs sent in realtime (SYNC m latches sample m)
        self.sync_late = 0                          # of them sent late (SYNC_LATE): their samples not used
        self.tpdo_bad_length = 0                    # TPDO1s not the length of their mapping: rejected
        # the DriveIO surface
        self.last_counter = -1
        self.sample_index = -1
        self.fresh = False
        self.rx_time = 0.0
        self.enable_request = -1
        self.enable_wanted = dry_run
        self.estop = False
        self.ready = dry_run
        self.started = False
        self._start_mono = 0.0
        self._prev_state = _WAITING
        self._reset_allowed = False
        self._sdo_wait: tuple[int, int, int] | None = None
        self._sdo_reply: bytes | None = None
        self._sent: dict[int, bytes] = {}           # the last frame sent per id (a looped-back echo is ours)
        self._sent_nmt: set[bytes] = set()          # every NMT command sent (a few)

    # --- read() ------------------------------------------------------------------------------
    def handle(self, msg: Any) -> None:
        """Classify one received frame; never raises."""
        fid = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.c.unknown_id += 1
            return
        hit = self._dispatch.get(fid)
        if hit is None:
            if not handle_operator_frame(self, msg):
                self.c.unknown_id += 1
            return
        kind, j = hit
        data = bytes(msg.data)
        if kind == _TPDO:
            self._tpdo(j, data, msg.timestamp)
        elif kind == _HB:
            if len(data) != 1:
                self.c.unknown_id += 1
                return
            self.c.heartbeat += 1
            self.hb_state[j] = data[0]
            self.hb_mono[j] = time.monotonic()
            self.hb_stalled[j] = self.own_stalled_s
        elif kind == _EMCY:
            v = co.decode_emcy(data)
            if v is None:
                self.c.unknown_id += 1
                return
            self.c.drive_status += 1
            if v[0] != co.EMCY_NO_ERROR:
                self.emcy.append((self.nodes[j], v[0], v[1]))
        elif kind == _SDO:
            w = self._sdo_wait
            if w is not None and w[0] == j and len(data) == 8 and struct.unpack_from("<HB", data, 1) == w[1:]:
                self._sdo_reply = data
            else:
                self.c.own_or_ignored += 1  # an answer to no request of ours (another master's)
        elif self.dry_run:
            # a dry run listens to the real master (its NMT, RPDOs, SDO are its own business): its SYNC m latches
            # sample m
            self.syncs += fid == co.SYNC_ID
            self.c.own_or_ignored += fid != co.SYNC_ID
        elif self._sent.get(fid) == data or (fid == co.NMT_ID and data in self._sent_nmt):
            self.c.own_or_ignored += 1  # our own frame, echoed by a transport that loops back
        else:
            # not ours: a second master. Its NMT, SYNC and
            # controlwords are not ours to follow; counted, and told once
            self.c.own_or_ignored += 1
            self.other_master += 1
            if self.other_master == 1:
                self.event(f"cia402: another master on the bus (frame 0x{fid:03X}): ignored")

    def _tpdo(self, j: int, data: bytes, t: float) -> None:
        self._tpdo_n[j] += 1  # every TPDO1 answers one SYNC, in order (a rejected one too)
        v = co.decode_tpdo1(data)
        by_count = self.world and not self.lockstep and self.syncs > 0
        if by_count:
            self._ring[j][self._tpdo_n[j] & 3] = None if v is None else (v[1], t)
        if v is None:
            self.c.encoder_bad_length += 1
            self.tpdo_bad_length += 1
            if self.tpdo_bad_length == 1:  # told once (then counted): one line naming the object
                self.event(f"cia402: node {self.nodes[j]} TPDO1 0x{co.TPDO1_BASE + self.nodes[j]:03X} (statusword "
                           f"0x6041 + position actual 0x6064) has {len(data)} bytes, its mapping 6: rejected")
            return
        if by_count:
            self.c.encoder_ok += 1
            self._status(j, v[0])
            self._tpdo_since_start[j] = True
            self._world_pair()
            return
        if self._new[j]:
            self.c.encoder_superseded += 1
        self.c.encoder_ok += 1
        self._status(j, v[0])
        self._tpdo_since_start[j] = True
        self._pos[j] = v[1]
        self._t[j] = t
        self._new[j] = True
        if all(self._new):
            # realtime: the pair answers our newest SYNC (sample m is SYNC m, as the drive latched it)
            publish_axis_pair(self, None if self.lockstep or self.syncs == 0 else self.syncs - 1)

    def _status(self, j: int, sw: int) -> None:
        """Drive j's statusword, and the state it shows (CiA 402 table 30) when it changed: the same word every
        period once enabled, and the state of the initial 0 is NOT READY, as set."""
        if sw != self.statusword[j]:
            self.statusword[j] = sw
            self.drive_state[j] = co.state_of(sw)

    def _world_pair(self) -> None:
        """World clock: the n-th TPDO1 of each drive since start-up answers our n-th SYNC since then (the emulated
        world answers every SYNC once, in order; after a stall an answer may come after our next SYNC, and one
        drive's before the other's): the pair of SYNC n is published once both have answered it."""
        n = min(self._tpdo_n)
        if n <= self._pair_n:
            return
        self._pair_n = n
        for r in self._ring:
            if r[n & 3] is None:
                return  # a drive's answer to that SYNC was rejected (bad length): no sample
        for j in range(self.n_axes):
            got = self._ring[j][n & 3]
            assert got is not None
            self._pos[j], self._t[j] = got
            self._new[j] = True
        publish_axis_pair(self, self._sync0 + n - 1)

    def drain(self) -> None:
        recv = self.recv
        while (msg := recv(0.0)) is not None:
            self.handle(msg)

    def cycle(self, deadline_ns: int | None = None) -> None:
        """The realtime read(): SYNC, then both TPDO1s; the loop's clock is ours.

        Wall clock: the pair is waited for at most TPDO_WAIT periods. The drives latch their positions when SYNC
        arrives, so a SYNC sent more than SYNC_LATE periods after the tick's deadline (a late wake-up) latches a
        sample off the period grid the law assumes: its answer is not used (a miss: the observer coasts one
        period), though the SYNC goes out (the drives' SYNC watch and the sample count stay in step).
        World clock (emulation): _await_world."""
        self.drain()
        if not self.started or self.lockstep:
            return
        if self.fresh or any(self._new):
            self.c.encoder_stale += 1  # the last SYNC's answer came after its tick: not this cycle's sample
            self.fresh = False
            self._new[:] = [False] * self.n_axes
        self._send(co.SYNC_ID, b"")
        self.syncs += 1
        if self.world:
            self._await_world()
            return
        now, wait = time.monotonic(), TPDO_WAIT * self.cycle_s
        off_grid = deadline_ns is not None and now * 1e9 - deadline_ns > SYNC_LATE * self.cycle_s * 1e9
        deadline, limit = now + wait, time.time() + wait  # monotonic, and epoch for the frames' receive times
        recv = self.recv
        while not self.fresh:
            left = deadline - time.monotonic()
            msg = recv(left if left > 0.0 else 0.0)  # past the deadline only what is queued
            if msg is None:
                break
            self.handle(msg)
        if self.fresh and (off_grid or max(self._t) > limit):
            self.fresh = False
            self.c.encoder_stale += 1
        self.sync_late += off_grid

    def _await_world(self) -> None:
        """World clock (emulation): the world advances one period per SYNC, so a late SYNC is on the world's grid
        and its answer is used, and an answer that is late is the world's pause (the emulator was descheduled: its
        world waits, and so does ours: no SYNC goes out meanwhile), never a miss. So both drives' answers to this
        SYNC are waited for (rejected ones count as answers), counting only the time this process was awake, up
        to answer_wait_s (the emulator-dead bound, 50 ms: then no sample, a miss, and two such in a row fault).
        A wake-up more than OWN_STALL_S past the earlier of its timeout and the frame that woke it, or a step of
        the wait that took that long, is our own stall (listed, not counted as waiting). The time the cycle took
        past TPDO_WAIT is handed to the tick source (`world_wait_ns`), which moves its grid by it: the next SYNC
        is then one period after this cycle's end in world time, not late (before: answers that came after the
        budget were stale, and after an 8-9 ms stall of the controller "2 encoder periods missed" faulted it)."""
        n = self.syncs - self._sync0
        recv, mono = self.recv, time.monotonic
        t0 = t_prev = mono()
        awake, step = 0.0, 0.25 * self.cycle_s
        while min(self._tpdo_n) < n:
            left = self.answer_wait_s - awake
            if left <= 0.0:
                self.silent_cycles += 1
                if self.silent_cycles == 1:
                    self.event(f"cia402: no answer to SYNC for {self.answer_wait_s * 1e3:g} ms observed awake "
                               "(world clock: the emulator-dead bound)")
                break
            # at most a quarter period per wait, as the emulator does: a stop of this process (with the host, or
            # SIGSTOP) shows as a late wake-up, where a select() woken by the answers sent after it would hide it
            wait = left if left < step else step
            msg = recv(wait)
            t_r = mono()
            woke_for = (t_prev + wait if msg is None
                        else max(t_prev, min(t_prev + wait, _mono(msg.timestamp, t_r))))
            own = t_r - woke_for
            if own > OWN_STALL_S:
                self.own_stall(own, t_r)
            else:
                own = 0.0
            awake += t_r - t_prev - own
            if msg is not None:
                self.handle(msg)
            t_prev = mono()
            if t_prev - t_r > OWN_STALL_S:  # descheduled while handling
                self.own_stall(t_prev - t_r, t_prev)
            else:
                awake += t_prev - t_r
        if self.fresh and self.sample_index != self.syncs - 1:
            self.fresh = False  # the answer to an earlier SYNC (after a silence): not this cycle's sample
            self.c.encoder_stale += 1
        over = mono() - t0 - TPDO_WAIT * self.cycle_s
        self.world_wait_ns = int(over * 1e9) if over > 0.0 else 0

    def own_stall(self, seconds: float, ended_mono: float) -> None:
        """World clock: this process was descheduled for `seconds` up to `ended_mono` (it observed nothing)."""
        self.own_stalled_s += seconds
        if len(self.stalls) < 10_000:
            self.stalls.append((time.time() - (time.monotonic() - ended_mono) - seconds, seconds))

    def q(self) -> tuple[float, ...]:
        p, r = self.positions, self.rad_per_incr
        if self.n_axes == 2:
            return p[0] * r[0], p[1] * r[1]
        return tuple(p[j] * r[j] for j in range(self.n_axes))

    # --- write() -------------------------------------------------------------------------------
    def send_torque(self, tau1: float, tau2: float, echo: int, enabled: bool) -> None:  # noqa: ARG002
        """RPDO1 per axis (controlword, target torque per mille, motor side); lockstep: then SYNC."""
        if not self.started and not self.dry_run:
            return
        k, lsb = self.motor_per_joint, self.nm_per_permille
        r1, r2 = tau1 * k[0] / lsb, tau2 * k[1] / lsb
        p1 = 32767 if r1 >= 32767.0 else -32767 if r1 <= -32767.0 else round(r1)
        p2 = 32767 if r2 >= 32767.0 else -32767 if r2 <= -32767.0 else round(r2)
        self._send_rpdo(p1 if enabled else 0, p2 if enabled else 0)
        self.c.torque_sent += 1
        if self.lockstep and self.started:
            self._send(co.SYNC_ID, b"")

    def send_torques(self, tau: Any, enabled: bool) -> None:  # (Any: the N-joint node passes a list)
        """send_torque for N joints: RPDO1 per node (zero torque when not enabled); lockstep: then SYNC."""
        if not self.started and not self.dry_run:
            return
        k, lsb = self.motor_per_joint, self.nm_per_permille
        p = [0] * self.n_axes
        if enabled:
            for j in range(self.n_axes):
                r = tau[j] * k[j] / lsb
                p[j] = 32767 if r >= 32767.0 else -32767 if r <= -32767.0 else round(r)
        self._send_rpdo(*p)
        self.c.torque_sent += 1
        if self.lockstep and self.started:
            self._send(co.SYNC_ID, b"")

    def send_status(self, state: int, fault_bits: int, overruns: int, missed: int) -> None:  # noqa: ARG002
        """This master's heartbeat (the drives' consumer 0x1016 watches it); no CtrlStatus on a drive bus."""
        self._send(_MASTER_HB_ID, _MASTER_HB)
        self.c.status_sent += 1

    def report(self) -> dict:
        """What the master counted (controller.json `drive_io`)."""
        return {"syncs": self.syncs, "syncs_late": self.sync_late, "world_clock": self.world,
                "own_stalls": len(self.stalls), "own_stalled_s": round(self.own_stalled_s, 6),
                "other_master_frames": self.other_master,
                "tpdo_bad_length": self.tpdo_bad_length,
                "statusword": [f"0x{w:04X}" for w in self.statusword],
                "drive_state": [co.STATE_NAMES[s] for s in self.drive_state]}
