"""--live/--host/--port, in a module of its own: `bsm-hil record`'s parser, which the recorder's receive process
builds at every start, then needs nothing of tools.commands.common (which imports the scenario loader: ~0.3 s)."""

from __future__ import annotations

import argparse


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """--live/--host/--port of `run` and `record`: the Foxglove live view (tools/recording/live.py)."""
    p.add_argument("--live", action="store_true",
                   help="while recording, stream every topic to a Foxglove WebSocket server (needs bsm-hil[live])")
    p.add_argument("--host", default="127.0.0.1",
                   help="the live view's address (default: 127.0.0.1; it has no authentication)")
    p.add_argument("--port", type=int, default=8765, help="the live view's port (default: 8765; 0: any free one)")
