"""`bsm-hil analyze`: latency, jitter, loss, bus load and constraints of recorded runs (tools.analysis)."""

from __future__ import annotations

import argparse

from tools.commands.common import reader_guard


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="run.mcap (or .log/.asc/.blf); several files are compared")
    p.add_argument("--out", help="output directory (default: <first file's directory>/analysis)")
    p.add_argument("--bitrate", type=float, default=1_000_000, help="bus bit rate for the load [bit/s]")
    p.add_argument("--config", help="scenario YAML for Kb1, Kb2, Ks (default: the file's metadata)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no summary, no progress bar")
    p.add_argument("--progress", action="store_true", help="show the progress bar (stderr) even when not a terminal")
    p.add_argument("--max-decompressed", type=_size, metavar="SIZE",
                   help="cap on what an MCAP's chunks decompress to in all, e.g. 8G (default: 64x the file's size, "
                        "at least 64 MiB): a decompression bomb is refused in one line naming the chunk")


def _size(text: str) -> int:
    from tools.recording.reader import parse_size

    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="latency, jitter, loss, bus load and constraints of recorded runs")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.analysis.run import cmd_analyze

    return reader_guard("analyze", args.files, cmd_analyze, args)
