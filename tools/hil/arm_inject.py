"""`bsm-hil run --inject` of an N-joint scenario: the launcher's injections (tools.hil.injector.ProcessInjector, the
two-link run's own, not a copy) on the arm's processes; every other injection refused in one line naming it.

What an N-joint run injects (on timers from the Enable, each an event in OUT/injections.json):
  kill-controller, kill-emulator, kill-recorder   SIGKILL (the run then ends without a report, as a two-link one)
  pause-controller:ms=D, pause-emulator:ms=D      SIGSTOP for D ms, then SIGCONT (one process descheduled)
  pause-all:ms=D                                  both nodes at once (stands in for a host stall)
  second-master:n=N                               over CiA 402 nodes: a second CANopen master's frames
What it does not (refused before anything starts): the emulator's frame injections (drop, corrupt, replay, ...,
torque-*, cia-*): the N-joint emulator (plant_emulator.arm_node, .realtime_n) has no injector for N joints yet.

Why apart from tools/hil/arm_run.py: the launcher only calls check() and start(), so this merges apart from it.
"""

from __future__ import annotations

import json
import types
from pathlib import Path
from typing import Any

from hil_contracts.injection_spec import EMULATOR_KINDS, InjectionError, parse

LAUNCHER_KINDS = ("kill-controller", "kill-emulator", "kill-recorder", "pause-controller", "pause-emulator",
                  "pause-all", "second-master")


def check(args: Any, sc: Any) -> tuple[list[Any], str | None]:
    """(the run's injections, None) or ([], one line naming the first one that is malformed or not available)."""
    try:
        specs = [parse(x) for x in (*sc.run.inject, *(getattr(args, "inject", None) or []))]
    except InjectionError as e:
        return [], str(e)
    profile = str(getattr(getattr(sc, "bus", None), "profile", None) or "bsm-hil")
    for s in specs:
        if s.kind in EMULATOR_KINDS:
            return [], (f"--inject {s.text}: not available for an N-joint arm (the N-joint emulator has no frame "
                        f"injector: {s.kind} is a two-link injection; an N-joint run takes "
                        f"{', '.join(LAUNCHER_KINDS)})")
        if s.kind == "second-master" and profile != "cia402":
            return [], f"--inject {s.text}: second-master needs a cia402 bus (this arm's bus is {profile})"
    return specs, None


def start(specs: list[Any], procs: list[Any], recorder: Any, bus: Any, sc: Any) -> Any:
    """The injector armed at the Enable (None without injections): procs are the controller's and the emulator's
    Popen, the recorder a tools.hil.children.Child or None."""
    if not specs:
        return None
    from tools.hil.injector import ProcessInjector

    children = {name: types.SimpleNamespace(name=name, proc=p) for name, p in zip(("controller", "emulator"), procs,
                                                                                   strict=False)}
    if recorder is not None:
        children["recorder"] = recorder
    b = getattr(sc, "bus", None)
    nodes = tuple(b.node_ids) if b is not None and str(b.profile) == "cia402" else ()
    inj = ProcessInjector(specs, children, None, bus, nodes)
    inj.arm()
    return inj


def finish(inj: Any, out: Path) -> dict[str, Any] | None:
    """Disarm and write OUT/injections.json; its content (None without injections)."""
    if inj is None:
        return None
    inj.disarm()
    doc = {"injections": [s.text for s in inj.specs], "events": inj.events, "killed": sorted(inj.killed)}
    (out / "injections.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc
