"""An N-joint arm over drive nodes, one per joint (ODrive CAN Simple, CiA 402): its nodes' frames per joint, for the
/can/<Message> topics of the recording (and so the live view) and for the analysis (tools/analysis/arm_drive.py).

Why one module for both: a node's frame is a joint's position or torque only through the units of the recording's
"arm" record (node id, gear, sense; CiA 402 increments and rated torque: tools/recording/arm_decoder.arm_metadata),
and the recording's topics and the analysis must turn them into the same radians and newton metres. `drive_joints`
is that one place; the decoder sits behind the two-link FrameDecoder's interface as arm_decoder.ArmFrameDecoder.

Topics, one per node and frame, named by the joint: ODrive `/can/Estimates_<joint>` (Pos_rev, Vel_rev_s, q_<joint>
[rad], dq_<joint> [rad/s], the drive's own velocity), `/can/Torque_<joint>` (Torque_motor, Torque_<joint> [N m]),
`/can/Heartbeat_<joint>`; CiA 402 `/can/TPDO1_<joint>` (Statusword, Position, q_<joint>), `/can/RPDO1_<joint>`
(Controlword, TargetTorque_permille, Torque_<joint>). A frame of a wrong length is {"valid": false} (its bytes stay
on /can/rx). These protocols carry no CRC: crc_ok is the length check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from can_dbc import cia402 as co
from can_dbc import odrive as od
from tools.recording.arm_decoder import ArmDecoderBase, ArmInfo

ODRIVE, CIA402 = "odrive-cansimple", "cia402"


@dataclass(frozen=True)
class DriveJoint:
    """One joint's node: its frame ids and units (sense included)."""

    name: str
    node: int
    pos_id: int       # Get_Encoder_Estimates / TPDO1
    tau_id: int       # Set_Input_Torque / RPDO1
    status_id: int    # Heartbeat (ODrive) / the node's heartbeat 0x700 + id (CiA 402)
    rad: float        # joint rad per position unit (ODrive: motor rev; CiA 402: increment)
    nm: float         # joint N m per torque unit (ODrive: motor N m; CiA 402: per mille of the rated torque)


def drive_joints(info: ArmInfo) -> list[DriveJoint]:
    """Every joint's node with its ids and units, from the recording's "arm" record (info.bus)."""
    b, out = info.bus, []
    for j, (name, node) in enumerate(zip(info.joints, b["node_ids"], strict=True)):
        gear, sense = float(b["gear_ratio"][j]), float(b["direction"][j])
        if info.profile == ODRIVE:
            out.append(DriveJoint(name, node, od.arb_id(node, od.GET_ENCODER_ESTIMATES),
                                  od.arb_id(node, od.SET_INPUT_TORQUE), od.arb_id(node, od.HEARTBEAT),
                                  2.0 * math.pi * sense / gear, gear * sense))
        else:
            out.append(DriveJoint(name, node, co.TPDO1_BASE + node, co.RPDO1_BASE + node, 0x700 + node,
                                  2.0 * math.pi * sense / (gear * b["encoder_increments"]),
                                  b["rated_torque_nm"] / 1000.0 * gear * sense))
    return out


_SIGNALS = {(ODRIVE, "pos"): ("Pos_rev", "Vel_rev_s", "q_{j}", "dq_{j}"),
            (ODRIVE, "tau"): ("Torque_motor", "Torque_{j}"),
            (ODRIVE, "status"): ("AxisError", "AxisState", "ProcedureResult"),
            (CIA402, "pos"): ("Statusword", "Position", "q_{j}"),
            (CIA402, "tau"): ("Controlword", "TargetTorque_permille", "Torque_{j}")}
_NAMES = {(ODRIVE, "pos"): "Estimates", (ODRIVE, "tau"): "Torque", (ODRIVE, "status"): "Heartbeat",
          (CIA402, "pos"): "TPDO1", (CIA402, "tau"): "RPDO1"}


class DriveArmFrameDecoder(ArmDecoderBase):
    """The drive nodes' frames of an N-joint arm per joint into /can/<Message> JSON (a wrong length refused)."""

    def __init__(self, info: ArmInfo) -> None:
        kinds: dict[int, tuple[str, DriveJoint]] = {}
        names: dict[int, tuple[str, tuple[str, ...]]] = {}
        for dj in drive_joints(info):
            for kind, fid in (("pos", dj.pos_id), ("tau", dj.tau_id), ("status", dj.status_id)):
                if (info.profile, kind) in _NAMES:
                    kinds[fid] = (kind, dj)
                    names[fid] = (f"{_NAMES[info.profile, kind]}_{dj.name}",
                                  tuple(s.format(j=dj.name) for s in _SIGNALS[info.profile, kind]))
        self.profile = info.profile
        super().__init__(info, kinds, names)

    def fields(self, fid: int, kind: Any, data: bytes) -> dict[str, Any] | None:  # noqa: ARG002
        return self._fields(*kind, data)

    def _fields(self, kind: str, dj: DriveJoint, data: bytes) -> dict[str, Any] | None:
        j = dj.name
        if self.profile == ODRIVE:
            if kind == "pos":
                e = od.decode_encoder_estimates(data)
                return None if e is None else {"Pos_rev": e[0], "Vel_rev_s": e[1], f"q_{j}": e[0] * dj.rad,
                                               f"dq_{j}": e[1] * dj.rad}
            if kind == "tau":
                t = od.decode_set_input_torque(data)
                return None if t is None else {"Torque_motor": t, f"Torque_{j}": t * dj.nm}
            h = od.decode_heartbeat(data)
            return None if h is None else {"AxisError": h[0], "AxisState": h[1], "ProcedureResult": h[2]}
        if kind == "pos":
            p = co.decode_tpdo1(data)
            return None if p is None else {"Statusword": p[0], "Position": p[1], f"q_{j}": p[1] * dj.rad}
        r = co.decode_rpdo1(data)
        return None if r is None else {"Controlword": r[0], "TargetTorque_permille": r[1], f"Torque_{j}": r[1] * dj.nm}
