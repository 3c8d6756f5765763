"""The controller as a CANopen CiA 402 master (profile `cia402`): two CST servo drives, one per joint.

The same DriveIO surface as firmware_py.bus_io.BusIO and firmware_py.profiles.OdriveBusIO. Here the controller
is the bus's clock: it produces SYNC at the control rate; each drive answers with TPDO1 (statusword 0x6041,
position actual 0x6064 in increments); both TPDO1s are a fresh sample; the law runs; RPDO1 (controlword 0x6040,
target torque 0x6071 in per mille of the rated torque 0x6076) goes out before the next SYNC.

- realtime (wall clock, no sample counter on the bus): `cycle()` is the read(): SYNC at the tick, then the two
  TPDO1s are waited for (at most TPDO_WAIT periods); there is no phase lock (the sample is as old as our own
  SYNC). The pair answering SYNC m is sample m (the drive latched its position at that SYNC).
- lockstep: SYNC goes out right after the RPDO1 pair (the emulator advances the plant on the pair, then answers
  the SYNC with the new sample), so a tick is one SYNC.

Start-up (on the operator's Enable), per node over expedited SDO (our own client: canopen's needs its Network
and Notifier thread reading the same bus as the loop): NMT pre-operational; 0x1000 must be a CiA 402 servo;
0x6060 = 10 (CST) and 0x6061 read back; 0x1006 cycle period and 0x60C2 interpolation period; the PDO mapping
(read; written only where the drive differs: _map_pdos); 0x6076 rated torque (read, written from the config
only if it differs, read back) and 0x6072 max torque; heartbeat producer 0x1017 and consumer 0x1016 (watching
this master, 0x77F); 0x6007 = 1 (fault on a lost connection). An SDO abort or timeout is a one-line fault
naming the object. Then NMT start and, cycle by cycle over RPDO1, shutdown -> switch on -> enable operation;
`ready` once every axis shows OPERATION ENABLED. A drive found in FAULT is reset (controlword bit 7) only after
the operator's CLEAR_FAULT_AND_ENABLE. Shut-down (Disable, FAULT, E-stop): zero torque + disable operation -> NMT
pre-operational. Faults: an EMCY, the statusword's fault bit, an axis leaving OPERATION ENABLED, a heartbeat
lost or showing another NMT state (a missing TPDO pair is a miss, the firmware's own ENCODER_TIMEOUT).
A dry run (--dry-run: nothing is sent) starts nothing and produces no SYNC: it follows the real master's SYNC
(sample m answers its SYNC m), decodes the TPDO1s it triggers and logs the torque it would send.

(Over 400 lines on purpose: start-up, the cycle, supervision and shut-down of one CANopen master are one state
machine over one bus, read together; the codec is can_dbc.cia402.)
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from typing import Any

import can

from can_dbc import cia402 as co
from can_dbc import codec
from firmware_py.bus_io import publish_axis_pair
from firmware_py.operator_frames import handle_operator_frame

_WAITING, _ENABLED, _FAULT = codec.STATE_WAITING_ENCODER, codec.STATE_ENABLED, codec.STATE_FAULT
_TPDO, _EMCY, _SDO, _HB, _OTHER_MASTER = range(5)

SDO_TIMEOUT_S = 0.2      # one expedited transfer (CiA 301 leaves it to the application)
HEARTBEAT_MS = 50        # the drives' producer time 0x1017
HEARTBEAT_LOST = 3       # producer periods without a heartbeat: the drive is lost
MASTER_HB_MS = 100       # the drives' consumer time 0x1016 for this master's heartbeat (sent with the status)
DEVICE_TYPE_SERVO = 0x0002_0192  # 0x1000: CiA 402 (0x0192), servo drive (0x0002)
# realtime: how long after its SYNC the TPDO1 pair is waited for, in periods. The rest of the period is the law's
# (tens of us, p99 ~0.2 ms on a loaded host) and RPDO1's, before the next SYNC. Measured on udp-netns: the pair
# arrives 0.3 ms (p50) to 0.5 ms (p99) after SYNC (delay_up 0.15 ms + jitter + two transports + the emulator's
# wake-up), up to 0.7 ms now and then on a shared host: half a period missed some
TPDO_WAIT = 0.75
# a SYNC this many periods after its deadline latches off the grid: its sample is not used (cycle). The law
# assumes samples on the period grid (within plausibility.sample_jitter_s, 0.1 ms); a SYNC normally leaves
# within 50 us (p99.9) of its deadline; a quarter period off (at 1 rad/s 0.25 mrad, ~5 LSB) is a host stall
SYNC_LATE = 0.25
OWN_STALL_S = 0.0005  # world clock: a wake-up later than this past its timeout is this process' own stall


PDO_INVALID = 0x8000_0000  # COB-ID bit 31: the PDO does not exist (while it is being mapped)
# (name, communication object, mapping object, COB-ID base, transmission type, mapped objects index << 16 | bits)
PDO_MAP = (("TPDO1", 0x1800, 0x1A00, co.TPDO1_BASE, 1, (0x6041_0010, 0x6064_0020)),   # on every SYNC
           ("RPDO1", 0x1400, 0x1600, co.RPDO1_BASE, 255, (0x6040_0010, 0x6071_0010)))  # acts on arrival


def _interpolation_period(period_us: int) -> tuple[int, int]:
    """0x60C2 (value u8, index: the period is value x 10^index s) for a period in whole microseconds."""
    for index, unit in ((-3, 1000), (-4, 100), (-5, 10)):
        if period_us % unit == 0 and period_us // unit <= 0xFF:
            return period_us // unit, index
    return min(period_us, 0xFF), -6


def _mono(epoch_s: float, now: float) -> float:
    """A frame's kernel receive time (epoch s) on CLOCK_MONOTONIC (now if unknown or in the future)."""
    if not epoch_s:
        return now
    return min(now, now - (time.time() - epoch_s))


