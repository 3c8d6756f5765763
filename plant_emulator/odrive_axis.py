"""One emulated ODrive axis (CAN Simple, firmware 0.6.x): states, errors, watchdog, torque setpoint.

Clock-free: every call takes `now` (seconds on any monotonic clock), so the same object runs in
realtime, in lockstep and in unit tests. Modelled on the public behaviour of the drive:
- IDLE <-> CLOSED_LOOP_CONTROL on Set_Axis_State; a closed-loop request with an active error is
  refused (the axis stays IDLE, as ODrive does until Clear_Errors);
- any frame addressed to the axis feeds its watchdog; while armed (closed loop) a silence longer
  than `watchdog_s` sets WATCHDOG_TIMER_EXPIRED and disarms to IDLE (zero torque);
- Estop sets ESTOP_REQUESTED and disarms; Clear_Errors clears the error word;
- the torque setpoint acts only in closed loop with control mode TORQUE;
- Procedure_Result (heartbeat byte 5): BUSY while in closed loop, CANCELLED after a requested IDLE,
  DISARMED after an error disarmed it (the ProcedureResult names of ODrive's odrive_enums.h);
  Get_Error answers Active_Errors and Disarm_Reason (the error that disarmed the axis last);
- Set_Absolute_Position sets the position estimate's offset (the axis does not move);
- VELOCITY_CONTROL (Set_Input_Vel) and POSITION_CONTROL (Set_Input_Pos) as ODrive's cascade, once per
  control period via control_torque(): vel_des = pos_gain * (input_pos - pos) + vel_ff (position control
  only), clamped to +-vel_limit; torque = vel_gain * (vel_des - vel) + integrator + torque_ff, the integrator
  adding vel_integrator_gain * error * dt. Gains at ODrive's documented defaults (pos_gain 20 (rev/s)/rev,
  vel_gain 1/6 N.m/(rev/s), vel_integrator_gain 1/3 N.m/rev, vel_limit 2 rev/s: the defaults of ODrive's
  open firmware, Firmware/MotorControl/controller.hpp; assumed unchanged in 0.6). On entering closed loop
  the position setpoint is the position at that moment (the axis holds where it is, as ODrive does). The
  axis powers up in POSITION_CONTROL / PASSTHROUGH, ODrive's default configuration; a different configured
  mode (odrivetool) is Set_Controller_Mode here;
- Address: a data frame whose serial number matches (or is 0, the wildcard) gives the axis that node
  id; a mismatching serial on the axis' own node id makes it unaddressed (0x3F) (ODrive's 0.6.10 DBC).
"""

from __future__ import annotations

import math

from can_dbc import odrive as od


