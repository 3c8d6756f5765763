"""Drive profiles: the hardware interface between the Firmware state machine and one bus protocol.

Modelled on python-can's BusABC plugins and ros2_control's hardware interface: the control core
(firmware_py.core.controller) and the Firmware state machine (firmware_py.runtime) are the same for
every profile; only the small `*BusIO` class that turns frames into a "fresh sample" and torques
into frames changes. Every profile offers the same surface to the Firmware:

    handle(msg) / drain()            read(): classify frames, count each once (runtime.Counters)
    fresh, sample_index, last_counter, rx_time
                                     a new complete sample since the last tick, its index, its
                                     u8 label (the torque echo), and the receive time of its
                                     OLDEST part (so the age check covers every part)
    q()                              the joint angles [rad] of that sample
    enable_request, enable_wanted, estop
                                     the operator's commands (the project's Enable/E-stop frames)
    ready                            the drive can take torque (closed loop confirmed)
    service(state) -> str | None     drive management once per tick; a reason string means FAULT
    send_torque(), send_status()     write()

Profiles:
    bsm-hil            the project's own DBC (runtime.BusIO; CRC + counters, bit-identical lockstep)
    odrive-cansimple   ODrive CAN Simple, firmware 0.6.x (OdriveBusIO below; docs/deploy.md)
"""

from __future__ import annotations

import time
from typing import Any

import can

from can_dbc import codec
from can_dbc import odrive as od
from can_dbc.transport import fast_sender
from firmware_py.bus_io import Counters, node_list, publish_axis_pair
from firmware_py.operator_frames import handle_operator_frame

FAULT_DRIVE = codec.FAULT_DRIVE  # CtrlStatus.FaultBits: the drive left closed loop, reported an error or never came up

# Firmware states (mirrors of codec's, kept here so this module does not import runtime)
_WAITING, _ENABLED = codec.STATE_WAITING_ENCODER, codec.STATE_ENABLED

_ENC, _HB, _OWN, _ERR = 0, 1, 2, 3


def _no_event(text: str) -> None:
    """The event log of a drive IO made without one."""


