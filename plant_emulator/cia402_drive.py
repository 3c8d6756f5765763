"""The emulated drive for the `cia402` bus profile: one CiA 402 servo node per joint (plant_emulator.cia402_node)
around the same plant, encoder and jitter models as the other profiles (plant_emulator.drive_profiles'
surface, composed in plant_emulator.process).

Why the plant is sampled at SYNC: in CST the master's SYNC is the cycle; a drive latches its position when SYNC
arrives and answers with TPDO1. So in realtime a SYNC is this profile's sampling trigger (`frame` returns
SYNC): the loop (plant_emulator.realtime) takes the sample at the SYNC's arrival plus the scenario's jitter j_m,
advancing the plant to that instant, and sends TPDO1 delay_up after it (send_sample) -- the nominal instant
(m + 1) T of the other profiles replaced by the master's SYNC, the same jitter, delay and quantisation models.
Sampling on the emulator's own clock instead would alias two free-running 1 kHz clocks (a sample repeated or
skipped now and then: the plausibility monitor trips). Sample m is the m-th SYNC, as the controller counts them.

Units on the bus: position actual = direction * gear * joint rev * increments per rev (int32), target torque
per mille of the rated torque 0x6076 (motor side); joint torque = direction * gear * motor torque.
Lockstep: once every node is OPERATION ENABLED in CST, a SYNC is answered at once with the pending sample;
RPDO1 from both nodes advances the plant one period.
"""

from __future__ import annotations

import math
from typing import Any

from can_dbc import cia402 as co
from can_dbc import codec
from plant_emulator.cia402_inject import Cia402Injector
from plant_emulator.cia402_node import Cia402Node
from plant_emulator.drive_host import NONE, OFF, SYNC, TORQUE, DriveHost, DriveState, paired_torques

_MODE_DISPLAY = (0x6061, 0)  # modes of operation display: the dictionary's key, read on every frame


