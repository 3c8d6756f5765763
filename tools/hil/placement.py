"""Where a realtime run's processes go: the clock it runs on, the CPU of its loop, the recorder off that CPU."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_contracts.scenario import Scenario
from tools.hil.children import Child
from tools.hil.locks import claim_cpu, describe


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


@dataclass
class Placement:
    """The loop's CPU and whether another realtime run's loop already held it (`shared_with`: "PID since")."""

    cpu: int | None
    shared_with: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"loop_cpu": self.cpu, "shared_with_runs": self.shared_with}


def place_loop(args: Any, clock: str) -> Placement:
    """The CPU of the closed loop. On the world clock the controller and the emulator share one CPU (--cpu, else
    the last one this process may use): a host stall (a vCPU descheduled by the hypervisor, measured here at
    2-16 ms) then stops both at once and the world pauses with the controller, instead of running on without it;
    the controller (SCHED_FIFO 80) preempts the emulator (70) when its sample arrives. The wall clock pins only
    the controller, and only if asked.

    Two realtime runs at once must not put their loops on one CPU at the same priorities (one controller at FIFO 80
    then waits for the other's whole tick): each loop claims its CPU (tools/hil/locks.py), a second run takes the
    next free one (its recorder then shares a CPU with the first run's loop, below it), and when none is free it
    shares one, with a warning here and in hil.json."""
    if args.timing != "realtime":
        return Placement(None)
    if args.cpu is None and clock != "world":
        return Placement(None)
    try:
        mine = sorted(os.sched_getaffinity(0), reverse=True)
    except (AttributeError, OSError):
        return Placement(args.cpu)
    wanted = [args.cpu] if args.cpu is not None else mine
    cpu, holders = claim_cpu(wanted)
    if cpu is not None:
        return Placement(cpu)
    cpu, holders = wanted[0], holders[:1]  # the run whose loop already holds the CPU this one shares
    print(f"bsm-hil: WARNING: CPU {cpu} already runs the loop of another realtime run "
          f"({'; '.join(map(describe, holders))})"
          + (" and no other CPU is free" if args.cpu is None else " (--cpu)")
          + ": this run shares it at the same priorities, so its timing is not its own (hil.json says so)",
          file=sys.stderr, flush=True)
    return Placement(cpu, holders)


def read_sched(pid: int) -> dict[str, int] | None:
    """The scheduler's view of one process's main thread (/proc/PID/schedstat: ns on a CPU, ns waiting runnable on
    a run queue; /proc/PID/status: involuntary switches), or None when it has gone."""
    try:
        on_cpu, waited, _ = (int(x) for x in Path(f"/proc/{pid}/schedstat").read_text().split()[:3])
        status = Path(f"/proc/{pid}/status").read_text()
    except (OSError, ValueError):
        return None
    inv = next((int(x.split()[1]) for x in status.splitlines() if x.startswith("nonvoluntary_ctxt_switches")), 0)
    return {"on_cpu_ns": on_cpu, "run_queue_wait_ns": waited, "involuntary_switches": inv}


def cpu_steal_ns(cpu: int | None) -> int | None:
    """Time the hypervisor gave CPU `cpu` to others (/proc/stat steal, USER_HZ ticks), in ns; None if unknown."""
    if cpu is None:
        return None
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith(f"cpu{cpu} "):
                return int(line.split()[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    return None


def sched_delta(a: dict[str, int] | None, b: dict[str, int] | None) -> dict[str, float] | None:
    if a is None or b is None:
        return None
    return {"on_cpu_ms": (b["on_cpu_ns"] - a["on_cpu_ns"]) / 1e6,
            "run_queue_wait_ms": (b["run_queue_wait_ns"] - a["run_queue_wait_ns"]) / 1e6,
            "involuntary_switches": b["involuntary_switches"] - a["involuntary_switches"]}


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



def sched_snapshot(children: list[Child], cpu: int | None) -> dict[str, Any]:
    """The controller's and the emulator's scheduler counters and the loop CPU's steal, now."""
    snap: dict[str, Any] = {c.name: read_sched(c.proc.pid) for c in children if c.name in ("controller", "emulator")}
    snap["steal_ns"] = cpu_steal_ns(cpu)
    return snap


STARVED_WAIT_FRACTION = 0.01   # a controller that waited for its CPU more than 1 % of the run (and
STARVED_WAIT_MIN_MS = 50.0     # at least 50 ms in all) was starved: measured quiet, it waits ~0.1 % (docs/hil.md)


def scheduling(sched: dict[str, Any], run_s: float) -> dict[str, Any]:
    """hil.json's `scheduling`: per process, the time on a CPU, the time it waited runnable for one, its involuntary
    switches over the run (Enable to stop); the loop CPU's steal by the hypervisor; and `controller_starved` when the
    controller waited for its CPU long enough to own the run's timing problems."""
    a, b = sched.get("start", {}), sched.get("end", {})
    out: dict[str, Any] = {"run_s": round(run_s, 3)}
    for name in ("controller", "emulator"):
        d = sched_delta(a.get(name), b.get(name))
        if d is not None:
            out[name] = {k: round(v, 3) for k, v in d.items()}
    if a.get("steal_ns") is not None and b.get("steal_ns") is not None:
        out["loop_cpu_steal_ms"] = (b["steal_ns"] - a["steal_ns"]) / 1e6
    wait = out.get("controller", {}).get("run_queue_wait_ms")
    out["controller_starved"] = bool(wait is not None and run_s > 0 and wait >= STARVED_WAIT_MIN_MS
                                     and wait >= 1e3 * STARVED_WAIT_FRACTION * run_s)
    return {"scheduling": out}
