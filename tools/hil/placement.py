"""Where a realtime run's processes go: the clock it runs on, the CPU of its loop, the recorder off that CPU."""

from __future__ import annotations

import os
from typing import Any

from hil_contracts.scenario import Scenario
from tools.hil.children import Child


def resolve_clock(args: Any, sc: Scenario, external: bool) -> tuple[str, str]:
    """(clock, why): world when the drive is the emulator and its samples carry a counter (or, cia402, the
    controller's SYNC is the cycle), else wall."""
    asked = getattr(args, "clock", None) or "auto"
    if external:
        if asked == "world":
            return "", "--clock world: a real drive cannot pause; --drive external runs on the wall clock"
        return "wall", "a real drive keeps its own time"
    if sc.bus.profile == "cia402":
        # the controller's SYNC is the cycle: the world advances one period per SYNC the drives receive, so a stall
        # of the whole host pauses it; the watches count only the silence observed awake (docs/hil.md)
        if asked == "auto":
            return "world", "the emulator is the world and the controller's SYNC its clock"
        return asked, "asked for"
    if sc.bus.profile == "odrive-cansimple":
        # CAN Simple's estimates carry no counter, but the emulator on the world clock skips none, so the
        # controller counts the pairs: a stall of either process (or the host) is a world pause (docs/hil.md)
        if asked == "auto":
            return "world", "the emulator is the clock; the controller counts the estimate pairs"
        return asked, "asked for"
    if asked == "auto":
        return "world", "the emulator is the clock"
    return asked, "asked for"


def loop_cpu_for(args: Any, clock: str) -> int | None:
    """The CPU of the closed loop. On the world clock the controller and the emulator share one CPU (--cpu, else
    the last one this process may use): a host stall (a vCPU descheduled by the hypervisor, measured here at
    2-16 ms) then stops both at once and the world pauses with the controller, instead of running on without it;
    the controller (SCHED_FIFO 80) preempts the emulator (70) when its sample arrives. The wall clock pins only
    the controller, and only if asked."""
    if args.timing != "realtime":
        return None
    if args.cpu is not None or clock != "world":
        return args.cpu
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def keep_off(child: Child, cpu: int | None) -> None:
    """The recorder (and the writer it starts, which inherits this) runs on the other CPUs than the loop's."""
    if cpu is None:
        return
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(child.proc.pid, others)
    except (AttributeError, OSError):
        pass

