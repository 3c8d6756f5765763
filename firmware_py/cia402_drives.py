"""The CiA 402 master's drive management (firmware_py.cia402_io.Cia402BusIO's base): start-up over SDO, the PDO
mapping, supervision and shut-down, apart from the cycle (SYNC, TPDO1 pair, RPDO1) that runs every tick.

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
lost or showing another NMT state.

A base class, not a separate object, because management and the cycle share one master's state (started,
ready, the controlwords, the drives' last statuswords and heartbeats) over one bus; this part is the rare,
blocking one (an SDO exchange blocks the loop for ~10 ms at start-up), the cycle the realtime one. It uses the
cycle's `_send`, `recv`, `handle`, `event`, `_send_rpdo` and the attributes Cia402BusIO.__init__ sets.
"""

from __future__ import annotations

import struct
import time
from typing import Any

import can

from can_dbc import cia402 as co
from can_dbc import codec
from firmware_py.bus_io import Counters, node_list

_WAITING, _ENABLED, _FAULT = codec.STATE_WAITING_ENCODER, codec.STATE_ENABLED, codec.STATE_FAULT

SDO_TIMEOUT_S = 0.2      # one expedited transfer (CiA 301 leaves it to the application)
LOCKSTEP_SDO_TIMEOUT_S = 5.0  # lockstep has no time: only a dead emulator (a loaded CI host may stall it 0.2 s)
HEARTBEAT_MS = 50        # the drives' producer time 0x1017
HEARTBEAT_LOST = 3       # producer periods without a heartbeat: the drive is lost
MASTER_HB_MS = 100       # the drives' consumer time 0x1016 for this master's heartbeat (sent with the status)
DEVICE_TYPE_SERVO = 0x0002_0192  # 0x1000: CiA 402 (0x0192), servo drive (0x0002)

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


class Cia402Error(Exception):
    """A one-line start-up failure (an SDO abort or timeout, a wrong device, a refused mode)."""


