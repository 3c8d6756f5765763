"""`bsm-hil export`: the raw frames of an MCAP run as candump .log, .asc or .blf (tools.recording.export)."""

from __future__ import annotations

import argparse

from tools.commands.common import reader_guard


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export the raw frames of an MCAP run to candump .log, .asc or .blf")
    p.add_argument("file", help="run.mcap")
    p.add_argument("--format", choices=("asc", "blf", "log"), required=True)
    p.add_argument("-o", "--out", help="output file (default: FILE with the format's suffix)")
    p.add_argument("--interface", metavar="NAME", help="--format log: the interface name on every line (default: the "
                   "recorded bus's when it is a valid Linux interface name, else can0; canplayer replays it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.recording.export import cmd_export

    return reader_guard("export", [args.file], cmd_export, args)
