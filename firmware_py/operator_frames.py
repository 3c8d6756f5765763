"""The operator's commands (Enable 0x020, E-stop 0x010), shared by every drive profile's bus IO.

They are the project's own frames on any bus: the launcher or an operator arms and stops the
controller with them whatever protocol the drive speaks.
"""

from __future__ import annotations

import can

from can_dbc import codec


def handle_operator_frame(io, msg: can.Message) -> bool:  # noqa: ANN001 - any bus IO with c/enable_request/estop
    """Apply an Enable or E-stop frame to `io` (counting it, or a malformed one as unknown); False if it is
    neither, so the caller classifies the frame itself."""
    fid = msg.arbitration_id
    if fid == codec.ENABLE_ID:
        req = codec.decode_enable(msg.data)
        if req is None:
            io.c.unknown_id += 1
        else:
            io.c.enable += 1
            io.enable_request = req[0]
        return True
    if fid == codec.ESTOP_ID:
        if codec.decode_estop(msg.data) is None:
            io.c.unknown_id += 1
        else:
            io.c.estop += 1
            io.estop = True
        return True
    return False
