"""ODrive CAN Simple (firmware 0.6.x) codec, written from the vendor's public protocol description.

11-bit arbitration id = node_id << 5 | cmd_id; all fields little-endian. can_dbc/odrive_cansimple.dbc
describes node 0 (add node_id << 5 to every id for other nodes); tests/test_odrive.py proves these
`struct` codecs identical with cantools on it. Only the commands this project uses are here.

The heartbeat layout is the 0.6.x one (Axis_Error u32, Axis_State u8, Procedure_Result u8,
Trajectory_Done bit 48). 0.5.x sends Axis_Error, Axis_State, then motor/encoder/controller error
flags in bytes 5-7: do not point this profile at a 0.5.x drive.

There is no CRC (beyond the CAN frame's own) and no counter in this protocol: a receiver can only
judge freshness by the time a frame arrived and by the heartbeat. A replayed or a corrupted-but-
CRC-valid frame cannot be detected.
"""

from __future__ import annotations

import struct
from functools import cache
from pathlib import Path
from typing import Any

DBC_PATH = Path(__file__).parent / "odrive_cansimple.dbc"

# --- command ids (low 5 bits of the arbitration id) ----------------------------------------------
GET_VERSION = 0x000
HEARTBEAT = 0x001
ESTOP = 0x002
SET_AXIS_STATE = 0x007
GET_ENCODER_ESTIMATES = 0x009
SET_CONTROLLER_MODE = 0x00B
SET_INPUT_TORQUE = 0x00E
CLEAR_ERRORS = 0x018
CMD_MASK = 0x1F
NODE_ID_MAX = 0x3F  # 6 bits

# --- enums (0.6.x) -------------------------------------------------------------------------------
AXIS_STATE_UNDEFINED = 0
AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP_CONTROL = 8
AXIS_STATE_NAMES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
                    4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH", 7: "ENCODER_OFFSET_CALIBRATION",
                    8: "CLOSED_LOOP_CONTROL"}
CONTROL_MODE_TORQUE = 1
INPUT_MODE_PASSTHROUGH = 1

# ODriveError bits (0.6.x, the ones this project raises or reads)
ERROR_INITIALIZING = 0x1
ERROR_MISSING_INPUT = 0x40
ERROR_WATCHDOG_TIMER_EXPIRED = 0x0100_0000
ERROR_ESTOP_REQUESTED = 0x0200_0000
ERROR_NAMES = {ERROR_INITIALIZING: "INITIALIZING", ERROR_MISSING_INPUT: "MISSING_INPUT",
               ERROR_WATCHDOG_TIMER_EXPIRED: "WATCHDOG_TIMER_EXPIRED", ERROR_ESTOP_REQUESTED: "ESTOP_REQUESTED"}

TWO_PI = 6.283185307179586


def error_names(bits: int) -> list[str]:
    out = [name for bit, name in ERROR_NAMES.items() if bits & bit]
    rest = bits & ~sum(ERROR_NAMES)
    return out + ([f"0x{rest:08x}"] if rest else [])


def arb_id(node_id: int, cmd: int) -> int:
    return (node_id << 5) | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit id."""
    return arbitration_id >> 5, arbitration_id & CMD_MASK


@cache
def load_database() -> Any:
    import cantools

    return cantools.database.load_file(str(DBC_PATH))


_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_HEARTBEAT = struct.Struct("<IBBBx")


# --- encoders ------------------------------------------------------------------------------------
def encode_set_input_torque(torque_nm: float) -> bytes:
    """Set_Input_Torque: Input_Torque f32 [N.m], DLC 4."""
    return _F32.pack(torque_nm)


def encode_set_axis_state(state: int) -> bytes:
    """Set_Axis_State: Axis_Requested_State u32, DLC 4."""
    return _U32.pack(state)


def encode_set_controller_mode(control_mode: int, input_mode: int) -> bytes:
    """Set_Controller_Mode: Control_Mode u32, Input_Mode u32, DLC 8."""
    return _U32X2.pack(control_mode, input_mode)


def encode_clear_errors(identify: int = 0) -> bytes:
    """Clear_Errors: Identify u8 (0.6.x), DLC 1."""
    return bytes((identify & 0xFF,))


def encode_estop() -> bytes:
    """Estop: no payload."""
    return b""


def encode_encoder_estimates(pos_rev: float, vel_rev_s: float) -> bytes:
    """Get_Encoder_Estimates (drive -> host, cyclic): Pos_Estimate f32 [rev], Vel_Estimate f32 [rev/s]."""
    return _F32X2.pack(pos_rev, vel_rev_s)


def encode_heartbeat(axis_error: int, axis_state: int, procedure_result: int = 0,
                     trajectory_done: bool = False) -> bytes:
    """Heartbeat (0.6.x): Axis_Error u32, Axis_State u8, Procedure_Result u8, Trajectory_Done bit 48."""
    return _HEARTBEAT.pack(axis_error & 0xFFFF_FFFF, axis_state & 0xFF, procedure_result & 0xFF,
                           1 if trajectory_done else 0)


# --- decoders: None for a wrong length, never raise ----------------------------------------------
def decode_encoder_estimates(data: bytes | bytearray | memoryview) -> tuple[float, float] | None:
    return _F32X2.unpack_from(data) if len(data) == 8 else None


def decode_heartbeat(data: bytes | bytearray | memoryview) -> tuple[int, int, int, bool] | None:
    if len(data) != 8:
        return None
    err, state, result, flags = _HEARTBEAT.unpack_from(data)
    return err, state, result, bool(flags & 1)


def decode_set_input_torque(data: bytes | bytearray | memoryview) -> float | None:
    return _F32.unpack_from(data)[0] if len(data) >= 4 else None


def decode_set_axis_state(data: bytes | bytearray | memoryview) -> int | None:
    return _U32.unpack_from(data)[0] if len(data) >= 4 else None


def decode_set_controller_mode(data: bytes | bytearray | memoryview) -> tuple[int, int] | None:
    return _U32X2.unpack_from(data) if len(data) >= 8 else None