class Cia402Management:
    """Start-up, supervision and shut-down of the drives, one per joint (see the module docstring).

    The master's state both halves use is declared here, typed, and set by Cia402BusIO.__init__: compiled (mypyc,
    docs/compiled.md), each is a C field of the one object, and the bus, the frames and the callbacks are `Any`
    where they cross (a can.BusABC or the dry run's ListenOnlyBus; a can.Message or the reader's Frame)."""

    bus: Any
    recv: Any                 # bus.recv, or the process' faster reader of the same bus
    send_frame: Any           # (fid, data) -> None
    event: Any                # (text) -> None: the Firmware's event log
    c: Counters
    cfg: Any
    od: Any                   # the EDS' object dictionary: {(index, sub): entry}
    nodes: tuple[int, ...]
    n_axes: int
    cycle_s: float
    dry_run: bool
    lockstep: bool
    started: bool
    ready: bool
    reanchor: bool
    enable_wanted: bool
    estop: bool
    sample_index: int
    last_counter: int
    rated_mnm: int
    max_permille: tuple[int, ...]
    statusword: list[int]
    drive_state: list[int]
    cw: list[int]
    last_torque: tuple[int, ...]
    emcy: list[tuple[int, int, int]]
    _tpdo_since_start: list[bool]
    hb_state: list[int]
    hb_mono: list[float]
    hb_stalled: list[float]
    own_stalled_s: float
    syncs: int
    _tpdo_n: list[int]
    _sync0: int
    _pair_n: int
    _start_mono: float
    _prev_state: int
    _reset_allowed: bool
    _sdo_wait: tuple[int, int, int] | None
    _sdo_reply: bytes | None
    _rpdo_id: tuple[int, ...]
    _sent: dict[int, bytes]
    _sent_nmt: set[bytes]

    def handle(self, msg: Any) -> None:
        raise NotImplementedError  # Cia402BusIO.handle: the SDO exchange reads its answers through it

    def service(self, state: int) -> str | None:
        """Start-up / shut-down / health of the drives; a returned reason faults the Firmware."""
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
            for j in range(self.n_axes):
                if self._tpdo_since_start[j]:
                    s = self.drive_state[j]
                    self.cw[j] = (co.CW_SWITCH_ON if s == co.READY_TO_SWITCH_ON else
                                  co.CW_ENABLE_OPERATION if s in (co.SWITCHED_ON, co.OPERATION_ENABLED) else
                                  co.CW_SHUTDOWN)
            if all(self._tpdo_since_start[j] and self.drive_state[j] == co.OPERATION_ENABLED
                   for j in range(self.n_axes)):
                self.ready = True
                if self.lockstep:
                    # the first pair showing OPERATION ENABLED is sample 0 (the emulator's first latched)
                    self.sample_index = self.last_counter = 0
                self.event(f"cia402: OPERATION ENABLED in CST on nodes {node_list(self.nodes)}")
            elif not self.lockstep and time.monotonic() - self._start_mono > self.cfg.startup_timeout_s:
                return self._why_not(f"not OPERATION ENABLED {self.cfg.startup_timeout_s:g} s after start-up")
            return None
        for j in range(self.n_axes):
            if self.drive_state[j] != co.OPERATION_ENABLED:
                return self._why_not("left OPERATION ENABLED")
        return None

    def _why_not(self, what: str) -> str:
        parts = [f"node {n} {co.STATE_NAMES[self.drive_state[j]]} (statusword 0x{self.statusword[j]:04X})"
                 for j, n in enumerate(self.nodes)
                 if self.n_axes == 2 or self.drive_state[j] != co.OPERATION_ENABLED]  # N: the nodes at fault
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
        self._expect_sdo((j, index, sub))
        try:
            self._send(co.SDO_RX_BASE + n, struct.pack("<BHB4s", cmd, index, sub, payload))
            wait = LOCKSTEP_SDO_TIMEOUT_S if self.lockstep else SDO_TIMEOUT_S
            deadline = time.monotonic() + wait
            while (reply := self._sdo_answer()) is None:
                left = deadline - time.monotonic()
                msg = self.recv(left) if left > 0 else None
                if msg is None:
                    raise Cia402Error(f"cia402: node {n}: SDO {what} {name}: no answer in {wait:g} s")
                self.handle(msg)
        finally:
            self._expect_sdo(None)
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

    def _expect_sdo(self, request: tuple[int, int, int] | None) -> None:
        """The (axis, index, sub) whose answer handle() keeps (None: none). A method, not an assignment in sdo():
        compiled, the attribute set to None there would be read back as None while handle() fills it in."""
        self._sdo_wait, self._sdo_reply = request, None

    def _sdo_answer(self) -> bytes | None:
        return self._sdo_reply

    def _startup(self) -> None:
        self.ready = False
        self._tpdo_since_start = [False] * self.n_axes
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
        self.hb_mono = [now] * self.n_axes
        self.hb_stalled = [self.own_stalled_s] * self.n_axes
        self.hb_state = [-1] * self.n_axes
        self._send(co.HEARTBEAT_BASE + co.MASTER_ID, bytes((co.NMT_OPERATIONAL,)))
        for n in self.nodes:
            self._send(co.NMT_ID, co.encode_nmt(co.NMT_START, n))
        self.cw = [co.CW_SHUTDOWN] * self.n_axes
        self._tpdo_n, self._sync0, self._pair_n = [0] * self.n_axes, self.syncs, 0
        self._send_rpdo(*[0] * self.n_axes)
        if self.lockstep:
            self._send(co.SYNC_ID, b"")
        self.started = True
        self.reanchor = True  # the SDO exchange above blocked the loop for ~10 ms: not a stall of ours
        self._start_mono = time.monotonic()
        self.event(f"cia402: start-up over SDO on nodes {', '.join(map(str, self.nodes))}: device type, CST, "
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
        self.cw = [co.CW_DISABLE_OPERATION] * self.n_axes
        if self.started:
            self._send_rpdo(*[0] * self.n_axes)
        for n in self.nodes:
            self._send(co.NMT_ID, co.encode_nmt(co.NMT_PREOP, n))
        self.started = False
        self.ready = False
        self.event(f"cia402: shut-down ({why}): zero torque + disable operation -> NMT pre-operational on nodes "
                   f"{', '.join(map(str, self.nodes))}")

    # --- frames out (the cycle's and the management's) ----------------------------------------------------------
    def _send_rpdo(self, *permille: int) -> None:
        for j, p in enumerate(permille):
            self._send(self._rpdo_id[j], co.encode_rpdo1(self.cw[j], p))
        self.last_torque = permille

    def _send(self, fid: int, data: bytes) -> None:
        self._sent[fid] = data
        if fid == co.NMT_ID:
            self._sent_nmt.add(data)
        try:
            self.send_frame(fid, data)
        except can.CanError:
            self.c.send_errors += 1
