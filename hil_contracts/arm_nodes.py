"""What the two N-joint bus processes (firmware_py.arm_node, plant_emulator.arm_node) share: their command
line, the scenario with the launcher's overrides, the bus, the SIGTERM that ends them, and their log.

Why apart from the two-link processes: those are unrolled for two joints on their hot path and carry the
drive profiles, the world clock and the injections; the N-joint nodes speak the bsm-hil arm profile
(can_dbc.arm_frames) or, for a scenario with a drive bus, one ODrive axis / CiA 402 node per joint
(firmware_py.arm_drive_node, plant_emulator.realtime_n), lockstep and realtime (docs/arm.md says what they leave
out).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from can_dbc import codec
from can_dbc.transport import BusSpecError, open_bus


class Stop:
    """Set by SIGTERM/SIGINT: the loop ends after its current step and the log is still written."""

    def __init__(self) -> None:
        self.flag = False
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, self._set)

    def _set(self, *_: Any) -> None:
        self.flag = True


def node_args(prog: str, argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("--config", required=True)
    ap.add_argument("--bus", required=True)
    ap.add_argument("--timing", choices=("lockstep", "realtime"), required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--duration", type=float)
    ap.add_argument("--law")
    ap.add_argument("--ctrl-hz", type=float)
    ap.add_argument("--dry-run", action="store_true", help="controller: listen, run the law, send nothing "
                    "(the torque it would send is logged; docs/arm.md)")
    ap.add_argument("--can-fd", action="store_true", help="one CAN FD frame each way (can_dbc.arm_frames)")
    ap.add_argument("--cpu", type=int, help="realtime: pin the loop to this CPU (both nodes on one: a host stall "
                    "then stops both, and the world pauses with the controller)")
    return ap.parse_args(argv)


def scenario_and_bus(args: argparse.Namespace) -> tuple[Any, Any]:
    """The scenario (with --seed/--duration) and the open bus; a problem is one line on stderr, exit 2."""
    from hil_contracts.arm_scenario import ArmScenario
    from hil_contracts.scenario import load_scenario
    from hil_contracts.schema import ConfigError

    try:
        sc = load_scenario(args.config).with_overrides(seed=args.seed, duration_s=args.duration, law=args.law,
                                                     ctrl_hz=args.ctrl_hz)
        if not isinstance(sc, ArmScenario):
            raise ConfigError(f"{args.config}: not an N-joint scenario (joints:, model:)")
        bus = open_bus(args.bus, fd=args.can_fd)
    except (ConfigError, BusSpecError) as e:
        print(f"{sys.argv[0]}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return sc, bus


def frames(args: argparse.Namespace, n: int) -> Any:
    from can_dbc import arm_frames

    return arm_frames.layout(n, arm_frames.FD if args.can_fd else arm_frames.GROUPS)


def send_all(bus: Any, out: list[tuple[int, bytes]], fd: bool) -> None:
    import can

    for fid, data in out:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd))


def is_enable(msg: Any) -> bool:
    if msg.arbitration_id != codec.ENABLE_ID:
        return False
    code, val = codec.decode_enable_checked(bytes(msg.data))
    return code == codec.FrameError.OK and val is not None and val[0] == codec.REQUEST_ENABLE


OPERATOR_IDS = (codec.ENABLE_ID, codec.ESTOP_ID)


def operator_stop(msg: Any) -> str | None:
    """"ESTOP" or "DISABLED" for a valid E-stop frame or Disable request (the operator's: zero torque from
    then on), else None."""
    fid, data = msg.arbitration_id, bytes(msg.data)
    if fid == codec.ESTOP_ID:
        return "ESTOP" if codec.decode_estop_checked(data)[0] == codec.FrameError.OK else None
    if fid == codec.ENABLE_ID:
        code, val = codec.decode_enable_checked(data)
        ok = code == codec.FrameError.OK and val is not None and val[0] == codec.REQUEST_DISABLE
        return "DISABLED" if ok else None
    return None


def write_log(out: str, name: str, rows: list[list[float]], width: int, info: dict[str, Any]) -> None:
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / f"{name}.npy", np.array(rows, dtype=float).reshape(-1, width))
    (d / f"{name}.json").write_text(json.dumps(info, indent=1) + "\n")