class Cia402Error(Exception):
    """A one-line start-up failure (an SDO abort or timeout, a wrong device, a refused mode)."""


class Cia402BusIO:
    resynced = False
    has_counter = False
    count_pairs = False  # the SYNC number indexes each pair (publish_axis_pair's index)
    sync_master = True   # the controller produces SYNC: the loop is the bus's clock (firmware_py.loops)
    world = False        # world clock (emulation): set by firmware_py.loops.WallClockTicks(world=True)

    def __init__(self, bus: can.BusABC, counters: Any, cfg: Any, event: Callable[[str], None] | None = None,
                 dry_run: bool = False, period_s: float | None = None,
                 torque_limit: tuple[float, float] = (32.767, 32.767)) -> None:
        self.bus = bus
        self.recv = bus.recv
        self.c = counters
        self.cfg = cfg
        self.period_s = period_s
        self.cycle_s = period_s or 0.001
        self.nodes = tuple(cfg.node_ids)
        self.event = event or (lambda text: None)
        self.dry_run = dry_run
        self.lockstep = False  # set by firmware_py.loops.LockstepTicks
        self.rad_per_incr = tuple(2.0 * math.pi * cfg.direction[j] / (cfg.gear_ratio[j] * cfg.encoder_increments)
                                  for j in range(2))
        self.motor_per_joint = tuple(cfg.direction[j] / cfg.gear_ratio[j] for j in range(2))
        self.nm_per_permille = cfg.rated_torque_nm / 1000.0
        self.rated_mnm = round(cfg.rated_torque_nm * 1000.0)
        self.max_permille = tuple(min(0x7FFF, math.ceil(torque_limit[j] / cfg.gear_ratio[j] / self.nm_per_permille)
                                      + 1) for j in range(2))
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
        self.OWN_IDS = () if dry_run else (co.SYNC_ID, co.HEARTBEAT_BASE + co.MASTER_ID, *self._rpdo_id)
        self.RX_IDS = (*self._dispatch, codec.ENABLE_ID, codec.ESTOP_ID)  # SocketCAN: other masters' ids too
        self._pos = [0, 0]
        self._t = [0.0, 0.0]
        self._new = [False, False]
        self.positions = (0, 0)
        self.statusword = [0, 0]
        self.drive_state = [co.NOT_READY, co.NOT_READY]
        self._tpdo_since_start = [False, False]
        self.hb_state = [-1, -1]
        self.hb_mono = [0.0, 0.0]
        # world clock: the controller's own stalls (it was descheduled; monotonic seconds in all, and the list
        # (epoch, s) for controller.json); a watch counts only the silence observed awake, so the stalled total at
        # each heartbeat is kept to subtract
        self.own_stalled_s = 0.0
        self.stalls: list[tuple[float, float]] = []
        self.hb_stalled = [0.0, 0.0]
        self._tpdo_n = [0, 0]    # TPDO1s per drive since start-up, and our SYNC count then (world clock indexing)
        self._sync0 = 0
        self._pair_n = 0         # the newest SYNC (since start-up) both drives have answered
        self._ring: list[list[tuple[int, float] | None]] = [[None] * 4, [None] * 4]  # (position, time) by count
        self.emcy: list[tuple[int, int, int]] = []   # (node, error code, error register) not yet acted on
        self.other_master = 0                       # NMT/SYNC/RPDO/SDO frames of another master: ignored
        self.cw = [co.CW_SHUTDOWN, co.CW_SHUTDOWN]
        self.last_torque = (0, 0)                   # per mille of the last RPDO1 pair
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
    def handle(self, msg: can.Message) -> None:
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
            self.statusword[j] = v[0]
            self.drive_state[j] = co.state_of(v[0])
            self._tpdo_since_start[j] = True
            self._world_pair()
            return
        if self._new[j]:
            self.c.encoder_superseded += 1
        self.c.encoder_ok += 1
        self.statusword[j] = v[0]
        self.drive_state[j] = co.state_of(v[0])
        self._tpdo_since_start[j] = True
        self._pos[j] = v[1]
        self._t[j] = t
        self._new[j] = True
        if self._new[0] and self._new[1]:
            # realtime: the pair answers our newest SYNC (sample m is SYNC m, as the drive latched it)
            publish_axis_pair(self, None if self.lockstep or self.syncs == 0 else self.syncs - 1)

    def _world_pair(self) -> None:
        """World clock: the n-th TPDO1 of each drive since start-up answers our n-th SYNC since then (the emulated
        world answers every SYNC once, in order; after a stall an answer may come after our next SYNC, and one
        drive's before the other's): the pair of SYNC n is published once both have answered it."""
        n = min(self._tpdo_n)
        if n <= self._pair_n:
            return
        self._pair_n = n
        a, b = self._ring[0][n & 3], self._ring[1][n & 3]
        if a is None or b is None:
            return  # a drive's answer to that SYNC was rejected (bad length): no sample
        (self._pos[0], self._t[0]), (self._pos[1], self._t[1]) = a, b
        self._new[0] = self._new[1] = True
        publish_axis_pair(self, self._sync0 + n - 1)

    def drain(self) -> None:
        recv = self.recv
        while (msg := recv(0.0)) is not None:
            self.handle(msg)

    def cycle(self, deadline_ns: int | None = None) -> None:
        """The realtime read(): SYNC, then both TPDO1s (at most TPDO_WAIT periods); the loop's clock is ours.

        Wall clock: the drives latch their positions when SYNC arrives, so a SYNC sent more than SYNC_LATE periods
        after the tick's deadline (a late wake-up) latches a sample off the period grid the law assumes: its answer
        is not used (a miss: the observer coasts one period), though the SYNC goes out (the drives' SYNC watch and
        the sample count stay in step). World clock (emulation): the world advances one period per SYNC, so a
        late SYNC is on the world's grid and its answer is used; the wait counts only time this process was awake
        (a wake-up more than OWN_STALL_S past the earlier of its timeout and the frame that woke it is our own
        stall: the deadline moves by it, so a pair the emulator sends after a host stall still counts)."""
        self.drain()
        if not self.started or self.lockstep:
            return
        if self.fresh or self._new[0] or self._new[1]:
            self.c.encoder_stale += 1  # the last SYNC's answer came after its tick: not this cycle's sample
            self.fresh = self._new[0] = self._new[1] = False
        self._send(co.SYNC_ID, b"")
        self.syncs += 1
        now, wait = time.monotonic(), TPDO_WAIT * self.cycle_s
        world = self.world
        off_grid = (not world and deadline_ns is not None
                    and now * 1e9 - deadline_ns > SYNC_LATE * self.cycle_s * 1e9)
        deadline, limit = now + wait, time.time() + wait  # monotonic, and epoch for the frames' receive times
        recv = self.recv
        t_prev = now  # world clock: a gap between two steps of this wait longer than OWN_STALL_S is our own stall
        while not self.fresh:
            # past the deadline only what is queued: a pair that arrived in time while we were descheduled counts
            t_w = time.monotonic()
            if world and t_w - t_prev > OWN_STALL_S:
                self.own_stall(t_w - t_prev, t_w)  # (descheduled after the SYNC went out, or while handling)
                deadline += t_w - t_prev
                limit += t_w - t_prev
            left = deadline - t_w
            timeout = left if left > 0.0 else 0.0
            msg = recv(timeout)
            if world:
                t_r = time.monotonic()
                woke_for = (t_w + timeout if msg is None
                            else max(t_w, min(t_w + timeout, _mono(msg.timestamp, t_r))))
                own = t_r - woke_for
                if own > OWN_STALL_S:
                    self.own_stall(own, t_r)
                    deadline += own
                    limit += own
                t_prev = t_r
            if msg is None:
                if world and time.monotonic() < deadline:
                    continue
                break
            self.handle(msg)
            if world and self.fresh and self.sample_index != self.syncs - 1:
                self.fresh = False  # the late answer to an earlier SYNC: not this cycle's sample
                self.c.encoder_stale += 1
            t_prev = time.monotonic()
        if self.fresh and (off_grid or max(self._t) > limit):
            self.fresh = False
            self.c.encoder_stale += 1
        self.sync_late += off_grid

    def own_stall(self, seconds: float, ended_mono: float) -> None:
        """World clock: this process was descheduled for `seconds` up to `ended_mono` (it observed nothing)."""
        self.own_stalled_s += seconds
        if len(self.stalls) < 10_000:
            self.stalls.append((time.time() - (time.monotonic() - ended_mono) - seconds, seconds))

    def q(self) -> tuple[float, float]:
        p, r = self.positions, self.rad_per_incr
        return p[0] * r[0], p[1] * r[1]

    # --- drive management ----------------------------------------------------------------------
    def service(self, state: int) -> str | None:
        """Start-up / shut-down / health of the two drives; a returned reason faults the Firmware."""
        if self.dry_run:
            return None
        if self._prev_state == _FAULT and state == _WAITING:
            self._reset_allowed = True  # the operator's CLEAR_FAULT_AND_ENABLE left FAULT
        self._prev_state = state
        want = self.enable_wanted and state in (_WAITING, _ENABLED) and not self.estop
        if want and not self.started:
            try:
                self._startup()
            except Cia402Error as e:
                self._shutdown("start-up failed")
                return str(e)
        elif not want and self.started:
            self._shutdown("e-stop" if self.estop else ("fault" if state not in (_WAITING, _ENABLED) else "disable"))
            return None
        if not self.started:
            return None
        if self.emcy:
            n, code, reg = self.emcy[0]
            self.emcy.clear()
            return (f"cia402: node {n} EMCY 0x{code:04X} ({co.EMCY_NAMES.get(code, 'device specific')}), "
                    f"error register 0x{reg:02X}")
        for j, n in enumerate(self.nodes):
            if self._tpdo_since_start[j] and self.statusword[j] & co.SW_FAULT:
                return self._why_not(f"node {n} statusword 0x{self.statusword[j]:04X} shows a fault")
        if not self.lockstep:
            now = time.monotonic()
            for j, n in enumerate(self.nodes):
                # silence observed awake (world clock: our own stalls since the heartbeat are not counted)
                silent = now - self.hb_mono[j] - (self.own_stalled_s - self.hb_stalled[j])
                if silent > HEARTBEAT_LOST * HEARTBEAT_MS * 1e-3:
                    return self._why_not(f"node {n} heartbeat lost (none for {HEARTBEAT_LOST} x {HEARTBEAT_MS} ms)")
                if self.hb_state[j] not in (co.NMT_OPERATIONAL, -1) and now - self._start_mono > 0.1:
                    return self._why_not(f"node {n} heartbeat shows NMT "
                                         f"{co.NMT_NAMES.get(self.hb_state[j], self.hb_state[j])}")
        if not self.ready:
            for j in range(2):
                if self._tpdo_since_start[j]:
                    s = self.drive_state[j]
                    self.cw[j] = (co.CW_SWITCH_ON if s == co.READY_TO_SWITCH_ON else
                                  co.CW_ENABLE_OPERATION if s in (co.SWITCHED_ON, co.OPERATION_ENABLED) else
                                  co.CW_SHUTDOWN)
            if all(self._tpdo_since_start[j] and self.drive_state[j] == co.OPERATION_ENABLED for j in range(2)):
                self.ready = True
                if self.lockstep:
                    # the first pair showing OPERATION ENABLED is sample 0 (the emulator's first latched)
                    self.sample_index = self.last_counter = 0
                self.event(f"cia402: OPERATION ENABLED in CST on nodes {self.nodes[0]} and {self.nodes[1]}")
            elif not self.lockstep and time.monotonic() - self._start_mono > self.cfg.startup_timeout_s:
                return self._why_not(f"not OPERATION ENABLED {self.cfg.startup_timeout_s:g} s after start-up")
            return None
        for j in range(2):
            if self.drive_state[j] != co.OPERATION_ENABLED:
                return self._why_not("left OPERATION ENABLED")
        return None

    def _why_not(self, what: str) -> str:
        parts = [f"node {n} {co.STATE_NAMES[self.drive_state[j]]} (statusword 0x{self.statusword[j]:04X})"
                 for j, n in enumerate(self.nodes)]
        return f"cia402: {what}: " + "; ".join(parts)

    # --- SDO (expedited client) --------------------------------------------------------------------
    def sdo(self, j: int, index: int, sub: int = 0, value: int | None = None) -> int:
        """One expedited upload (value None) or download to axis j; the value read (or written)."""
        n = self.nodes[j]
        e = self.od.get((index, sub))
        name = f"0x{index:04X}:{sub} ({e.name if e else '?'})"
        what = "read" if value is None else f"write {value} to"
        if e is None:
            raise Cia402Error(f"cia402: node {n}: {what} {name}: not in the EDS")
        if value is None:
            cmd, payload = 0x40, b"\0\0\0\0"
        else:
            cmd, payload = 0x23 | ((4 - e.size) << 2), struct.pack("<" + e.fmt, value).ljust(4, b"\0")
        self._sdo_wait, self._sdo_reply = (j, index, sub), None
        try:
            self._send(co.SDO_RX_BASE + n, struct.pack("<BHB4s", cmd, index, sub, payload))
            deadline = time.monotonic() + SDO_TIMEOUT_S
            while self._sdo_reply is None:
                left = deadline - time.monotonic()
                msg = self.recv(left) if left > 0 else None
                if msg is None:
                    raise Cia402Error(f"cia402: node {n}: SDO {what} {name}: no answer in {SDO_TIMEOUT_S:g} s")
                self.handle(msg)
            reply = self._sdo_reply
        finally:
            self._sdo_wait = None
        if reply[0] == 0x80:
            code = struct.unpack_from("<I", reply, 4)[0]
            raise Cia402Error(f"cia402: node {n}: SDO {what} {name} aborted: 0x{code:08X} "
                              f"({co.ABORT_NAMES.get(code, 'abort')})")
        if value is not None:
            if reply[0] != 0x60:
                raise Cia402Error(f"cia402: node {n}: SDO {what} {name}: bad answer 0x{reply[0]:02X}")
            return value
        if reply[0] & 0xE3 != 0x43:
            raise Cia402Error(f"cia402: node {n}: SDO {what} {name}: not an expedited answer (0x{reply[0]:02X})")
        return struct.unpack_from("<" + e.fmt, reply, 4)[0]

    def _startup(self) -> None:
        self.ready = False
        self._tpdo_since_start = [False, False]
        self.emcy.clear()
        for n in self.nodes:
            self._send(co.NMT_ID, co.encode_nmt(co.NMT_PREOP, n))
        period_us = round(self.cycle_s * 1e6)
        for j, n in enumerate(self.nodes):
            dev = self.sdo(j, 0x1000)
            if dev != DEVICE_TYPE_SERVO:
                raise Cia402Error(f"cia402: node {n}: device type 0x1000 = 0x{dev:08X}, not a CiA 402 servo "
                                  f"(0x{DEVICE_TYPE_SERVO:08X})")
            sw = self.sdo(j, 0x6041)
            if co.state_of(sw) == co.FAULT:
                if not self._reset_allowed:
                    raise Cia402Error(f"cia402: node {n} is in FAULT (error code 0x{self.sdo(j, 0x603F):04X}): "
                                      "reset only on the operator's CLEAR_FAULT_AND_ENABLE")
                self.sdo(j, 0x6040, value=0)
                self.sdo(j, 0x6040, value=co.CW_FAULT_RESET)
                self.event(f"cia402: node {n}: fault reset (controlword bit 7)")
            self.sdo(j, 0x6060, value=co.MODE_CST)
            mode = self.sdo(j, 0x6061)
            if mode != co.MODE_CST:
                raise Cia402Error(f"cia402: node {n}: 0x6061 modes of operation display = {mode}, not CST (10)")
            self.sdo(j, 0x1006, value=period_us)
            value, index = _interpolation_period(period_us)
            self.sdo(j, 0x60C2, 1, value)
            self.sdo(j, 0x60C2, 2, index)
            self._map_pdos(j)
            # read first: on many drives 0x6076 is motor data set at commissioning (read-only or better left
            # alone); only a differing value is written, and it must read back
            if self.sdo(j, 0x6076) != self.rated_mnm:
                self.sdo(j, 0x6076, value=self.rated_mnm)
                if self.sdo(j, 0x6076) != self.rated_mnm:
                    raise Cia402Error(f"cia402: node {n}: 0x6076 rated torque did not take {self.rated_mnm} mN m")
            self.sdo(j, 0x6072, value=self.max_permille[j])
            self.sdo(j, 0x1017, value=HEARTBEAT_MS)
            self.sdo(j, 0x1016, 1, (co.MASTER_ID << 16) | MASTER_HB_MS)
            self.sdo(j, 0x6007, value=1)
        self._reset_allowed = False
        now = time.monotonic()
        self.hb_mono = [now, now]
        self.hb_stalled = [self.own_stalled_s, self.own_stalled_s]
        self.hb_state = [-1, -1]
        self._send(co.HEARTBEAT_BASE + co.MASTER_ID, bytes((co.NMT_OPERATIONAL,)))
        for n in self.nodes:
            self._send(co.NMT_ID, co.encode_nmt(co.NMT_START, n))
        self.cw = [co.CW_SHUTDOWN, co.CW_SHUTDOWN]
        self._tpdo_n, self._sync0, self._pair_n = [0, 0], self.syncs, 0
        self._send_rpdo(0, 0)
        if self.lockstep:
            self._send(co.SYNC_ID, b"")
        self.started = True
        self._start_mono = time.monotonic()
        self.event(f"cia402: start-up over SDO on nodes {self.nodes[0]}, {self.nodes[1]}: device type, CST, "
                   f"cycle {period_us} us, rated torque {self.rated_mnm} mN m, max torque {list(self.max_permille)} "
                   f"per mille, heartbeat {HEARTBEAT_MS} ms, PDOs mapped -> NMT start -> shutdown / switch on / "
                   "enable operation")

    def _map_pdos(self, j: int) -> None:
        """TPDO1 = statusword + position actual on every SYNC, RPDO1 = controlword + target torque: read, and only
        if a drive differs (its own defaults, another mapping) written in CiA 301's order: PDO invalid (COB-ID
        bit 31), mapping count 0, the entries, the count, the transmission type, PDO valid."""
        n = self.nodes[j]
        for name, comm, mapping, cob, ttype, entries in PDO_MAP:
            want = {(mapping, 0): len(entries), **{(mapping, i + 1): e for i, e in enumerate(entries)},
                    (comm, 2): ttype, (comm, 1): cob + n}
            if all(self.sdo(j, *k) == v for k, v in want.items()):
                continue
            self.sdo(j, comm, 1, (cob + n) | PDO_INVALID)
            self.sdo(j, mapping, 0, 0)
            for i, e in enumerate(entries):
                self.sdo(j, mapping, i + 1, e)
            self.sdo(j, mapping, 0, len(entries))
            self.sdo(j, comm, 2, ttype)
            self.sdo(j, comm, 1, cob + n)
            self.event(f"cia402: node {n}: {name} mapped (0x{mapping:04X}: "
                       + ", ".join(f"0x{e >> 16:04X}" for e in entries) + f"; transmission type {ttype})")

    def _shutdown(self, why: str) -> None:
        self.cw = [co.CW_DISABLE_OPERATION, co.CW_DISABLE_OPERATION]
        if self.started:
            self._send_rpdo(0, 0)
        for n in self.nodes:
            self._send(co.NMT_ID, co.encode_nmt(co.NMT_PREOP, n))
        self.started = False
        self.ready = False
        self.event(f"cia402: shut-down ({why}): zero torque + disable operation -> NMT pre-operational on nodes "
                   f"{self.nodes[0]}, {self.nodes[1]}")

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

    def _send_rpdo(self, p1: int, p2: int) -> None:
        self._send(self._rpdo_id[0], co.encode_rpdo1(self.cw[0], p1))
        self._send(self._rpdo_id[1], co.encode_rpdo1(self.cw[1], p2))
        self.last_torque = (p1, p2)

    def send_status(self, state: int, fault_bits: int, overruns: int, missed: int) -> None:  # noqa: ARG002
        """This master's heartbeat (the drives' consumer 0x1016 watches it); no CtrlStatus on a drive bus."""
        self._send(co.HEARTBEAT_BASE + co.MASTER_ID, bytes((co.NMT_OPERATIONAL,)))
        self.c.status_sent += 1

    def report(self) -> dict:
        """What the master counted (controller.json `drive_io`)."""
        return {"syncs": self.syncs, "syncs_late": self.sync_late, "world_clock": self.world,
                "own_stalls": len(self.stalls), "own_stalled_s": round(self.own_stalled_s, 6),
                "other_master_frames": self.other_master,
                "tpdo_bad_length": self.tpdo_bad_length,
                "statusword": [f"0x{w:04X}" for w in self.statusword],
                "drive_state": [co.STATE_NAMES[s] for s in self.drive_state]}

    def _send(self, fid: int, data: bytes) -> None:
        self._sent[fid] = data
        if fid == co.NMT_ID:
            self._sent_nmt.add(data)
        try:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.0005)
        except can.CanError:
            self.c.send_errors += 1
