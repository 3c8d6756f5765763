"""Two emulated ODrive axes (CAN Simple 0.6.x, one per joint) around the emulator's one plant: the
odrive-cansimple profile of plant_emulator.drive_profiles (the same surface as BsmHilDrive), the axis itself
in plant_emulator.odrive_axis. Beyond what the project's controller uses (torque control), the axes take what
ODrive's own example clients send (ODriveResources examples/can_simple.py, can_enumerate.py; docs/deploy.md):
Set_Input_Vel / Set_Input_Pos under the drive's velocity and position loop (realtime only), and Address
discovery and re-addressing by serial number on the broadcast id.
"""

from __future__ import annotations

import math
import time
from typing import Any

from can_dbc import codec
from can_dbc import odrive as od
from plant_emulator.drive_host import NONE, OFF, TORQUE, DriveHost, DriveState, paired_torques
from plant_emulator.odrive_axis import OdriveAxis

# odrive-cansimple: what the emulated axes answer to an RTR, and what they say about themselves
RTR_ANSWERED = (od.GET_VERSION, od.HEARTBEAT, od.GET_ERROR, od.ADDRESS, od.GET_ENCODER_ESTIMATES, od.GET_TORQUES,
                od.GET_BUS_VOLTAGE_CURRENT)
EMULATED_SERIAL = 0x3E_0000_0000     # made up: axis j answers EMULATED_SERIAL + j
EMULATED_VERSION = (2, (4, 4, 58), (0, 6, 10), 0)  # protocol 2, hw 4.4.58 (ODrive Pro), fw 0.6.10 (emulated)
EMULATED_BUS_VOLTAGE = 24.0          # V
AXIS_COMMANDS = (od.ESTOP, od.SET_AXIS_STATE, od.SET_CONTROLLER_MODE, od.SET_INPUT_TORQUE, od.SET_INPUT_VEL,
                 od.SET_INPUT_POS, od.CLEAR_ERRORS, od.SET_ABSOLUTE_POSITION, od.ADDRESS)


