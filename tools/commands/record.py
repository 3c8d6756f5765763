"""`bsm-hil record`: record a CAN bus and the telemetry side channel to MCAP (tools.recording.recorder)."""

from __future__ import annotations

import argparse

CHUNK_SIZE = 256 * 1024  # = tools.recording.format.CHUNK_SIZE, not imported: that would load the MCAP layer


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default="auto", help="auto | socketcan:CHANNEL | udp-netns | virtual[:CH] | env")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--duration", type=float, help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--telemetry", help="bind this Unix datagram socket path for the telemetry side channel")
    p.add_argument("--config", help="scenario YAML (stored in the file; gives Kb1, Kb2, Ks and encoder CPR)")
    p.add_argument("--dbc", help="DBC for the decoded topics (default: the bsm-hil contract)")
    p.add_argument("--dbc-nodes", default="", metavar="N,N",
                   help="the DBC describes node 0 of ODrive CANSimple (id = node << 5 | cmd): decode these nodes")
    p.add_argument("--law", choices=("bsm", "smc"))
    p.add_argument("--ctrl-hz", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--run-duration", type=float, help="the run's duration override (metadata only)")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="extra run metadata")
    p.add_argument("--meta-json", help=argparse.SUPPRESS)  # `bsm-hil run`: the run's metadata records, made already
    p.add_argument("--stats", help="write the recorder's counters to this JSON file at the end")
    p.add_argument("--chunk-size", type=int, default=CHUNK_SIZE)
    p.add_argument("--reserve-bytes", type=int, default=0, metavar="N",
                   help="stop recording (as on a full disk) before the file system has less than N bytes free: the "
                        "room for a run's other logs (`bsm-hil run` sets it)")
    p.add_argument("--rt-priority", type=int, default=10,
                   help="SCHED_FIFO priority of the recorder, below the controller's 80 (0: nice -10 instead)")
    p.add_argument("--quiet", action="store_true")
    from tools.commands.live_args import add_live_arguments

    add_live_arguments(p)
    p.add_argument("--status-tty", metavar="DEVICE", help="write a status line to this terminal (`bsm-hil run` passes "
                   "its own when stdout is a TTY)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record a CAN bus (and the telemetry side channel) to MCAP")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.commands.common import input_problem, live_refused, out_problem, refuse

    inputs = tuple(x for x in (args.config, args.dbc) if x)
    for x in inputs:  # a FIFO or a directory as --config/--dbc would block or fail half-way
        if (rc := refuse("record", input_problem(x))) is not None:
            return rc
    problem = out_problem(args.out, "file", inputs + ((args.stats,) if args.stats else ()), make_parents=True)
    if problem is None and args.stats:
        problem = out_problem(args.stats, "file", (*inputs, args.out), make_parents=True)
        problem = problem and problem.replace("--out", "--stats", 1)
    if (rc := refuse("record", problem)) is not None:
        return rc
    if (rc := live_refused("record", args)) is not None:
        return rc
    from tools.recording.recorder import run_record

    return run_record(args)
