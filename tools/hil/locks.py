"""Two runs at once: one run per --out (a lock file with the PID), and one realtime loop per CPU (a claim per CPU).

Both are flock(2) locks, which the kernel releases when the process holding them ends, however it ends: a lock
file left by a run that was killed is stale by construction and simply taken over (its PID is only read to name
the run that holds a live one). The locks are held by the launcher for the whole run; its children do not
inherit them (Popen closes every other descriptor).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
import time
from pathlib import Path

OUT_LOCK = ".bsm-hil-run.lock"
_held: list[int] = []   # descriptors of the locks this process holds (released at exit)


def _try_lock(path: Path) -> tuple[int | None, str]:
    """(fd, "") when this process now holds `path`'s lock, else (None, what the file says about its holder)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
        finally:
            os.close(fd)
        return None, holder
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
    _held.append(fd)
    return fd, ""


def lock_out(out: Path) -> str | None:
    """Take OUT's run lock; None when taken, else the one-line refusal (another live run writes into OUT)."""
    try:
        fd, holder = _try_lock(out / OUT_LOCK)
    except OSError as e:  # a read-only --out: the run would fail writing anyway; say it now
        return f"--out {out}: cannot create its lock file ({e.strerror or e})"
    if fd is not None:
        return None
    return (f"--out {out}: another run ({describe(holder)}) is writing into it; wait for it to finish or use another "
            "--out")


def describe(holder: str) -> str:
    """'pid N, since DATE TIME' from a lock file's text."""
    pid, _, since = holder.partition(" ")
    return f"pid {pid or '?'}" + (f", since {since}" if since else "")


def _claims_dir() -> Path:
    d = Path(tempfile.gettempdir()) / "bsm-hil-cpu-claims"
    d.mkdir(mode=0o755, exist_ok=True)
    return d


def claim_cpu(preferred: list[int]) -> tuple[int | None, list[str]]:
    """Claim the first CPU of `preferred` that no other realtime run's loop holds: (cpu, []). When every one is
    held: (None, the holders' "PID since" texts), and nothing is claimed."""
    holders = []
    try:
        d = _claims_dir()
    except OSError:
        return (preferred[0] if preferred else None), []
    for cpu in preferred:
        try:
            fd, holder = _try_lock(d / f"cpu{cpu}.lock")
        except OSError:
            continue
        if fd is not None:
            return cpu, []
        holders.append(holder)
    return None, holders


def release_all() -> None:
    """Release this process's locks now (they are released at exit anyway)."""
    while _held:
        with contextlib.suppress(OSError):
            os.close(_held.pop())