class OdriveDrive(DriveState):
    """Two emulated ODrive axes (CAN Simple 0.6.x, one per joint) around the same plant.

    Per axis: Heartbeat at `bus.heartbeat_hz` (and on every state change), Get_Encoder_Estimates every control
    period (encoder_msg_rate_ms = 1 at 1 kHz) as f32 rev = direction * gear_ratio * counts / encoder_cpr, and
    the axis state machine of plant_emulator.odrive_axis (closed loop, errors, watchdog). Joint torque =
    direction * gear_ratio * motor torque. Lockstep: the axes are brought up by the controller's start-up
    sequence; then each time a Set_Input_Torque has arrived for BOTH axes the plant advances one period. No
    watchdog in lockstep (it has no time). The plant is held at its initial state until the first non-zero
    torque of an axis in closed loop (each axis is a drive of its own: one alone moves its joint); its t = 0 is
    the instant the newest sample sent by then describes.
    """

    def __init__(self, host: DriveHost) -> None:
        sc = host.sc
        b = sc.bus
        self.host, self.c = host, host.c
        self.watchdog_s = b.watchdog_s
        self.status_every_s = 1.0 / b.heartbeat_hz
        self.lockstep_status_every = max(1, int(round(sc.controller.rate_hz / b.heartbeat_hz)))
        # serial numbers: made up, distinct per axis (Address discovery answers them)
        self.axes = tuple(OdriveAxis(n, b.watchdog_s, serial_number=EMULATED_SERIAL + j)
                          for j, n in enumerate(b.node_ids))
        n = len(b.node_ids)  # one axis per joint: two (the two-link bus), or N (hil_contracts.arm_bus)
        self.rev_per_count = tuple(b.direction[j] * b.gear_ratio[j] / sc.sensors.encoder_cpr for j in range(n))
        self.joint_per_motor = tuple(b.direction[j] * b.gear_ratio[j] for j in range(n))
        self.rev_per_rad = tuple(b.direction[j] * b.gear_ratio[j] / od.TWO_PI for j in range(n))
        self._last_est = [od.encode_encoder_estimates(0.0, 0.0)] * n
        self._last_motor: list[tuple[float, float]] = [(0.0, 0.0)] * n  # (pos rev, vel rev/s) of the last sent
        self._last_counts = [0] * n
        self.refilter: Any = None  # set by the process: re-applies the bus' kernel filter after re-addressing
        self._build_ids()
        super().__init__(n)

    def _build_ids(self) -> None:
        """The ids of the axes' current node ids (again after an Address frame moved one)."""
        nodes = [ax.node_id for ax in self.axes]
        self._axis_of: dict[int, tuple[int, int]] = {}
        for j, n in enumerate(nodes):
            for cmd in AXIS_COMMANDS:
                self._axis_of[od.arb_id(n, cmd)] = (j, cmd)
        self._enc_ids = tuple(od.arb_id(n, od.GET_ENCODER_ESTIMATES) for n in nodes)
        self._hb_ids = tuple(od.arb_id(n, od.HEARTBEAT) for n in nodes)
        self._own = frozenset(self._enc_ids + self._hb_ids)
        # RTR answered like a drive: on these ids (cyclic Heartbeat / estimates too: on udp-netns those are the
        # emulator's own ids, dropped in the kernel, so an RTR on them is answered on SocketCAN / virtual buses)
        self._rtr_of = {od.arb_id(n, cmd): (j, cmd) for j, n in enumerate(nodes) for cmd in RTR_ANSWERED}
        self.OWN_IDS = tuple(self._own)
        self.RX_IDS = (*self._axis_of, *(i for i in self._rtr_of if i not in self._own),
                       *(od.arb_id(od.BROADCAST_NODE_ID, c) for c in (od.ADDRESS, od.CLEAR_ERRORS)),
                       codec.ENABLE_ID, codec.ESTOP_ID)

    def _address(self, data: bytes) -> None:
        """An Address data frame (broadcast or to a node): the axis with that serial number takes the node id,
        one that held it and has another serial number becomes unaddressed (ODrive's 0.6.10 DBC)."""
        a = od.decode_address(data)
        if a is None:
            self.c.unknown_id += 1
            return
        changed = False
        for ax in self.axes:
            text = ax.on_address(*a)
            if text is not None:
                self.host.event(text)
                changed = True
        self.c.axis_commands += 1
        if changed:
            self._build_ids()
            if self.refilter is not None:
                self.refilter()

    def period_control(self, dt: float) -> bool:
        """The axes' own velocity / position loop for this sample, on the estimates just sent; True when it is
        to be applied from this sample on (`tau`). Before the plant has started only a velocity or position
        setpoint starts it: an axis that merely holds its position in closed loop (POSITION_CONTROL, ODrive's
        power-on mode, for the few samples between our controller's Set_Axis_State and Set_Controller_Mode
        TORQUE) leaves the held plant, and its t = 0, to the first torque command, as before."""
        active = False
        for j, ax in enumerate(self.axes):
            if ax.cascade:
                ax.control_torque(*self._last_motor[j], dt)
                active = True
        if not active or not (self.host.started or any(ax.setpoint_seen for ax in self.axes)):
            return False
        self.tau = self.joint_torques()
        return True

    def joint_torques(self) -> tuple[float, ...]:
        k = self.joint_per_motor
        return tuple(ax.torque() * k[j] for j, ax in enumerate(self.axes))

    def both_closed_loop(self) -> bool:
        """Every axis (both of a two-link arm) in closed loop."""
        return all(ax.closed_loop for ax in self.axes)

    def handle(self, msg: Any, now: float) -> int:
        """Apply one frame to its axis; returns the axis index of a Set_Input_Torque, else -1."""
        if msg.is_error_frame or msg.is_extended_id:
            self.c.unknown_id += 1
            return -1
        if msg.is_remote_frame or (len(msg.data) == 0 and msg.arbitration_id in self._rtr_of):
            # an RTR, or a request as an empty data frame (ODriveResources' can_restore_config.py asks
            # Get_Version so; ODrive's DBC on Address: "RTR=1 (or empty payload)")
            self._remote(msg.arbitration_id)
            return -1
        hit = self._axis_of.get(msg.arbitration_id)
        if (hit is not None and hit[1] == od.ADDRESS) or msg.arbitration_id == od.arb_id(od.BROADCAST_NODE_ID,
                                                                                       od.ADDRESS):
            self._address(bytes(msg.data))
            return -1
        if hit is None and msg.arbitration_id == od.arb_id(od.BROADCAST_NODE_ID, od.CLEAR_ERRORS):
            for ax in self.axes:
                text = ax.on_frame(od.CLEAR_ERRORS, bytes(msg.data), now)
                if text is not None:
                    self.host.event(text + " (broadcast)")
            self.c.axis_commands += 1
            return -1
        if hit is None:
            if msg.arbitration_id in self._own or msg.arbitration_id in (codec.ENABLE_ID, codec.ESTOP_ID):
                self.c.ignored += 1  # own frames, and the operator's frames to the controller
            else:
                self.c.unknown_id += 1
            return -1
        j, cmd = hit
        ax = self.axes[j]
        before = (ax.state, ax.error)
        text = ax.on_frame(cmd, bytes(msg.data), now)
        if text is not None:
            self.host.event(text)
        if ax.absolute_position_request is not None:
            # the estimate sent next reads the requested position here (the counts stay the plant's)
            ax.pos_offset = ax.absolute_position_request - self._last_counts[j] * self.rev_per_count[j]
            ax.absolute_position_request = None
        if cmd == od.SET_INPUT_TORQUE:
            return j
        self.c.axis_commands += 1
        if cmd == od.ESTOP:
            self.c.estop += 1
        if (ax.state, ax.error) != before:
            self.send_status()  # a state change is reported at once, as the drive's heartbeat would soon
        return -1

    def _remote(self, fid: int) -> None:
        """An RTR: answered on the same id with the message's data, as a drive does."""
        node, cmd = od.split_id(fid)
        if node == od.BROADCAST_NODE_ID and cmd == od.ADDRESS:
            for ax in self.axes:  # discovery: every drive answers with its node id and serial number
                self.host.send(od.arb_id(ax.node_id, od.ADDRESS), ax.address())
            self.c.axis_commands += 1
            return
        hit = self._rtr_of.get(fid)
        if hit is None:
            self.c.unknown_id += 1
            return
        j, cmd = hit
        ax = self.axes[j]
        if cmd == od.HEARTBEAT:
            data = ax.heartbeat()
        elif cmd == od.GET_ENCODER_ESTIMATES:
            data = self._last_est[j]
        elif cmd == od.GET_ERROR:
            data = ax.get_error()
        elif cmd == od.ADDRESS:
            data = ax.address()
        elif cmd == od.GET_VERSION:
            data = od.encode_version(*EMULATED_VERSION)
        elif cmd == od.GET_TORQUES:
            data = od.encode_pair_f32(ax.torque_setpoint if ax.closed_loop else 0.0, ax.torque())
        else:  # GET_BUS_VOLTAGE_CURRENT: no electrical model, a fixed bus voltage and no current
            data = od.encode_pair_f32(EMULATED_BUS_VOLTAGE, 0.0)
        self.host.send(fid, data)
        self.c.axis_commands += 1

    def frame(self, msg: Any, w: float, now: float) -> int:  # noqa: ARG002
        """Each axis is an independent drive: its Set_Input_Torque acts on its own joint as soon as that axis is
        in closed loop, whatever the other does; an axis leaving closed loop takes its own torque off at once
        (OFF), the other keeps its own (`torque_kept`)."""
        hit = self._axis_of.get(msg.arbitration_id)
        if hit is not None and hit[1] == od.SET_INPUT_TORQUE:
            # (two a period: a torque command changes only its own axis' state, so only that axis is compared)
            ax = self.axes[hit[0]]
            was_on = ax.closed_loop
            j = self.handle(msg, w)
            if was_on and not ax.closed_loop:
                self.tau = self.joint_torques()
                return OFF
        else:
            was = [ax.closed_loop for ax in self.axes]
            j = self.handle(msg, w)
            if any(on and not ax.closed_loop for on, ax in zip(was, self.axes, strict=True)):
                self.tau = self.joint_torques()
                return OFF  # disarmed (IDLE / Estop): its torque off now
        if j >= 0 and self.axes[j].closed_loop:
            self.tau = self.joint_torques()
            self.start_ok = any(self.tau)
            self.ref_instant = self.host.last_sent_world
            if not any(ax.closed_loop for ax in self.axes[j + 1:]):  # the last armed axis': counted once a cycle
                self.c.torque_ok += 1
            if self.watchdog != codec.WATCHDOG_OK and self.both_closed_loop():
                self.watchdog = codec.WATCHDOG_OK
            return TORQUE
        return NONE

    def torque_kept(self) -> tuple[float, ...]:
        """After OFF or an axis' watchdog: the torques of the axes still in closed loop (applied again at once)."""
        self.tau = self.joint_torques()
        return self.tau

    def watchdog_due(self) -> float:
        due = math.inf
        for ax in self.axes:
            if ax.closed_loop:
                due = min(due, ax.last_feed + ax.watchdog_s + 1e-6)
        return due

    def check_watchdog(self, w: float, started: bool) -> bool:  # noqa: ARG002
        """Each axis' watchdog; True if one tripped now."""
        tripped = False
        for ax in self.axes:
            text = ax.check_watchdog(w)
            if text is not None:
                self.host.event(text)
                self.c.watchdog_trips += 1
                self.watchdog = codec.WATCHDOG_TRIPPED
                tripped = True
        if tripped:
            self.send_status()
            self.tau = self.joint_torques()
        return tripped

    def send_sample(self, c1: int, c2: int, index: int) -> None:
        p = self.host.plant
        self.send_counts((c1, c2), index, (p.da, p.db))

    def send_counts(self, counts: tuple[int, ...], index: int, dq: tuple[float, ...]) -> None:  # noqa: ARG002
        """send_sample for N joints: each axis' Get_Encoder_Estimates from its joint's counts and velocity."""
        r, v = self.rev_per_count, self.rev_per_rad
        send = self.host.send
        for j, ax in enumerate(self.axes):
            c = self._last_counts[j] = counts[j]
            m = self._last_motor[j] = (c * r[j] + ax.pos_offset, dq[j] * v[j])
            e = self._last_est[j] = od.encode_encoder_estimates(*m)
            send(self._enc_ids[j], e)
        self.c.encoder_sent += len(self.axes)  # frames, as the controller counts them

    def send_status(self) -> None:
        for j, ax in enumerate(self.axes):
            self.host.send(self._hb_ids[j], ax.heartbeat())
            self.c.heartbeat_sent += 1
        self.c.status_sent += 1

    def lockstep_armed(self, msg: Any) -> bool:
        if msg is not None:
            self.handle(msg, time.monotonic())
        armed = self.both_closed_loop() and all(a.control_mode == od.CONTROL_MODE_TORQUE for a in self.axes)
        if armed:
            self.host.event("every axis in CLOSED_LOOP_CONTROL, torque control: lockstep starts")
        return armed

    def lockstep_frame(self, msg: Any, k: int) -> tuple[float, ...] | None:  # noqa: ARG002
        j = self.handle(msg, time.monotonic())
        if j >= 0 and not self.axes[j].closed_loop:
            self.c.torque_disabled += 1
            return None
        return paired_torques(self, j)

    def lockstep_done(self) -> bool:
        return False

    def report(self) -> dict:
        return {"watchdog_final": self.watchdog,
                "axes": [{"node_id": a.node_id, "state": a.state, "error": a.error, "watchdog_trips": a.trips}
                         for a in self.axes]}