class Cia402Drive(DriveState):
    status_every_s = math.inf   # heartbeats come from the nodes' own watches (watchdog_due / check_watchdog)
    samples_on_sync = True      # realtime: a sample is taken on each SYNC (frame() -> SYNC), not on a schedule
    lockstep_status_every = 100

    def __init__(self, host: DriveHost) -> None:
        sc, b = host.sc, host.sc.bus
        self.host, self.c = host, host.c
        self.nodes = tuple(Cia402Node(n, host.send, b.sync_loss_cycles, host.event) for n in b.node_ids)
        n_axes = len(b.node_ids)  # one node per joint: two (the two-link bus), or N (hil_contracts.arm_bus)
        self.incr_per_count = tuple(b.direction[j] * b.gear_ratio[j] * b.encoder_increments / sc.sensors.encoder_cpr
                                    for j in range(n_axes))
        self.joint_per_permille = tuple(b.direction[j] * b.gear_ratio[j] / 1000.0 for j in range(n_axes))
        self._of: dict[int, tuple[int, int]] = {}
        for j, n in enumerate(b.node_ids):
            self._of[co.RPDO1_BASE + n] = (0, j)
            self._of[co.SDO_RX_BASE + n] = (1, j)
        own = [base + n for n in b.node_ids for base in (co.TPDO1_BASE, co.SDO_TX_BASE, co.EMCY_BASE,
                                                         co.HEARTBEAT_BASE)]
        self.OWN_IDS = tuple(own)
        self._own = frozenset(own)
        self.RX_IDS = (co.NMT_ID, co.SYNC_ID, co.HEARTBEAT_BASE + co.MASTER_ID, *self._of, codec.ENABLE_ID,
                       codec.ESTOP_ID)
        super().__init__(n_axes)
        self.injector: Cia402Injector | None = None  # cia-* fault injection (set_injections)
        for node in self.nodes:
            node.boot(0.0)

    @staticmethod
    def node_enabled(n: Cia402Node) -> bool:
        """The node's power stage applies its target torque (OPERATION ENABLED, NMT OPERATIONAL, CST)."""
        return n.state == co.OPERATION_ENABLED and n.nmt == co.NMT_OPERATIONAL and n.value[_MODE_DISPLAY] == co.MODE_CST

    def enabled(self) -> tuple[bool, ...]:
        """Which nodes apply torque; each is a drive of its own (one enabled alone moves its joint)."""
        return tuple(self.node_enabled(n) for n in self.nodes)

    def joint_torques(self) -> tuple[float, ...]:
        k = self.joint_per_permille
        return tuple([n.torque_permille * n.rated_torque_nm * k[j] for j, n in enumerate(self.nodes)])

    def handle(self, msg: Any, now: float) -> int:
        """Route one frame to its node(s); the axis of an accepted RPDO1, -2 for SYNC, else -1."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.c.unknown_id += 1
            return -1
        fid, data = msg.arbitration_id, bytes(msg.data)
        if fid == co.SYNC_ID:
            for n in self.nodes:
                n.on_sync(now, answer=False)  # TPDO1 once the position of this SYNC is latched (answer_sync)
            return -2
        hit = self._of.get(fid)
        if hit is not None:
            kind, j = hit
            if kind == 1:
                self.c.axis_commands += 1
                self.nodes[j].on_sdo(data)
                return -1
            return j if self.nodes[j].on_rpdo(data) else -1
        if fid == co.NMT_ID:
            self.c.axis_commands += 1
            for n in self.nodes:
                n.on_nmt(data, now)
        elif fid == co.HEARTBEAT_BASE + co.MASTER_ID:
            for n in self.nodes:
                n.on_master_heartbeat(co.MASTER_ID, now)
        elif fid in self._own or fid in (codec.ENABLE_ID, codec.ESTOP_ID):
            self.c.ignored += 1
        else:
            self.c.unknown_id += 1
        return -1

    def frame(self, msg: Any, w: float, now: float) -> int:  # noqa: ARG002
        """Each node is an independent drive: its RPDO1 sets its own joint's torque as soon as that node is enabled,
        whatever the other node does (a disabled node contributes zero); a node leaving OPERATION ENABLED takes its
        torque off at once (OFF), the other keeps its own (`torque_kept`).

        Why the frame's kind is looked at before the nodes' states: a SYNC (one a period) changes no node's state,
        and an RPDO1 or SDO request changes only its own node's, so only that node is compared before and after
        (three frames a period on every node cost most of the emulator's time when every frame compared all)."""
        fid = msg.arbitration_id
        plain = not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
        if fid == co.SYNC_ID and plain:
            for n in self.nodes:
                n.on_sync(w, answer=False)  # TPDO1 once the position of this SYNC is latched (answer_sync)
            return SYNC
        hit = self._of.get(fid) if plain else None
        if hit is None:  # NMT (every node), the master's heartbeat, anything else: compared on every node
            was = self.enabled()
            self.handle(msg, w)
            if any(a and not b for a, b in zip(was, self.enabled(), strict=True)):
                self.tau = self.joint_torques()
                return OFF
            return NONE
        node = self.nodes[hit[1]]
        was_on = self.node_enabled(node)
        j = self.handle(msg, w)
        on = self.node_enabled(node)
        if was_on and not on:
            self.tau = self.joint_torques()
            return OFF
        if j >= 0 and on:
            self.tau = self.joint_torques()
            self.start_ok = any(self.tau)
            self.ref_instant = self.host.last_sent_world
            if not any(self.node_enabled(n) for n in self.nodes[j + 1:]):
                self.c.torque_ok += 1  # the last enabled node's command completes the cycle's (counted once)
            self.watchdog = codec.WATCHDOG_OK
            return TORQUE
        return NONE

    def torque_kept(self) -> tuple[float, ...]:
        """After OFF or a node's fault: the torques of the nodes still enabled (applied again at once)."""
        self.tau = self.joint_torques()
        return self.tau

    def synced_at(self, w: float) -> None:
        """World clock: the SYNC just handled is at world `w` (re-anchored on the grid): the SYNC watch from it."""
        for n in self.nodes:
            if n.nmt == co.NMT_OPERATIONAL:
                n.last_sync = w

    def watchdog_due(self) -> float:
        due = math.inf
        for n in self.nodes:  # (a loop, not min() over a generator: this runs on every wake-up, several a period)
            d = n.watch_due()
            if d < due:
                due = d
        return due

    def check_watchdog(self, w: float, started: bool) -> bool:  # noqa: ARG002
        """The nodes' heartbeats and watches (SYNC loss, the master's heartbeat); True if one faulted now."""
        tripped = self.injector is not None and self.injector.poll()
        for n in self.nodes:
            if n.check(w):
                tripped = True
        if tripped:
            self.c.watchdog_trips += 1
            self.watchdog = codec.WATCHDOG_TRIPPED
            self.tau = self.joint_torques()
        return tripped

    def send_sample(self, c1: int, c2: int, index: int) -> None:
        """Latch a sample as position actual; realtime: it is the pending SYNC's, so TPDO1 goes out now."""
        self.send_counts((c1, c2), index)

    def send_counts(self, counts: tuple[int, ...], index: int, dq: tuple[float, ...] = ()) -> None:  # noqa: ARG002
        """send_sample for N joints: one count per node, in joint order (TPDO1 carries no velocity: dq unused)."""
        k = self.incr_per_count
        for j, n in enumerate(self.nodes):
            n.position = round(counts[j] * k[j])
        self.c.encoder_sent += 1
        self.answer_sync()

    def answer_sync(self) -> None:
        """TPDO1 of every node that has a SYNC pending (lockstep and tests: at once, with the latched position)."""
        for n in self.nodes:
            n.answer_sync()

    def send_status(self) -> None:
        for n in self.nodes:
            n.send(co.HEARTBEAT_BASE + n.id, bytes((n.nmt,)))
            self.c.heartbeat_sent += 1
        self.c.status_sent += 1

    # --- lockstep ----------------------------------------------------------------------------
    def lockstep_armed(self, msg: Any) -> bool:
        if msg is not None and self.handle(msg, 0.0) == -2:
            self.answer_sync()
        armed = all(self.enabled())  # lockstep pairs the nodes' RPDO1s: every node must be enabled
        if armed:
            self.host.event("every node OPERATION ENABLED in CST: lockstep starts")
        return armed

    def lockstep_frame(self, msg: Any, k: int) -> tuple[float, ...] | None:
        j = self.handle(msg, k * self.host.period)
        if j == -2:
            self.answer_sync()
        return paired_torques(self, j)

    def lockstep_done(self) -> bool:
        return False

    def set_injections(self, specs: list) -> None:
        self.injector = Cia402Injector(specs, self.nodes, self.host.event)
        self.host.drive_injector = self.injector  # started with the plant, like the other emulator injections

    @property
    def injected(self) -> dict[str, int]:
        """Frames or events each cia-* injection made (the PDOs as the nodes truncated them)."""
        out = dict(self.injector.counts) if self.injector else {}
        for kind, key in (("cia-tpdo-short", "tpdo_short_sent"), ("cia-rpdo-short", "rpdo_short_taken")):
            if kind in out:
                out[kind] = sum(n.counts[key] for n in self.nodes)
        return out

    def report(self) -> dict:
        return {"watchdog_final": self.watchdog,
                "nodes": [{"node_id": n.id, "nmt": co.NMT_NAMES.get(n.nmt, str(n.nmt)),
                           "state": co.STATE_NAMES[n.state], "error_code": n.error_code, **n.counts}
                          for n in self.nodes]}
