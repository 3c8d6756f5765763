"""`bsm-hil run`: the closed-loop HIL run, controller and emulator processes over CAN (tools.hil.launcher)."""

from __future__ import annotations

import argparse

from tools.commands.common import (
    add_live_arguments,
    add_scenario_arguments,
    live_refused,
    out_problem,
    refuse,
    scenario,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="closed-loop HIL run: controller and emulator processes over CAN")
    add_scenario_arguments(r)
    r.add_argument("--bus", default="auto", help="auto | socketcan:CHANNEL | udp-netns | env (default: auto)")
    r.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    r.add_argument("--out", default="out/run", help="output directory (default: out/run)")
    r.add_argument("--cpu", type=int, help="realtime: the loop's CPU (controller and, on the world clock, emulator)")
    r.add_argument("--clock", choices=("auto", "world", "wall"), default="auto",
                   help="realtime: world = the emulator is the clock (its stalls pause the world, the controller "
                        "follows it); wall = strict wall clock, every stall faults as against a real drive; "
                        "auto (default): world with the emulator, wall with --drive external or the ODrive profile")
    r.add_argument("--drive", choices=("emulated", "external"), default="emulated",
                   help="emulated: start the plant emulator; external: a real drive is on the bus (docs/deploy.md)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    r.add_argument("--check", action="store_true", help="exit 1 unless all constraints held")
    r.add_argument("--no-fail", action="store_true",
                   help="exit 0 even when the controller faulted or a constraint was violated (default: exit 1)")
    r.add_argument("--quiet", action="store_true", help="no progress, no summary")
    r.add_argument("--progress", action="store_true", help="show the progress bar (stderr) even when not a terminal")
    r.add_argument("--inject", action="append", metavar="SPEC",
                   help="fault injection, repeatable: e.g. drop-burst@0.8:n=3, corrupt@0.8, pause-controller@0.8:ms=50 "
                        "(docs/safety.md)")
    r.add_argument("--can-fd", action="store_true",
                   help="an N-joint arm: one CAN FD frame each way instead of frames per joint group (docs/arm.md)")
    r.add_argument("--no-record", dest="record", action="store_false",
                   help="do not record the run to OUT/run.mcap (the recorder is on by default)")
    add_live_arguments(r)
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if (rc := refuse("run", out_problem(args.out, "dir"))) is not None:  # before any process starts
        return rc
    sc = scenario(args)  # --seed, --duration (<= 3600 s), --ctrl-hz checked like the file; before --live's listener
    if (rc := live_refused("run", args)) is not None:
        return rc
    if hasattr(sc, "joint_plant"):  # an N-joint arm (hil_contracts.arm_scenario): its own two processes
        from tools.hil.arm_run import run_arm

        return run_arm(args, sc)
    from tools.hil.launcher import run_hil

    return run_hil(args, sc)