class OdriveBusIO:
    """ODrive axes (one per joint: two of a two-link arm, N of an N-joint one) over CAN Simple 0.6.x.

    A tick's fresh sample needs a Get_Encoder_Estimates frame from EVERY axis newer than the last
    complete pair. There is no CRC or counter: freshness is the frames' receive times (the
    Firmware's max_age check on the older of the two) and the heartbeats; replays and corruption
    that passes the CAN CRC cannot be detected (docs/deploy.md).

    Start-up (on the operator's Enable) as ODrive's integrations do it: [Set_Absolute_Position, optional] ->
    Clear_Errors ->
    Set_Axis_State CLOSED_LOOP_CONTROL -> Set_Controller_Mode TORQUE/PASSTHROUGH on each axis;
    `ready` once a heartbeat received after that shows CLOSED_LOOP_CONTROL with no error on both.
    Shut-down (Disable, FAULT, E-stop): zero torque -> IDLE (E-stop: the drives' Estop first).
    A fault seen in the heartbeats asks Get_Error (RTR 0x003) of the axes concerned; the answer (active
    errors, disarm reason) goes to the event log. Every frame sent has the DLC of ODrive's DBC.
    """

    resynced = False  # no sample counter in CAN Simple: never a counter resync
    has_counter = False  # a lost pair shows only in the receive times (the wall clock's strict reading)
    count_pairs = False  # world clock in emulation: the n-th pair is sample n (use_world_clock)
    burst_s = 0.0        # world clock: a pair completed sooner than this after the last one came in a burst
    bursting = 0         # consecutive pairs that came in a burst (delayed in transport, not paused)
    lockstep = False     # set by the N-joint node in lockstep (firmware_py.arm_drive_node); nothing here reads it

    def __init__(self, bus: Any, counters: Counters, cfg: Any, event: Any = None,
                 dry_run: bool = False, period_s: float | None = None,
                 absolute_position: Any = None) -> None:
        # (compiled, an annotation is a runtime check: the bus (a can.BusABC or the dry run's ListenOnlyBus), the
        # frames (a can.Message or the reader's Frame) and the callbacks are Any where they cross)
        self.bus: Any = bus
        # optional start-up step: Set_Absolute_Position to these joint angles [rad] (None: not sent); the
        # scenario's bus.absolute_position_rad unless given here
        self.absolute_position: Any = (absolute_position if absolute_position is not None
                                       else getattr(cfg, "absolute_position_rad", None))
        # the process binds a faster reader of the same bus (can_dbc.transport.fast_receiver)
        self.recv: Any = bus.recv
        # the project's udp bus: its datagram without can.Message, from a non-blocking duplicate of its socket (no
        # poll() before each send); any other bus: its send
        self.send_frame: Any = fast_sender(bus, timeout=0.0005)
        self.period_s: float | None = period_s  # the estimates' period: indexes a pair by its receive time
        self.c = counters
        self.cfg: Any = cfg
        self.nodes = tuple(int(n) for n in cfg.node_ids)
        self.event: Any = event or _no_event
        self.dry_run = dry_run
        na = self.n_axes = len(self.nodes)
        self.rad_per_rev = tuple(od.TWO_PI * cfg.direction[j] / cfg.gear_ratio[j] for j in range(na))
        self.motor_per_joint_nm = tuple(cfg.direction[j] / cfg.gear_ratio[j] for j in range(na))
        self._dispatch: dict[int, tuple[int, int]] = {}
        for j, n in enumerate(self.nodes):
            self._dispatch[od.arb_id(n, od.GET_ENCODER_ESTIMATES)] = (_ENC, j)
            self._dispatch[od.arb_id(n, od.HEARTBEAT)] = (_HB, j)
            self._dispatch[od.arb_id(n, od.GET_ERROR)] = (_ERR, j)  # the answer to our RTR after a fault
            for cmd in (od.ESTOP, od.SET_AXIS_STATE, od.SET_CONTROLLER_MODE, od.SET_INPUT_TORQUE, od.CLEAR_ERRORS,
                        od.SET_ABSOLUTE_POSITION):
                self._dispatch[od.arb_id(n, cmd)] = (_OWN, j)
        self._torque_id = tuple(od.arb_id(n, od.SET_INPUT_TORQUE) for n in self.nodes)
        self.OWN_IDS = tuple(fid for fid, (kind, _) in self._dispatch.items() if kind == _OWN)
        self.RX_IDS = (*(fid for fid, (kind, _) in self._dispatch.items() if kind != _OWN), codec.ENABLE_ID,
                       codec.ESTOP_ID)
        self._pos = [0.0] * na
        self._t = [0.0] * na
        self._new = [False] * na
        self.positions = (0.0,) * na
        self.hb_state = [od.AXIS_STATE_UNDEFINED] * na
        self.hb_error = [0] * na
        self.hb_result = [od.PROCEDURE_RESULT_SUCCESS] * na
        self.get_error: list[tuple[int, int] | None] = [None] * na  # (Active_Errors, Disarm_Reason) answered
        self._error_asked = [False] * na
        self._hb_since_start = [False] * na
        # the same surface as runtime.BusIO
        self.last_counter = -1
        self.sample_index = -1
        self.fresh = False
        self.rx_time = 0.0
        self.enable_request = -1
        self.enable_wanted = dry_run    # a dry run runs the law from the first sample, commanding nothing
        self.estop = False
        self.ready = dry_run
        self.started = False
        self._start_mono = 0.0
        self.last_torque = (0.0,) * na   # motor-side N.m of the last Set_Input_Torque set (sent or, dry, not)

    def use_world_clock(self) -> None:
        """The emulator on the world clock skips no sample (its own or the host's stall pauses the world), so a
        pair's index is its count: a silence is a pause, never a loss. A real drive keeps its own time, so the
        launcher never asks this of `--drive external` (docs/hil.md)."""
        self.has_counter = True
        self.count_pairs = True

    # --- read() ------------------------------------------------------------------------------
    def handle(self, msg: Any) -> None:
        """Classify one received frame; never raises."""
        fid = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            if msg.is_remote_frame and fid in self._dispatch:
                self.c.own_or_ignored += 1  # our own Get_Error request (udp multicast loops it back)
            else:
                self.c.unknown_id += 1
            return
        hit = self._dispatch.get(fid)
        if hit is not None:
            kind, j = hit
            if kind == _ENC:
                self._encoder(j, msg)
            elif kind == _HB:
                hb = od.decode_heartbeat(msg.data)
                if hb is None:
                    self.c.unknown_id += 1
                    return
                self.c.heartbeat += 1
                self.hb_error[j], self.hb_state[j], self.hb_result[j] = hb[0], hb[1], hb[2]
                self._hb_since_start[j] = True
            elif kind == _ERR:
                self._get_error(j, msg)
            else:
                self.c.own_or_ignored += 1
            return
        # the operator's commands (node ids 0 and 1, whose ids would collide, are refused in config)
        if not handle_operator_frame(self, msg):
            self.c.unknown_id += 1

    def _get_error(self, j: int, msg: Any) -> None:
        ans = od.decode_get_error(msg.data)
        if ans is None:
            self.c.unknown_id += 1
            return
        self.c.drive_status += 1
        asked = self._error_asked[j]  # a cyclic Get_Error (error_msg_rate_ms) is kept, logged only when asked
        self.get_error[j] = ans
        self._error_asked[j] = False
        if asked:
            active = ",".join(od.error_names(ans[0])) or "none"
            reason = ",".join(od.error_names(ans[1])) or "none"
            self.event(f"odrive: node {self.nodes[j]} Get_Error: active errors {active}; disarm reason {reason}")

    def ask_errors(self, axes: tuple[int, ...] | None = None) -> None:
        """RTR Get_Error (0x003) to these axes; the answers go to the event log (handle())."""
        for j in range(self.n_axes) if axes is None else axes:
            fid, dlc = od.remote(self.nodes[j], od.GET_ERROR)
            self._error_asked[j] = True
            try:
                self.bus.send(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=dlc, is_extended_id=False),
                              timeout=0.0005)
            except can.CanError:
                self.c.send_errors += 1

    def _encoder(self, j: int, msg: Any) -> None:
        est = od.decode_encoder_estimates(msg.data)
        if est is None:
            self.c.encoder_bad_length += 1
            return
        if self._new[j]:
            self.c.encoder_superseded += 1  # this axis twice before the other: only the newest is used
        self.c.encoder_ok += 1
        self._pos[j] = est[0]
        self._t[j] = msg.timestamp
        self._new[j] = True
        if all(self._new):
            publish_axis_pair(self)

    def drain(self) -> None:
        recv = self.recv
        while (msg := recv(0.0)) is not None:
            self.handle(msg)

    def q(self) -> tuple[float, ...]:
        p, r = self.positions, self.rad_per_rev
        if self.n_axes == 2:
            return p[0] * r[0], p[1] * r[1]
        return tuple(p[j] * r[j] for j in range(self.n_axes))

    # --- drive management ----------------------------------------------------------------------
    def service(self, state: int) -> str | None:
        """Start-up / shut-down / health of the axes; a returned reason faults the Firmware."""
        if self.dry_run:
            return None
        want = self.enable_wanted and state in (_WAITING, _ENABLED) and not self.estop
        if want and not self.started:
            self._startup()
        elif not want and self.started:
            self._shutdown("e-stop" if self.estop else ("fault" if state not in (_WAITING, _ENABLED) else "disable"))
            return None
        if not self.started:
            return None
        if not self.ready:
            if all(self._hb_since_start[j] and self.hb_state[j] == od.AXIS_STATE_CLOSED_LOOP_CONTROL
                   and self.hb_error[j] == 0 for j in range(self.n_axes)):
                self.ready = True
                self.event(f"odrive: heartbeats show CLOSED_LOOP_CONTROL on nodes {node_list(self.nodes)}")
            elif time.monotonic() - self._start_mono > self.cfg.startup_timeout_s:
                return self._why_not(f"not in closed loop {self.cfg.startup_timeout_s:g} s after start-up")
            return None
        for j in range(self.n_axes):
            if self.hb_state[j] != od.AXIS_STATE_CLOSED_LOOP_CONTROL or self.hb_error[j]:
                return self._why_not("left closed loop")
        return None

    def _why_not(self, what: str) -> str:
        """The fault's reason from the heartbeats; Get_Error is asked of every axis not in closed loop or in
        error (its answer, with the disarm reason, follows in the event log)."""
        parts = []
        bad = []
        for j, n in enumerate(self.nodes):
            name = od.name_of(od.AXIS_STATE_NAMES, self.hb_state[j])
            err = ",".join(od.error_names(self.hb_error[j])) or "no error"
            res = self.hb_result[j]
            quiet = (od.PROCEDURE_RESULT_SUCCESS, od.PROCEDURE_RESULT_BUSY)
            tail = "" if res in quiet else f", procedure {od.name_of(od.PROCEDURE_RESULT_NAMES, res)}"
            parts.append(f"node {n} {name} ({err}{tail})")
            if self.hb_state[j] != od.AXIS_STATE_CLOSED_LOOP_CONTROL or self.hb_error[j]:
                bad.append(j)
        if bad:
            self.ask_errors(tuple(bad))
        if self.n_axes > 2 and bad:  # N axes: the ones at fault, by node (the full list would not read as one line)
            parts = [parts[j] for j in bad]
        return f"odrive: {what}: " + "; ".join(parts)

    def _startup(self) -> None:
        self._hb_since_start = [False] * self.n_axes
        self.ready = False
        if self.absolute_position is not None:
            # optional: tell each axis where it is (Set_Absolute_Position), before closing the loop
            for j, n in enumerate(self.nodes):
                rev = self.absolute_position[j] / self.rad_per_rev[j]
                self._send(od.arb_id(n, od.SET_ABSOLUTE_POSITION), od.encode_set_absolute_position(rev))
        for n in self.nodes:
            self._send(od.arb_id(n, od.CLEAR_ERRORS), od.encode_clear_errors(0))
        for n in self.nodes:
            self._send(od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL))
        for n in self.nodes:
            self._send(od.arb_id(n, od.SET_CONTROLLER_MODE),
                       od.encode_set_controller_mode(od.CONTROL_MODE_TORQUE, od.INPUT_MODE_PASSTHROUGH))
        self.started = True
        self._start_mono = time.monotonic()
        self.event(f"odrive: start-up sent to nodes {', '.join(map(str, self.nodes))}: Clear_Errors -> "
                   "Set_Axis_State CLOSED_LOOP_CONTROL -> Set_Controller_Mode TORQUE/PASSTHROUGH")

    def _shutdown(self, why: str) -> None:
        if why == "e-stop":
            for n in self.nodes:
                self._send(od.arb_id(n, od.ESTOP), od.encode_estop())
        for j in range(self.n_axes):
            self._send(self._torque_id[j], od.encode_set_input_torque(0.0))
        for n in self.nodes:
            self._send(od.arb_id(n, od.SET_AXIS_STATE), od.encode_set_axis_state(od.AXIS_STATE_IDLE))
        self.started = False
        self.ready = False
        self.event(f"odrive: shut-down ({why}): {'Estop -> ' if why == 'e-stop' else ''}zero torque -> "
                   f"Set_Axis_State IDLE on nodes {', '.join(map(str, self.nodes))}")

    # --- write() -------------------------------------------------------------------------------
    def send_torque(self, tau1: float, tau2: float, echo: int, enabled: bool) -> None:  # noqa: ARG002
        """One Set_Input_Torque per axis (motor side, N.m); nothing while the drives were not started."""
        if not enabled and not self.started and not self.dry_run:
            return
        k = self.motor_per_joint_nm
        m1, m2 = tau1 * k[0], tau2 * k[1]
        self._send(self._torque_id[0], od.encode_set_input_torque(m1))
        self._send(self._torque_id[1], od.encode_set_input_torque(m2))
        self.last_torque = (m1, m2)
        self.c.torque_sent += 1

    def send_torques(self, tau: Any, enabled: bool) -> None:  # (Any: the N-joint node passes a list)
        """send_torque for N joints: one Set_Input_Torque per axis (motor side), zero when not enabled."""
        if not enabled and not self.started and not self.dry_run:
            return
        k = self.motor_per_joint_nm
        m = tuple(tau[j] * k[j] if enabled else 0.0 for j in range(self.n_axes))
        for j in range(self.n_axes):
            self._send(self._torque_id[j], od.encode_set_input_torque(m[j]))
        self.last_torque = m
        self.c.torque_sent += 1

    def send_status(self, state: int, fault_bits: int, overruns: int, missed: int) -> None:  # noqa: ARG002
        """No CtrlStatus on a drive bus: its id 0x180 is node 12's Get_Version there."""

    def _send(self, fid: int, data: bytes) -> None:
        try:
            self.send_frame(fid, data)
        except can.CanError:
            self.c.send_errors += 1


class ListenOnlyBus:
    """A dry run's bus: receives as the real one, never transmits (counts what it would have sent)."""

    def __init__(self, bus: Any) -> None:
        self._bus: Any = bus
        self.would_send = 0
        self.last: dict[int, bytes] = {}

    def recv(self, timeout: float | None = None) -> Any:
        return self._bus.recv(timeout)

    def send(self, msg: Any, timeout: float | None = None) -> None:  # noqa: ARG002
        self.would_send += 1
        self.last[msg.arbitration_id] = bytes(msg.data)

    def shutdown(self) -> None:
        self._bus.shutdown()