class OdriveAxis:
    __slots__ = ("node_id", "watchdog_s", "state", "error", "control_mode", "input_mode", "torque_setpoint",
                 "last_feed", "trips", "serial_number", "procedure_result", "disarm_reason", "pos_offset",
                 "absolute_position_request", "vel_setpoint", "torque_ff", "vel_gain", "vel_integrator_gain",
                 "vel_integrator", "pos_setpoint", "pos_gain", "vel_limit", "output_torque", "setpoint_seen")

    POS_GAIN_DEFAULT = 20.0                  # (rev/s) / rev
    VEL_GAIN_DEFAULT = 1.0 / 6.0             # N.m / (rev/s)
    VEL_INTEGRATOR_GAIN_DEFAULT = 2.0 / 6.0  # N.m / rev
    VEL_LIMIT_DEFAULT = 2.0                  # rev/s

    def __init__(self, node_id: int, watchdog_s: float, serial_number: int = 0) -> None:
        self.node_id = node_id
        self.serial_number = serial_number
        self.procedure_result = od.PROCEDURE_RESULT_SUCCESS
        self.disarm_reason = 0
        self.pos_offset = 0.0               # rev, added to the position estimate (Set_Absolute_Position)
        self.absolute_position_request: float | None = None  # rev; the owner turns it into pos_offset
        self.vel_setpoint = 0.0
        self.torque_ff = 0.0
        self.vel_gain = self.VEL_GAIN_DEFAULT
        self.vel_integrator_gain = self.VEL_INTEGRATOR_GAIN_DEFAULT
        self.vel_integrator = 0.0
        self.pos_setpoint: float | None = None  # rev; None: the position when control starts
        self.pos_gain = self.POS_GAIN_DEFAULT
        self.vel_limit = self.VEL_LIMIT_DEFAULT
        self.output_torque = 0.0                # N.m: the last control_torque() in velocity/position control
        self.setpoint_seen = False              # a Set_Input_Vel / Set_Input_Pos arrived (a client moves the axis)
        self.watchdog_s = watchdog_s
        self.state = od.AXIS_STATE_IDLE
        self.error = 0
        self.control_mode = 3         # POSITION_CONTROL: the drive's default until Set_Controller_Mode
        self.input_mode = od.INPUT_MODE_PASSTHROUGH
        self.torque_setpoint = 0.0
        self.last_feed = -math.inf
        self.trips = 0

    @property
    def closed_loop(self) -> bool:
        return self.state == od.AXIS_STATE_CLOSED_LOOP_CONTROL

    @property
    def cascade(self) -> bool:
        """In closed loop under the drive's own velocity or position loop (the owner calls control_torque)."""
        return self.closed_loop and self.control_mode in (od.CONTROL_MODE_VELOCITY, od.CONTROL_MODE_POSITION)

    def torque(self) -> float:
        """The torque the axis applies [N.m, motor side]."""
        if not self.closed_loop:
            return 0.0
        if self.control_mode == od.CONTROL_MODE_TORQUE:
            return self.torque_setpoint
        return self.output_torque if self.cascade else 0.0

    def control_torque(self, pos_estimate: float, vel_estimate: float, dt: float) -> float:
        """One period of the velocity / position loop [N.m]; the torque setpoint in TORQUE_CONTROL, zero when
        not in closed loop or in a mode not modelled (VOLTAGE_CONTROL)."""
        if not self.cascade:
            return self.torque()
        vel_des = self.vel_setpoint
        if self.control_mode == od.CONTROL_MODE_POSITION:
            if self.pos_setpoint is None:
                self.pos_setpoint = pos_estimate
            vel_des += self.pos_gain * (self.pos_setpoint - pos_estimate)
        vel_des = min(max(vel_des, -self.vel_limit), self.vel_limit)
        err = vel_des - vel_estimate
        self.output_torque = self.vel_gain * err + self.vel_integrator + self.torque_ff
        self.vel_integrator += self.vel_integrator_gain * err * dt
        return self.output_torque

    def on_address(self, node_id: int, serial_number: int) -> str | None:
        """An Address data frame (to this node or the broadcast id)."""
        if serial_number in (0, self.serial_number):
            if node_id != self.node_id:
                was, self.node_id = self.node_id, node_id
                return f"node {was}: Address -> node {node_id}"
            return None
        if node_id == self.node_id:
            self.node_id = od.BROADCAST_NODE_ID
            return f"node {node_id}: another drive took this node id: unaddressed"
        return None

    def _disarm(self, reason: int = 0) -> None:
        self.state = od.AXIS_STATE_IDLE
        self.torque_setpoint = 0.0
        self.vel_setpoint = 0.0
        self.vel_integrator = 0.0
        self.output_torque = 0.0
        if reason:
            self.disarm_reason = reason
            self.procedure_result = od.PROCEDURE_RESULT_DISARMED
        else:
            self.procedure_result = od.PROCEDURE_RESULT_CANCELLED

    def on_frame(self, cmd: int, data: bytes, now: float) -> str | None:
        """Apply one received command; returns a text for the event log on a state/error change."""
        self.last_feed = now
        if cmd == od.SET_INPUT_TORQUE:
            v = od.decode_set_input_torque(data)
            if v is not None and math.isfinite(v):
                self.torque_setpoint = v
            return None
        if cmd == od.SET_INPUT_VEL:
            pair = od.decode_pair_f32(data)
            if pair is not None and math.isfinite(pair[0]) and math.isfinite(pair[1]):
                self.vel_setpoint, self.torque_ff = pair
                self.setpoint_seen = True
            return None
        if cmd == od.SET_INPUT_POS:
            p = od.decode_set_input_pos(data)
            if p is not None and math.isfinite(p[0]):
                self.pos_setpoint, self.vel_setpoint, self.torque_ff = p
                self.setpoint_seen = True
            return None
        if cmd == od.SET_ABSOLUTE_POSITION:
            v = od.decode_f32(data)
            if v is not None and math.isfinite(v):
                self.absolute_position_request = v
                return f"node {self.node_id}: Set_Absolute_Position {v:.6g} rev"
            return None
        name = f"node {self.node_id}"
        if cmd == od.CLEAR_ERRORS:
            self.disarm_reason = 0  # clear_errors() clears active errors and the disarm reason
            if self.error:
                was = ",".join(od.error_names(self.error))
                self.error = 0
                return f"{name}: Clear_Errors ({was} cleared)"
            return None
        if cmd == od.SET_AXIS_STATE:
            want = od.decode_set_axis_state(data)
            if want == od.AXIS_STATE_CLOSED_LOOP_CONTROL and not self.closed_loop:
                if self.error:
                    return f"{name}: closed loop refused: error {','.join(od.error_names(self.error))} active"
                self.state = od.AXIS_STATE_CLOSED_LOOP_CONTROL
                self.torque_setpoint = 0.0
                self.vel_integrator = 0.0
                self.pos_setpoint = None  # hold the position it is at
                self.procedure_result = od.PROCEDURE_RESULT_BUSY
                return f"{name}: IDLE -> CLOSED_LOOP_CONTROL (requested)"
            if want == od.AXIS_STATE_IDLE and self.closed_loop:
                self._disarm()
                return f"{name}: CLOSED_LOOP_CONTROL -> IDLE (requested)"
            return None
        if cmd == od.SET_CONTROLLER_MODE:
            modes = od.decode_set_controller_mode(data)
            if modes is not None and modes != (self.control_mode, self.input_mode):
                self.control_mode, self.input_mode = modes
                return f"{name}: controller mode {modes[0]}, input mode {modes[1]}"
            return None
        if cmd == od.ESTOP:
            self.error |= od.ERROR_ESTOP_REQUESTED
            armed = self.closed_loop
            if armed:
                self._disarm(od.ERROR_ESTOP_REQUESTED)
            return f"{name}: Estop -> ESTOP_REQUESTED" + (", CLOSED_LOOP_CONTROL -> IDLE" if armed else "")
        return None

    def check_watchdog(self, now: float) -> str | None:
        if self.closed_loop and now - self.last_feed > self.watchdog_s:
            self.error |= od.ERROR_WATCHDOG_TIMER_EXPIRED
            self.trips += 1
            self._disarm(od.ERROR_WATCHDOG_TIMER_EXPIRED)
            return (f"node {self.node_id}: watchdog expired (no frame for {self.watchdog_s * 1e3:g} ms): "
                    "WATCHDOG_TIMER_EXPIRED, CLOSED_LOOP_CONTROL -> IDLE, torque zero")
        return None

    def heartbeat(self) -> bytes:
        # ODrive's DBC: Heartbeat Axis_Error = active_errors | disarm_reason
        return od.encode_heartbeat(self.error | self.disarm_reason, self.state, self.procedure_result, False)

    def get_error(self) -> bytes:
        return od.encode_get_error(self.error, self.disarm_reason)

    def address(self) -> bytes:
        return od.encode_address(self.node_id, self.serial_number)
