"""One emulated CiA 402 servo node (CANopen CiA 301 communication, CiA 402 drive states, CST only).

Clock-free, like plant_emulator.odrive_axis: every call takes `now` (seconds on any monotonic clock), so the
same object runs in realtime, in lockstep and in unit tests; frames out go through `send(cob_id, data)`.
The object dictionary is the shipped EDS (can_dbc/cia402_servo.eds), so what a master reads over SDO is what
the file promises. Behaviour modelled on CiA 301/402:
- NMT: boot-up -> PRE-OPERATIONAL; start/stop/pre-operational/reset; PDOs only in OPERATIONAL; leaving
  OPERATIONAL while the power stage is on is a communication fault (0x6007 = 1);
- SDO expedited server, abort codes for unknown objects, read-only writes, bad lengths and values; fixed PDO
  mapping and COB-IDs, which a master may re-write in CiA 301's order (PDO invalid, count 0, entries, count);
- heartbeat producer 0x700+id every 0x1017 ms; heartbeat consumer 0x1016 (the master's);
- SYNC: TPDO1 (statusword, position actual) on every SYNC in OPERATIONAL (at once, or once the profile has
  latched the position of that SYNC: answer_sync); no SYNC for `sync_loss_cycles`
  periods of 0x1006 while enabled -> fault reaction (torque zero) -> FAULT, EMCY 0x8700;
- RPDO1 (controlword, target torque) acts on arrival; the target torque applies only in OPERATION
  ENABLED with modes of operation display 10 (CST), clamped to 0x6072;
- EMCY 0x80+id on every fault (and the 0x0000 reset EMCY on fault reset).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from can_dbc import cia402 as co

PDO_INVALID = 0x8000_0000  # COB-ID bit 31: the PDO does not exist
_WATCHED = frozenset({0x1006, 0x1016, 0x1017})  # the objects the watches read (cached: Cia402Node._watch_params)
_MODE_DISPLAY, _MAX_TORQUE, _TARGET_TORQUE, _RATED_TORQUE = (0x6061, 0), (0x6072, 0), (0x6071, 0), (0x6076, 0)


class Cia402Node:
    def __init__(self, node_id: int, send: Callable[[int, bytes], None], sync_loss_cycles: int = 3,
                 event: Callable[[str], None] | None = None) -> None:
        self.id = node_id
        self.send = send
        self.event = event or (lambda text: None)
        self.sync_loss_cycles = sync_loss_cycles
        # a drive whose state machine is stuck (its controlwords are taken, never acted on), and a master-heartbeat
        # watch switched off whatever 0x1016 says: set by tests (a compiled class has no methods to replace)
        self.controlwords_ignored = False
        self.master_watch = True
        self.od = co.load_eds(node_id)
        self.value: dict[tuple[int, int], int] = {k: e.default for k, e in self.od.items()}
        self._watch_params()
        self.nmt = co.NMT_BOOTUP
        self.state = co.NOT_READY
        self.error_code = 0
        self.last_sync = -math.inf
        self.last_master_hb = -math.inf
        self.next_heartbeat = 0.0
        self.position = 0                   # increments, set by the profile each sample
        self.sync_pending = False           # a SYNC came; its TPDO1 is not sent yet
        # fault injection (plant_emulator.cia402_inject): objects whose SDO access aborts, a silenced heartbeat
        # producer, PDOs still to send / take one byte short
        self.sdo_abort: set[tuple[int, int]] = set()
        self.heartbeat_silenced = False
        self.tpdo_short = self.rpdo_short = 0
        self.counts = {"sdo": 0, "sdo_abort": 0, "nmt_commands": 0, "sync": 0, "rpdo": 0, "rpdo_bad_length": 0,
                       "tpdo": 0, "emcy": 0, "faults": 0, "tpdo_short_sent": 0, "rpdo_short_taken": 0}
        self._cw = 0

    # --- the dictionary ---------------------------------------------------------------------------
    def get(self, index: int, sub: int = 0) -> int:
        return self.value[(index, sub)]

    def _set(self, index: int, sub: int, v: int) -> None:
        self.value[(index, sub)] = v
        if index in _WATCHED:
            self._watch_params()

    def _watch_params(self) -> None:
        """The watches' settings, read from the dictionary when written, not on each of the loop's wake-ups
        (several a period): heartbeat producer 0x1017 [s], SYNC period 0x1006 [s], the master's heartbeat
        consumer 0x1016.1 (its node id, its time [s])."""
        self.hb_producer_s = self.get(0x1017) * 1e-3
        self.sync_period = self.get(0x1006) * 1e-6
        consumer = self.get(0x1016, 1)
        self.master_id, self.hb_consumer_s = (consumer >> 16) & 0x7F, (consumer & 0xFFFF) * 1e-3
        if not self.master_watch:
            self.hb_consumer_s = 0.0

    @property
    def torque_permille(self) -> int:
        """The torque the power stage applies [per mille of 0x6076]: zero unless enabled in CST."""
        v = self.value  # (the dictionary read directly: this runs for every node on every RPDO1)
        if self.state != co.OPERATION_ENABLED or v[_MODE_DISPLAY] != co.MODE_CST or self.nmt != co.NMT_OPERATIONAL:
            return 0
        lim, t = v[_MAX_TORQUE], v[_TARGET_TORQUE]
        return -lim if t < -lim else (lim if t > lim else t)

    @property
    def rated_torque_nm(self) -> float:
        return self.value[_RATED_TORQUE] / 1000.0  # 0x6076 is in mN.m

    # --- NMT -------------------------------------------------------------------------------------
    def boot(self, now: float) -> None:
        """Power-on / reset: the dictionary to its EDS defaults, boot-up message, PRE-OPERATIONAL."""
        self.value = {k: e.default for k, e in self.od.items()}
        self._watch_params()
        self.state, self.error_code, self._cw = co.SWITCH_ON_DISABLED, 0, 0
        self.last_sync = self.last_master_hb = -math.inf
        self.sync_pending = False
        self.send(co.HEARTBEAT_BASE + self.id, bytes((co.NMT_BOOTUP,)))
        self.nmt = co.NMT_PRE_OPERATIONAL
        self.next_heartbeat = now
        self._status()

    def on_nmt(self, data: bytes, now: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        self.counts["nmt_commands"] += 1
        cmd = data[0]
        if cmd in (co.NMT_RESET_NODE, co.NMT_RESET_COMM):
            self.boot(now)
            return
        new = {co.NMT_START: co.NMT_OPERATIONAL, co.NMT_STOP: co.NMT_STOPPED,
               co.NMT_PREOP: co.NMT_PRE_OPERATIONAL}.get(cmd)
        if new is None or new == self.nmt:
            return
        was, self.nmt = self.nmt, new
        self.event(f"node {self.id}: NMT {co.NMT_NAMES[was]} -> {co.NMT_NAMES[new]}")
        if new == co.NMT_OPERATIONAL:
            self.last_sync = now  # the SYNC watch starts with the PDOs
        elif self.state in (co.OPERATION_ENABLED, co.QUICK_STOP_ACTIVE) and self.get(0x6007) == 1:
            self.fault(co.EMCY_COMMUNICATION)

    # --- SDO server ----------------------------------------------------------------------------
    def on_sdo(self, data: bytes) -> None:
        req = co.decode_sdo(data)
        if req is None:
            return
        self.counts["sdo"] += 1
        cmd, index, sub, payload = req
        ccs = cmd >> 5
        entry = self.od.get((index, sub))
        code = 0
        if ccs not in (1, 2):
            code = co.ABORT_COMMAND
        elif (index, sub) in self.sdo_abort:
            code = co.ABORT_TRANSFER  # injected: the application refuses the object
        elif entry is None:
            code = co.ABORT_NO_SUBINDEX if any(k[0] == index for k in self.od) else co.ABORT_NO_OBJECT
        elif ccs == 2:  # upload (read)
            if entry.access == "wo":
                code = co.ABORT_WRITE_ONLY
            else:
                v = self._read(index, sub) & ((1 << 8 * entry.size) - 1)
                raw = v.to_bytes(entry.size, "little").ljust(4, b"\0")
                self._reply(0x43 | ((4 - entry.size) << 2), index, sub, raw)
                return
        else:  # download (write), expedited only
            n = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else entry.size
            if not cmd & 0x02:
                code = co.ABORT_COMMAND  # segmented: the dictionary has no object longer than 4 bytes
            elif entry.access in ("ro", "const"):
                code = co.ABORT_READ_ONLY
            elif n != entry.size:
                code = co.ABORT_LENGTH
            else:
                v = struct.unpack("<" + entry.fmt, payload[:n])[0]
                code = self._write(index, sub, v)
                if not code:
                    self._reply(0x60, index, sub, b"\0\0\0\0")
                    return
        self.counts["sdo_abort"] += 1
        self.send(co.SDO_TX_BASE + self.id, co.encode_sdo_abort(index, sub, code))

    def _reply(self, cmd: int, index: int, sub: int, raw: bytes) -> None:
        self.send(co.SDO_TX_BASE + self.id, struct.pack("<BHB4s", cmd, index, sub, raw))

    def _read(self, index: int, sub: int) -> int:
        if index == 0x6041:
            return co.statusword(self.state)
        if index == 0x6064:
            return self.position
        if index == 0x6077:
            return self.torque_permille
        if index == 0x603F:
            return self.error_code
        return self.get(index, sub)

    def _write(self, index: int, sub: int, v: int) -> int:
        """Apply one written value; an abort code, or 0."""
        if index == 0x6060:
            if v not in (0, co.MODE_CST):
                return co.ABORT_RANGE  # this drive has CST only
            self._set(0x6060, 0, v)
            self._set(0x6061, 0, v)  # the mode is taken at once (no mode switch in progress)
            return 0
        if index in (0x1400, 0x1600, 0x1800, 0x1A00) and self.nmt == co.NMT_OPERATIONAL:
            return co.ABORT_STATE  # PDO parameters only in PRE-OPERATIONAL
        if index in (0x1600, 0x1A00) and v != self.od[(index, sub)].default and not (sub == 0 and v == 0):
            return co.ABORT_RANGE  # fixed mapping: what the EDS says (count 0 while a master re-maps it)
        if index in (0x1400, 0x1800) and sub == 1 and v & 0x7FFF_FFFF != self.od[(index, 1)].default:
            return co.ABORT_RANGE  # fixed COB-ID; bit 31 (PDO invalid) may be set and cleared
        if index == 0x1800 and sub == 2 and v != 1:
            return co.ABORT_RANGE  # TPDO1 on every SYNC is the only transmission this drive has
        self._set(index, sub, v)
        if index == 0x6040:
            self.on_controlword(v)
        return 0

    # --- CiA 402 state machine -----------------------------------------------------------------
    def on_controlword(self, cw: int) -> None:
        if self.controlwords_ignored:
            return
        was, s = self.state, self.state
        rising_reset = cw & co.CW_FAULT_RESET and not self._cw & co.CW_FAULT_RESET
        self._cw = cw
        self._set(0x6040, 0, cw)
        if s == co.FAULT:
            if rising_reset:
                s = co.SWITCH_ON_DISABLED
                self.error_code = 0
                self._set(0x1001, 0, 0)
                self._emcy(co.EMCY_NO_ERROR)
        elif s in (co.NOT_READY, co.FAULT_REACTION_ACTIVE):
            pass
        elif cw & 0x02 == 0:                          # disable voltage
            s = co.SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:                       # quick stop
            s = co.QUICK_STOP_ACTIVE if s == co.OPERATION_ENABLED else co.SWITCH_ON_DISABLED
        elif cw & 0x87 == 0x06:                       # shutdown
            if s in (co.SWITCH_ON_DISABLED, co.SWITCHED_ON, co.OPERATION_ENABLED):
                s = co.READY_TO_SWITCH_ON
        elif cw & 0x8F == 0x07:                       # switch on / disable operation
            if s in (co.READY_TO_SWITCH_ON, co.OPERATION_ENABLED):
                s = co.SWITCHED_ON
        elif cw & 0x8F == 0x0F:                       # enable operation (switch on + enable from RTSO too)
            if s in (co.SWITCHED_ON, co.READY_TO_SWITCH_ON, co.QUICK_STOP_ACTIVE):
                s = co.OPERATION_ENABLED
        if s == co.QUICK_STOP_ACTIVE and self.get(0x605A) in (1, 2, 3, 4):
            s = co.SWITCH_ON_DISABLED  # torque mode: the stop is the torque going to zero, then disabled
        if s != was:
            self.state = s
            self.event(f"node {self.id}: {co.STATE_NAMES[was]} -> {co.STATE_NAMES[s]}")

    def fault(self, code: int) -> None:
        """Fault reaction (torque zero at once) -> FAULT, EMCY with the error code."""
        if self.state in (co.FAULT, co.FAULT_REACTION_ACTIVE):
            return
        self.counts["faults"] += 1
        was = self.state
        self.state = co.FAULT  # the reaction of a torque drive is the torque's removal: done within the call
        self.error_code = code
        self._set(0x1001, 0, 0x11 if code in (co.EMCY_COMMUNICATION, co.EMCY_HEARTBEAT, co.EMCY_SYNC) else 0x01)
        self.event(f"node {self.id}: fault 0x{code:04X} ({co.EMCY_NAMES.get(code, '?')}): {co.STATE_NAMES[was]} -> "
                   "FAULT REACTION ACTIVE (torque zero) -> FAULT, EMCY sent")
        self._emcy(code)

    def _emcy(self, code: int) -> None:
        self.counts["emcy"] += 1
        self.send(co.EMCY_BASE + self.id, co.encode_emcy(code, self.get(0x1001)))

    # --- PDOs, SYNC, heartbeat ------------------------------------------------------------------
    def on_sync(self, now: float, answer: bool = True) -> None:
        """SYNC: the SYNC watch restarts and TPDO1 is due; `answer=False` leaves the TPDO to answer_sync(), once the
        profile has latched the position of this SYNC (the realtime emulator samples the plant at its arrival)."""
        if self.nmt != co.NMT_OPERATIONAL:
            return
        self.counts["sync"] += 1
        self.last_sync = now
        self.sync_pending = True
        if answer:
            self.answer_sync()

    def answer_sync(self) -> None:
        """TPDO1 (statusword, position actual) for the newest SYNC, once; nothing if none is pending."""
        if not self.sync_pending or self.nmt != co.NMT_OPERATIONAL:
            return
        if self.get(0x1800, 1) & PDO_INVALID or self.get(0x1A00) == 0:
            self.sync_pending = False  # TPDO1 switched off (a master re-mapping it)
            return
        self.sync_pending = False
        data = co.encode_tpdo1(co.statusword(self.state), self.position)
        if self.tpdo_short:
            self.tpdo_short -= 1
            self.counts["tpdo_short_sent"] += 1
            data = data[:-1]
        self.send(co.TPDO1_BASE + self.id, data)
        self.counts["tpdo"] += 1

    def on_rpdo(self, data: bytes) -> bool:
        """RPDO1; True if it was taken (the torque may have changed)."""
        if self.nmt != co.NMT_OPERATIONAL or self.get(0x1400, 1) & PDO_INVALID or self.get(0x1600) == 0:
            return False
        if self.rpdo_short:
            self.rpdo_short -= 1
            self.counts["rpdo_short_taken"] += 1
            data = bytes(data)[:-1]
        v = co.decode_rpdo1(bytes(data))
        if v is None:
            self.counts["rpdo_bad_length"] += 1  # CiA 301: a PDO shorter than its mapping is an error
            if len(data) < 4:
                self.fault(co.EMCY_PDO_LENGTH)
            return False
        self.counts["rpdo"] += 1
        self._set(0x6071, 0, v[1])
        if v[0] != self._cw:
            self.on_controlword(v[0])
        return True

    def on_master_heartbeat(self, producer: int, now: float) -> None:
        if producer == self.master_id:
            self.last_master_hb = now

    def sync_period_s(self) -> float:
        return self.sync_period

    def watch_due(self) -> float:
        """The next instant check() has something to do (heartbeat, SYNC and master-heartbeat watches)."""
        due = self.next_heartbeat if self.hb_producer_s else math.inf
        if self.state == co.OPERATION_ENABLED:
            if self.sync_period > 0:
                d = self.last_sync + self.sync_loss_cycles * self.sync_period + 1e-6
                if d < due:
                    due = d
            if self.hb_consumer_s and self.last_master_hb > -math.inf:
                d = self.last_master_hb + self.hb_consumer_s + 1e-6
                if d < due:
                    due = d
        return due

    def check(self, now: float) -> bool:
        """Heartbeat production and the watches; True if the node faulted now."""
        if self.hb_producer_s and now >= self.next_heartbeat:
            if not self.heartbeat_silenced:
                self._status()
            self.next_heartbeat = max(self.next_heartbeat + self.hb_producer_s, now)
        if self.state != co.OPERATION_ENABLED or self.nmt != co.NMT_OPERATIONAL:
            return False
        period = self.sync_period
        if period > 0 and now - self.last_sync > self.sync_loss_cycles * period:
            self.fault(co.EMCY_SYNC)
            return True
        hb = self.hb_consumer_s
        if hb and self.last_master_hb > -math.inf and now - self.last_master_hb > hb:
            self.fault(co.EMCY_HEARTBEAT)
            return True
        return False

    def _status(self) -> None:
        self.send(co.HEARTBEAT_BASE + self.id, bytes((self.nmt,)))
