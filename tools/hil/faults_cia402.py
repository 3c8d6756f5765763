"""The CiA 402 rows of `bsm-hil faults`: each fault of a CANopen drive bus against the real processes.

Why apart from tools.hil.faults: those rows inject on the project's own bus (CRC, counters, echo, the emulator's
watchdog); a CiA 402 bus has none of that, and its faults are a drive's (EMCY, heartbeat, SYNC watch, PDO length,
SDO abort) or another master's. Each row is one short realtime `bsm-hil run` of config/cia402-two-axis.yaml on
the wall clock (the profile has no sample counter: docs/hil.md) with one `--inject` spec
(hil_contracts.injection_spec: `cia-*` kinds in the emulated nodes, `pause-controller` and `second-master` from
the launcher). Times come from the logs' event timestamps (epoch): the injection event, the emulator's node
fault events, the controller's `-> FAULT` event. A bound is the design bound plus HOST_MS; a run whose
controller faulted on its own before the injection (a host stall) is run again, as in tools.hil.faults.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.cia402_io import HEARTBEAT_LOST, HEARTBEAT_MS

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "cia402-two-axis.yaml"
T_MS = 1.0               # control period of cia402-two-axis [ms]
SYNC_LOSS_CYCLES = 3     # bus.sync_loss_cycles of that config
HOST_MS = 1.0            # wake-up allowance of this host on top of the design bounds [ms]
RETRIES = 8
STALL_REASONS = ("encoder periods missed", "host stall", "SYNC lost", "heartbeat lost")


@dataclass
class CiaRow:
    name: str
    inject: str
    detection: str              # how it is detected, and the reaction
    bound_ms: float | None      # detection bound (design), None: counted / checked, not timed
    expect: str                 # what the controller's FAULT reason must contain ("" : it must not fault)
    fail_run: bool = False      # run without --no-fail: the exit code is part of the check


ROWS = [
    CiaRow("SYNC lost (controller paused 50 ms)", "pause-controller@0.15:ms=50",
           "each drive: no SYNC for sync_loss_cycles x period -> fault reaction (torque zero), EMCY 0x8700; the "
           "controller on resume -> FAULT", SYNC_LOSS_CYCLES * T_MS, ""),
    CiaRow("drive heartbeat lost", "cia-heartbeat-stop@0.15:node=3",
           f"controller: no heartbeat of node 3 for {HEARTBEAT_LOST} x {HEARTBEAT_MS} ms -> FAULT DRIVE, shut-down",
           HEARTBEAT_LOST * HEARTBEAT_MS + T_MS, "node 3 heartbeat lost"),
    CiaRow("EMCY from a drive", "cia-emcy@0.15:node=3,code=0x2310",
           "drive: fault reaction (its torque zero) + EMCY; controller: FAULT DRIVE with the code in the event log",
           2 * T_MS, "EMCY 0x2310"),
    CiaRow("TPDO1 with a bad length", "cia-tpdo-short@0.15:n=1,node=3",
           "controller: rejected and counted (encoder_bad_length), one line naming TPDO1 and its objects; one "
           "miss at most (the observer coasts)", None, ""),
    CiaRow("RPDO1 with a bad length", "cia-rpdo-short@0.15:n=1,node=3",
           "drive: rejected, counted, EMCY 0x8210 (torque zero); controller: FAULT DRIVE naming the code",
           2 * T_MS, "EMCY 0x8210"),
    CiaRow("SDO abort at start-up", "cia-sdo-abort:index=0x6076,node=3",
           "controller: start-up FAULT, one line naming node, object 0x6076:0 and the abort code; bsm-hil run "
           "exits 1 with that line", None, "0x6076:0", fail_run=True),
    CiaRow("second master (NMT + controlword)", "second-master@0.15:n=8",
           "controller: every frame counted as another master's, nothing followed; no fault, no state change; "
           "the drives stay OPERATION ENABLED", None, ""),
]


def _events(path: Path) -> list[tuple[float, str]]:
    return [tuple(e) for e in json.loads(path.read_text()).get("events", [])] if path.exists() else []


def _first(events: list, needle: str, after: float = 0.0) -> tuple[float, str] | None:
    return next(((t, x) for t, x in events if needle in x and t >= after), None)


def _run(row: CiaRow, out: Path, bus: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--config", str(CONFIG), "--bus", bus, "--duration", "0.6",
           "--out", str(out), "--quiet", "--no-plots", "--cpu", "1", "--no-record", "--clock", "wall",
           "--inject", row.inject, *([] if row.fail_run else ["--no-fail"])]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    out.mkdir(parents=True, exist_ok=True)  # a run refused before it started (exit 2) made no OUT
    (out / "faults-run.log").write_text(p.stdout + p.stderr)
    return p


def measure(row: CiaRow, out: Path, p: subprocess.CompletedProcess) -> dict[str, Any]:
    """The row's measured time and checks from its logs."""
    res: dict[str, Any] = {"row": row.name, "inject": row.inject, "rc": p.returncode, "misses": [],
                           "detect_ms": None, "checks": []}
    miss, checks = res["misses"], res["checks"]
    cj, ej = out / "controller" / "controller.json", out / "emulator" / "emulator.json"
    cinfo = json.loads(cj.read_text()) if cj.exists() else {}
    einfo = json.loads(ej.read_text()) if ej.exists() else {}
    cev, eev, lev = _events(cj), _events(ej), _events(out / "injections.json")
    inj = _first(sorted(eev + lev), "inject ")
    if inj is None or not cinfo:
        miss.append("no injection event logged" if inj is None else "no controller log")
        if p.returncode != 0:  # refused before it started: its one line says why (a capacity refusal, ...)
            lines = (p.stdout + p.stderr).strip().splitlines()
            miss.append(f"run exit code {p.returncode}" + (f": {lines[-1][:300]}" if lines else ""))
        return res
    t_inj = inj[0]
    fault = _first(cev, "-> FAULT")
    res["fault_reason"] = fault[1].split(": ", 1)[-1] if fault else None
    startup = row.inject.startswith("cia-sdo-abort")
    if fault and not startup and fault[0] < t_inj:
        res["faulted_before_injection"] = True
        miss.append("controller faulted before the injection (a host stall); row not exercised")
        return res
    if row.expect and fault and row.expect not in fault[1]:
        if any(s in fault[1] for s in STALL_REASONS):
            res["faulted_before_injection"] = True  # a host stall faulted it first: run again
        miss.append(f"faulted for another reason: {res['fault_reason']}")
        return res
    if row.expect and fault is None:
        miss.append("controller did not fault")
    io = cinfo.get("drive_io", {})
    if (not row.expect and not row.inject.startswith("pause-") and fault and any(s in fault[1] for s in STALL_REASONS)
            and (cinfo.get("overruns") or io.get("syncs_late"))):
        res["faulted_before_injection"] = True  # a row that must not fault, faulted by a measured host stall: again
        miss.append(f"a host stall faulted the controller ({res['fault_reason']}); row not exercised")
        return res
    det = None
    if row.inject.startswith("pause-controller"):
        faults = [(t, x) for t, x in eev if "fault 0x8700" in x and t >= t_inj]
        nodes = {x.split(":")[0] for _, x in faults}
        if len(nodes) < 2:
            miss.append(f"SYNC loss seen on {len(nodes)} of 2 nodes")
        elif not all("torque zero" in x for _, x in faults):
            miss.append("a node's fault reaction did not zero its torque")
        else:
            det = max(t for t, _ in faults)
            checks.append("both nodes: SYNC lost -> torque zero, EMCY 0x8700")
        if cinfo.get("final_state") != "FAULT":
            miss.append(f"controller final state {cinfo.get('final_state')} after the SYNC loss, not FAULT")
    elif row.expect and fault is not None:
        det = fault[0]
        checks.append(f"controller FAULT: {res['fault_reason']}")
    if row.bound_ms is not None:
        if det is None:
            miss.append("not detected")
        else:
            res["detect_ms"] = (det - t_inj) * 1e3
            if res["detect_ms"] > row.bound_ms + HOST_MS:
                miss.append(f"detection {res['detect_ms']:.2f} ms > {row.bound_ms:g} + {HOST_MS:g} ms")
    injected = einfo.get("injected", {})
    if row.inject.startswith("cia-tpdo-short"):
        n, got = injected.get("cia-tpdo-short", 0), cinfo["counters"]["encoder_bad_length"]
        res["injected"], res["detected"] = n, got
        line = _first(cev, "TPDO1 0x183")
        if n == 0 or got < n:
            miss.append(f"encoder_bad_length {got} < {n} injected")
        if line is None or "has 5 bytes" not in line[1]:
            miss.append("no one-line error naming TPDO1")
        else:
            checks.append(line[1])
        if fault is not None:
            miss.append(f"controller faulted: {res['fault_reason']}")
    if row.inject.startswith("cia-rpdo-short"):
        nodes = einfo.get("nodes", [])
        res["injected"] = injected.get("cia-rpdo-short", 0)
        res["detected"] = sum(n.get("rpdo_bad_length", 0) for n in nodes)
        if res["injected"] == 0 or res["detected"] < res["injected"]:
            miss.append(f"drive rpdo_bad_length {res['detected']} < {res['injected']} injected")
    if startup:
        err = [x for x in p.stderr.splitlines() if "0x6076:0" in x]
        if p.returncode == 0:
            miss.append("bsm-hil run exited 0")
        if len(err) != 1 or "aborted: 0x08000020" not in err[0]:
            miss.append(f"stderr lines naming 0x6076:0: {err}")
        else:
            checks.append(f"exit {p.returncode}: {err[0].strip()}")
    if row.inject.startswith("second-master"):
        res["injected"] = int(row.inject.rsplit("n=", 1)[-1])
        res["detected"] = io.get("other_master_frames", 0)
        if res["detected"] < res["injected"]:
            miss.append(f"controller counted {res['detected']} < {res['injected']} frames of another master")
        changes = [x for t, x in cev + eev if t >= t_inj and " -> " in x and "shut-down" not in x
                   and "disable request" not in x and "NMT OPERATIONAL -> PRE-OPERATIONAL" not in x
                   and "OPERATION ENABLED -> SWITCHED ON" not in x]
        if fault is not None or changes:
            miss.append(f"state changed after the second master's frames: {(changes or [fault[1]])[:2]}")
        else:
            checks.append(f"{res['detected']} frames counted; no fault, no state change until the run's end")
    if p.returncode != 0 and not row.fail_run:
        miss.append(f"run exit code {p.returncode}")
    return res


