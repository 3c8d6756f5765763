"""Which network namespace this process is in, and the marks tools.hil.netns leaves (no python-can import: the
namespace re-exec of every udp-netns run reads these before it execs the real command, and python-can costs
~0.4 s of CPU to import)."""

from __future__ import annotations

import os

NETNS_ENV = "BSM_HIL_PRIVATE_NETNS"   # set by tools.hil.netns to the namespace it created
HOST_NETNS_ENV = "BSM_HIL_HOST_NETNS"  # the namespace the launcher started in


def current_netns() -> str:
    try:
        return os.readlink("/proc/self/ns/net")
    except OSError:
        return ""


def in_private_netns() -> bool:
    """True only inside a namespace that tools.hil.netns created (never the host's own)."""
    mine, marked, host = current_netns(), os.environ.get(NETNS_ENV, ""), os.environ.get(HOST_NETNS_ENV, "")
    return bool(mine) and mine == marked and mine != host
