"""A child process's tie to its launcher, in a module of its own: the recorder's receive process imports it at
start-up, and hil_contracts.process (which re-exports it) pulls in numpy, python-can and the scenario loader
(~0.3 s of CPU the recorder does not need)."""

from __future__ import annotations

import signal


def die_with_parent() -> None:
    """Ask the kernel for SIGTERM when the launcher dies, so no child outlives a crashed parent
    (Linux prctl PR_SET_PDEATHSIG); the SIGTERM handler then finishes the tick and writes the logs."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