def table(results: list[tuple[dict[str, Any], CiaRow]]) -> str:
    lines = ["| CiA 402 fault | injected as | detection and reaction | measured [ms] (bound) | frames injected / "
             "detected | verdict |", "|---|---|---|---|---|---|"]
    for r, row in results:
        name = row.name + (f" ({r['attempts']} attempts)" if r.get("attempts", 1) > 1 else "")
        bound = "checked" if row.bound_ms is None else f"{row.bound_ms:g}+{HOST_MS:g}"
        det = "-" if r["detect_ms"] is None else f"{r['detect_ms']:.2f}"
        cnt = f"{r.get('injected')} / {r.get('detected')}" if "injected" in r else "-"
        verdict = ("ok: " + "; ".join(r["checks"])) if not r["misses"] else "MISS: " + "; ".join(r["misses"])
        lines.append(f"| {name} | `{row.inject}` | {row.detection} | {det} ({bound}) | {cnt} | {verdict} |")
    return "\n".join(lines)


def selected(only: list[str] | None) -> list[CiaRow]:
    """The rows `--only` selects (all without it)."""
    return [r for r in ROWS if not only or any(o in r.inject for o in only)]


def run_rows(out: Path, bus: str, rows: list[CiaRow], quiet: bool, bar: Any = None
             ) -> list[tuple[dict[str, Any], CiaRow]]:
    """Run `rows`; `bar` (tools.progress) advances one step per row, its lines go to stdout below it."""
    from tools.progress import say

    results = []
    for i, row in enumerate(rows):
        d = out / f"cia{i:02d}"
        t0 = time.monotonic()
        if bar is not None:
            bar.set_postfix_str(row.inject, refresh=True)
        for attempt in range(1, RETRIES + 1):
            r = measure(row, d, _run(row, d, bus))
            r["attempts"] = attempt
            if not r.get("faulted_before_injection"):
                break
        results.append((r, row))
        if not quiet:
            say(f"[cia402 {i + 1}/{len(rows)}] {row.name}: "
                f"{'ok' if not r['misses'] else 'MISS ' + '; '.join(r['misses'])} ({time.monotonic() - t0:.1f} s)")
        if bar is not None:
            bar.update(1)
    return results
