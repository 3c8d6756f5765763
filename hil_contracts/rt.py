"""Real-time process setup and the fixed-rate clock (docs/benchmarks.md (timing anchors)).

Setup attempts SCHED_FIFO, CPU affinity, mlockall, timer slack and GC freezing; each attempt's
outcome is returned as a line to print at start-up: nothing fails silently, nothing is fatal.

`FixedRateClock` waits for absolute deadlines: sleep (Python 3.11's time.sleep is an absolute
clock_nanosleep internally) until `spin_ns` before the deadline, then spin on monotonic_ns.
Overruns follow ros2_control: missed cycles are skipped (next deadline += n periods), counted,
and never turned into catch-up bursts.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def setup_realtime(priority: int = 80, cpu: int | None = None, lock_memory: bool = True) -> list[str]:
    """Try each real-time measure; return one 'name: ok/failed (why)' line per attempt."""
    out = []
    # Memory and the GC first, as an ordinary task on any CPU: mlockall populates every mapping (86-128 ms of
    # kernel work for a process this size, measured) and gc.collect walks the heap (39-69 ms). Done after the
    # switch to SCHED_FIFO on the loop's CPU, that work ran at realtime priority beside a loop already running
    # there (the controller starts before the emulator), in a kernel without preemption ("Dynamic Preempt:
    # none" on this VM): docs/hil.md, "Where the controller's own stalls come from".
    libc = _libc()
    if lock_memory:
        if libc is not None and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            out.append("mlockall(MCL_CURRENT|MCL_FUTURE): ok")
        else:
            err = ctypes.get_errno() if libc is not None else 0
            out.append(f"mlockall: failed ({os.strerror(err) if err else 'no libc'})")
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        out.append(f"SCHED_FIFO priority {priority}: ok")
    except (OSError, AttributeError) as e:
        out.append(f"SCHED_FIFO priority {priority}: failed ({getattr(e, 'strerror', None) or e}); SCHED_OTHER")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            out.append(f"CPU affinity {{{cpu}}}: ok")
        except (OSError, AttributeError) as e:
            out.append(f"CPU affinity {{{cpu}}}: failed ({getattr(e, 'strerror', None) or e})")
    else:
        out.append("CPU affinity: not requested")
    if libc is not None and libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        out.append("timer slack 1 ns: ok")
    else:
        out.append("timer slack: failed")
    out.append("GC: collected, frozen and disabled for the tick path")
    return out


def cpu_seconds(children: bool = False) -> float:
    """user + sys CPU time of this process so far [s] (children: of its waited-for descendants)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@dataclass(slots=True)
class TickTiming:
    deadline_ns: int
    woke_ns: int
    missed: int  # cycles skipped before this one

    @property
    def lateness_ns(self) -> int:
        return self.woke_ns - self.deadline_ns


class FixedRateClock:
    """Absolute-deadline periodic wake-ups with ros2_control's skip-and-count overrun policy."""

    __slots__ = ("period_ns", "spin_ns", "next_ns", "overruns", "start_ns")

    def __init__(self, period_s: float, spin_s: float = 150e-6, start_ns: int | None = None) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = int(spin_s * 1e9)
        self.start_ns = time.monotonic_ns() + self.period_ns if start_ns is None else start_ns
        self.next_ns = self.start_ns
        self.overruns = 0

    def wait(self) -> TickTiming:
        """Sleep until the next deadline; skip (and count) every deadline already missed."""
        deadline = self.next_ns
        now = time.monotonic_ns()
        missed = 0
        if now > deadline + self.period_ns:  # woke after the next deadline too: skip cycles
            missed = (now - deadline) // self.period_ns
            deadline += missed * self.period_ns
            self.overruns += missed
        else:
            remaining = deadline - now - self.spin_ns
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            while (now := time.monotonic_ns()) < deadline:
                pass
        self.next_ns = deadline + self.period_ns
        return TickTiming(deadline, now, missed)
