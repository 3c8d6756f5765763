"""Arguments of the recording subcommands (record, analyze, recover, export), without importing the
heavy modules: `bsm-hil` builds its whole parser on every start, including the re-exec into a namespace."""

from __future__ import annotations

import argparse

CHUNK_SIZE = 256 * 1024  # = tools.mcap_log.CHUNK_SIZE


def add_record_arguments(p: argparse.ArgumentParser) -> None:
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
    p.add_argument("--stats", help="write the recorder's counters to this JSON file at the end")
    p.add_argument("--chunk-size", type=int, default=CHUNK_SIZE)
    p.add_argument("--rt-priority", type=int, default=10,
                   help="SCHED_FIFO priority of the recorder, below the controller's 80 (0: nice -10 instead)")
    p.add_argument("--quiet", action="store_true")


def add_analyze_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="run.mcap (or .log/.asc/.blf); several files are compared")
    p.add_argument("--out", help="output directory (default: <first file's directory>/analysis)")
    p.add_argument("--bitrate", type=float, default=1_000_000, help="bus bit rate for the load [bit/s]")
    p.add_argument("--config", help="scenario YAML for Kb1, Kb2, Ks (default: the file's metadata)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true")


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="run.mcap")
    p.add_argument("--format", choices=("asc", "blf", "log"), required=True)
    p.add_argument("-o", "--out", help="output file (default: FILE with the format's suffix)")


def add_recover_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file")
    p.add_argument("-o", "--out", help="output file (default: FILE.recovered.mcap)")
