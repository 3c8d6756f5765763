"""`bsm-hil faults`: every row of the safety table (docs/safety.md) against the real processes.

Each row is one short realtime `bsm-hil run` of config/digital-1k.yaml at 1 kHz on the given bus with one
`--inject` spec; the times are measured from the logs afterwards:
- the injection instant: the emulator's `inject ...` event (emulator.json, epoch) or the launcher's
  (injections.json, epoch);
- detection: the controller's `ENABLED -> FAULT` event (controller.json), the emulator's `watchdog tripped`
  event, or the controller's frame counters (every corrupted, lost, repeated, replayed frame counted);
- reaction: the emulator's applied torque (truth rows' tau1 = tau2 = 0), truth time t mapped to epoch through
  the emulator's `plant started` event (the plant's t = 0 is at most one delay_up before it).
The controller is pinned to CPU 1 (`--cpu 1`). A timed row whose controller faulted on its own (a host stall) before the
injection proves nothing and is run again (up to RETRIES times), as is a row that missed its detection bound
with a stall inside its window; the attempts are shown.
Bounds are the design bounds plus a stated host allowance (a 2-vCPU VM wakes up late by up to ~1 ms).
Exit 0 if every row met its bounds, 1 otherwise.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.process import TRUTH_COLUMNS
from tools.progress import bar, say

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "digital-1k.yaml"
T = 1e-3                 # control period of digital-1k
HOST_MS = 1.0            # wake-up allowance of this host on top of the design bounds [ms]
WATCHDOG_MS = 20.0
AT = 0.15                # injection instant after Enable / plant start [s]
MAX_AGE_S = 0.002        # firmware max_age_s
STUCK_DET_MS = 30.0      # stuck encoder on a moving joint (measured 15-16 ms in-process, tests/test_plausibility.py)
NOISE_DET_MS = 5.0       # noise burst of +-200 counts at 17 bit (measured 3 ms in-process)
DEAD_MS = 50.0           # world clock: a silence observed awake this long means the emulator is dead
RETRIES = 8              # attempts per row when the controller faulted on its own before the injection


@dataclass
class Row:
    name: str
    inject: str
    fault: str                 # what is injected, in words
    detection: str             # how it is detected
    reaction: str
    det_bound_ms: float | None  # detection bound (design), None: counted, not timed
    react_bound_ms: float | None
    expect_fault: bool          # the controller must end in FAULT (and never leave it)
    counter: str | None = None  # controller counter that must count every injected frame
    record: bool = False
    reason: str | None = None   # the FAULT event must say this (the fault was detected as this fault)
    counter_side: str = "controller"  # whose counters must count every injected frame: controller or emulator
    detect_by: str = "controller"     # controller: its FAULT event; watchdog: the emulator's watchdog trip
    duration: float = 0.6
    world_bounds_ms: tuple[float, float | None] | None = None  # (detection, reaction) on the world clock, if other

    def bounds(self, clock: str) -> tuple[float | None, float | None]:
        if clock == "world" and self.world_bounds_ms is not None:
            return self.world_bounds_ms
        return self.det_bound_ms, self.react_bound_ms


ROWS = [
    Row("encoder silence (emulator killed)", "kill-emulator@0.15", "SIGKILL to the emulator",
        "controller: 2 ticks without a fresh sample -> FAULT ENCODER_TIMEOUT",
        "controller sends zero torque (enabled flag clear) in that tick", 3 * T * 1e3, None, True,
        world_bounds_ms=(DEAD_MS + 2 * T * 1e3, None)),
    Row("encoder frames lost (burst of 3)", "drop-burst@0.15:n=3", "3 consecutive encoder frames dropped",
        "controller: 2 misses -> FAULT ENCODER_TIMEOUT; the gap counted as lost",
        "zero torque; the emulator applies it after delay_down", 2 * T * 1e3, 4 * T * 1e3, True, "encoder_lost",
        world_bounds_ms=(3 * T * 1e3, 5 * T * 1e3)),
    Row("encoder frames lost (random 2 %)", "drop@0.05:rate=0.02,ms=400",
        "each frame dropped with p = 0.02 (seeded) for 400 ms (a drop in the run's last frame could not be seen)",
        "controller: counter gap counted as lost; one miss coasts the observer, 2 in a row fault",
        "no torque from old data; FAULT if two in a row", None, None, False, "encoder_lost"),
    Row("payload corrupted (bit flip)", "corrupt@0.15:n=1", "one random bit flipped in one frame",
        "controller: CRC-8 mismatch -> frame rejected (encoder_bad_crc); the tick is a miss",
        "nothing new sent that tick (drive holds the last torque)", None, None, False, "encoder_bad_crc"),
    Row("replayed valid frame", "replay@0.15", "a valid frame from 12 samples ago resent",
        "controller: counter jump > 8 -> rejected as out of window (CRC is valid)",
        "frame ignored", None, None, False, "encoder_out_of_window"),
    Row("duplicated frame", "duplicate@0.15:n=1", "one frame sent twice",
        "controller: counter repeat -> rejected (encoder_repeat)", "frame ignored", None, None, False,
        "encoder_repeat"),
    Row("delay spike (5 ms)", "delay@0.15:ms=5", "encoder frames held 5 ms, then released late",
        "controller: misses, then stale (older than max_age 2 ms) -> FAULT ENCODER_TIMEOUT",
        "zero torque; never a torque from data older than 2 ms", 2 * T * 1e3, 4 * T * 1e3, True,
        world_bounds_ms=(5 + 2 * T * 1e3, 5 + 4 * T * 1e3)),
    Row("controller paused (50 ms host stall)", "pause-controller@0.15:ms=50", "SIGSTOP to the controller for 50 ms",
        "emulator watchdog: no valid command for 20 ms -> TRIPPED; the controller on resume: stale -> FAULT",
        "emulator zero torque at the trip; the controller stays in FAULT", WATCHDOG_MS, WATCHDOG_MS + 1, True,
        detect_by="watchdog"),
    Row("controller killed", "kill-controller@0.15", "SIGKILL to the controller",
        "emulator watchdog: no valid command for 20 ms -> TRIPPED",
        "emulator zero torque at the trip", WATCHDOG_MS, WATCHDOG_MS + 1, False, detect_by="watchdog"),
    Row("stuck encoder value (100 ms, joint moving)", "stuck@0.15:ms=100",
        "counts frozen for 100 ms while the arm moves, frames stay valid",
        "controller: model residual (torque the nominal model cannot explain) over its limit for 3 samples "
        "-> FAULT MODEL_RESIDUAL", "zero torque; the emulator applies it after delay_down",
        STUCK_DET_MS, STUCK_DET_MS + 1, True, reason="model residual"),
    Row("encoder noise burst (+-200 counts, 50 ms)", "noise@0.15:ms=50,counts=200",
        "seeded uniform noise on the counts for 50 ms, frames stay valid",
        "controller: sample beyond the speed/acceleration limits -> rejected (a miss); 2 within 20 samples "
        "-> FAULT ENCODER_IMPLAUSIBLE", "zero torque; no noisy sample beyond the limits reaches the law",
        NOISE_DET_MS, NOISE_DET_MS + 1, True, reason="speed/acceleration limits"),
    Row("torque frames lost (burst of 3)", "torque-drop@0.15:n=3", "3 consecutive torque frames never reach the drive",
        "emulator (the drive): counter gap counted as lost (torque_lost)",
        "the drive holds the last torque for 3 periods (< its 20 ms watchdog)", None, None, False, "torque_lost",
        counter_side="emulator"),
    Row("torque frames lost (40 in a row)", "torque-drop@0.15:n=40", "40 ms of torque frames never reach the drive",
        "emulator watchdog: no valid command for 20 ms -> TRIPPED; the controller sees EmuStatus TRIPPED -> FAULT "
        "DRIVE", "emulator zero torque at the trip (latched); the controller stays in FAULT", WATCHDOG_MS,
        WATCHDOG_MS + 1, True, reason="watchdog tripped", detect_by="watchdog"),
    Row("torque payload corrupted (bit flip)", "torque-corrupt@0.15:n=1", "one random bit flipped in one torque frame",
        "emulator: CRC-8 mismatch -> rejected (torque_bad_crc)", "frame ignored; the last torque held one period",
        None, None, False, "torque_bad_crc", counter_side="emulator"),
    Row("replayed torque frame", "torque-replay@0.15", "a valid torque frame from 12 frames ago processed again",
        "emulator: counter jump > 8 -> rejected (torque_out_of_window)", "frame ignored", None, None, False,
        "torque_out_of_window", counter_side="emulator"),
    Row("duplicated torque frame", "torque-duplicate@0.15:n=1", "one torque frame processed twice",
        "emulator: counter repeat -> rejected (torque_repeat)", "frame ignored", None, None, False, "torque_repeat",
        counter_side="emulator"),
    Row("recorder killed", "kill-recorder@0.15", "SIGKILL to the recorder",
        "launcher: none needed (the recorder is not in the loop)", "the loop runs on; the recording is partial",
        None, None, False, record=True),
]


def _events(path: Path) -> list[tuple[float, str]]:
    if not path.exists():
        return []
    return [tuple(e) for e in json.loads(path.read_text()).get("events", [])]


def _first(events: list[tuple[float, str]], needle: str, after: float = 0.0) -> float | None:
    for t, text in events:
        if needle in text and t >= after:
            return t
    return None


def _run(row: Row, out: Path, bus: str, clock: str = "world") -> tuple[int, float]:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--config", str(CONFIG), "--bus", bus, "--duration",
           str(row.duration), "--out", str(out), "--quiet", "--no-plots", "--cpu", "1", "--inject", row.inject,
           "--clock", clock, "--no-fail"]  # the rows fault on purpose
    if not row.record:
        cmd.append("--no-record")
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    out.mkdir(parents=True, exist_ok=True)  # a run refused before it started (exit 2) made no OUT
    (out / "faults-run.log").write_text(p.stdout + p.stderr)
    return p.returncode, time.monotonic() - t0


def _refusal(out: Path) -> str:
    """The last line the run printed (a refused run says why in one line: a capacity refusal, a bad config)."""
    log = out / "faults-run.log"
    lines = log.read_text().strip().splitlines() if log.exists() else []
    return lines[-1][:300] if lines else ""


def measure(row: Row, out: Path, rc: int, clock: str = "world") -> dict[str, Any]:
    """The row's measured times and checks from its logs (bounds of that clock)."""
    det_bound, react_bound = row.bounds(clock)
    res: dict[str, Any] = {"row": row.name, "inject": row.inject, "rc": rc, "misses": [], "detect_ms": None,
                           "react_ms": None}
    miss = res["misses"]
    cj, ej = out / "controller" / "controller.json", out / "emulator" / "emulator.json"
    cinfo = json.loads(cj.read_text()) if cj.exists() else None
    einfo = json.loads(ej.read_text()) if ej.exists() else None
    cev, eev, lev = _events(cj), _events(ej), _events(out / "injections.json")
    t_inj = _first(eev + lev, "inject ")
    if rc != 0:
        miss.append(f"run exit code {rc}" + (f": {why}" if (why := _refusal(out)) else ""))
    if t_inj is None:
        miss.append("no injection event logged")
        return res
    res["inject_event"] = next(text for _, text in sorted(eev + lev) if "inject " in text)
    early = _first(cev, "-> FAULT")
    res["faulted_early"] = early is not None and early < t_inj
    # a counted row is still proved after a natural fault (frames are classified and counted in every state);
    # a timed row and the recorder row are not: run again
    if res["faulted_early"] and (row.counter is None or row.det_bound_ms is not None):
        res["faulted_before_injection"] = True
        miss.append("controller faulted before the injection (a host stall); row not exercised")
        return res
    t_fault = _first(cev, "-> FAULT", after=t_inj)
    res["faulted"] = t_fault is not None
    res["fault_reason"] = next((x.split(": ", 1)[-1] for t, x in cev if "-> FAULT" in x and t >= t_inj), None)
    if res["faulted_early"]:
        t_fault = None
    if row.reason is not None and t_fault is not None and row.reason not in (res["fault_reason"] or ""):
        if any(x in (res["fault_reason"] or "") for x in ("encoder periods missed", "host stall")):
            # a host stall faulted the controller first, before the fault under test could be detected
            res["faulted_before_injection"] = True
            miss.append(f"a host stall faulted the controller before the detection ({res['fault_reason']}); "
                        "row not exercised")
            return res
        miss.append(f"faulted for another reason: {res['fault_reason']}")
    t_wd = _first(eev, "watchdog tripped", after=t_inj)
    kind = row.inject.split("@")[0].split(":")[0]
    t_det = t_wd if row.detect_by == "watchdog" else t_fault
    if det_bound is not None:
        if t_det is None:
            miss.append("not detected")
        else:
            res["detect_ms"] = (t_det - t_inj) * 1e3
            judged = res["detect_ms"]
            if clock == "world" and row.detect_by != "watchdog" and cinfo is not None:
                # the world clock's bounds are silence the controller observed AWAKE (docs/hil.md): its own
                # stalls inside the window are not the emulator's silence, and are reported apart
                res["own_stall_ms"] = _overlap_ms(cinfo.get("own_stalls", []), t_inj, t_det)
                judged -= res["own_stall_ms"]
            elif clock == "world" and row.detect_by == "watchdog" and einfo is not None:
                # the drive's watchdog counts world time: the world pauses (the emulator descheduled) inside
                # the window are not silence the drive saw, and are reported apart (a CI run: 41 ms, 21 of them
                # world pauses, reaction 19.5 ms of truth time)
                res["own_stall_ms"] = _overlap_ms(einfo.get("world_clock", {}).get("pause_list", []), t_inj, t_det)
                judged -= res["own_stall_ms"]
            res["judged_ms"] = judged  # the figure held against the bound
            if judged > det_bound + HOST_MS:
                # a stall inside the window (the world paused, or the controller stalled): the sub-threshold
                # lateness around it is not all excluded, so the row proves nothing and is run again (RETRIES)
                res["host_disturbed"] = bool(res.get("own_stall_ms"))
                whose = "world pauses" if row.detect_by == "watchdog" else "the controller's own stalls"
                miss.append(f"detection {judged:.2f} ms > {det_bound:g} + {HOST_MS:g} ms"
                            + (f" ({res['own_stall_ms']:.1f} ms of {whose} excluded)" if res.get("own_stall_ms")
                               else ""))
    if react_bound is not None and einfo is not None:
        truth = np.load(out / "emulator" / "emulator.npy")
        ti = {n: i for i, n in enumerate(TRUTH_COLUMNS)}
        t_start = _first(eev, "plant started")
        if t_start is None or len(truth) == 0:
            miss.append("no truth rows")
        else:
            ep = t_start + truth[:, ti["t"]]
            before = (ep < t_inj) & (truth[:, ti["t"]] > 0)
            if not before.any() or (truth[before][-1, ti["tau1"]] == 0.0 and truth[before][-1, ti["tau2"]] == 0.0):
                res["faulted_before_injection"] = True
                miss.append("applied torque already zero before the injection (a host stall); row not exercised")
                return res
            zero = (truth[:, ti["tau1"]] == 0.0) & (truth[:, ti["tau2"]] == 0.0) & (ep >= t_inj)
            if not zero.any():
                miss.append("applied torque never went to zero")
            else:
                res["react_ms"] = float(ep[np.argmax(zero)] - t_inj) * 1e3
                # sampled once per period: the zero shows at the next sample, up to one period later
                if res["react_ms"] > react_bound + T * 1e3 + HOST_MS:
                    miss.append(f"reaction {res['react_ms']:.2f} ms > {react_bound:g} + 1 sample + "
                                f"{HOST_MS:g} ms")
                if not zero[np.argmax(zero):].all() and row.expect_fault:
                    miss.append("applied torque came back after the fault")
    if cinfo is not None:
        cc = cinfo["counters"]
        if row.counter is not None:
            counts = (einfo or {}).get("counters", {}) if row.counter_side == "emulator" else cc
            n_inj = (einfo or {}).get("injected", {}).get(kind, 0)
            res["injected"] = n_inj
            res["detected"] = counts.get(row.counter, 0)
            if n_inj == 0:
                miss.append("nothing injected")
            elif res["detected"] < n_inj:
                miss.append(f"{row.counter_side} {row.counter} {res['detected']} < {n_inj} injected")
        if row.expect_fault:
            if cinfo["final_state"] != "FAULT":
                miss.append(f"controller final state {cinfo['final_state']}, not FAULT")
            if t_fault is not None and _first(cev, "-> ENABLED", after=t_fault) is not None:
                miss.append("controller left FAULT without a re-enable")
        ticks = np.load(out / "controller" / "controller.npy")
        from firmware_py.runtime import TICK_COLUMNS

        ci = {n: i for i, n in enumerate(TICK_COLUMNS)}
        law = ticks[ticks[:, ci["sample_index"]] >= 0]
        res["max_age_ms"] = float(law[:, ci["rx_age_s"]].max() * 1e3) if len(law) else None
        if len(law) and law[:, ci["rx_age_s"]].max() > MAX_AGE_S:
            miss.append(f"torque computed from data {res['max_age_ms']:.2f} ms old")
        res["final_state"] = cinfo["final_state"]
    elif kind != "kill-controller":
        miss.append("no controller log")
    return res


def _overlap_ms(spans: list, t_from: float, t_to: float) -> float:
    """How much of (epoch start, length s) spans lies inside [t_from, t_to], in ms."""
    return 1e3 * sum(max(0.0, min(t0 + d, t_to) - max(t0, t_from)) for t0, d in spans)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(results: list[dict[str, Any]], clock: str = "world") -> str:
    lines = ["| fault | injected as | detection [ms] (bound) | reaction [ms] (bound) | frames injected / detected | "
             "max sample age used [ms] | verdict |", "|---|---|---|---|---|---|---|"]
    for r, row in results:
        name = row.name + (f" ({r['attempts']} attempts)" if r.get("attempts", 1) > 1 else "")
        det_bound, react_bound = row.bounds(clock)
        db = "counted" if det_bound is None else f"{det_bound:g}+{HOST_MS:g}"
        rb = "-" if react_bound is None else f"{react_bound:g}+1 sample+{HOST_MS:g}"
        cnt = f"{r.get('injected')} / {r.get('detected')}" if "injected" in r else "-"
        verdict = "ok" if not r["misses"] else "MISS: " + "; ".join(r["misses"])
        kind = "of world time" if row.detect_by == "watchdog" else "awake"
        det = _fmt(r["detect_ms"]) + (f", {r['detect_ms'] - r['own_stall_ms']:.2f} {kind}" if r.get("own_stall_ms")
                                      else "")
        lines.append(f"| {name} | `{row.inject}` | {det} ({db}) | {_fmt(r['react_ms'])} ({rb}) | "
                     f"{cnt} | {_fmt(r.get('max_age_ms'))} | {verdict} |")
    return "\n".join(lines)


def cmd_faults(args: Any) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in ROWS if not args.only or any(o in r.inject for o in args.only)]
    if getattr(args, "profile", "all") == "cia402":
        rows = []
    clock = getattr(args, "clock", "world")
    results = []
    t0 = time.monotonic()
    from tools.hil import faults_cia402

    cia_rows = [] if getattr(args, "profile", "all") == "bsm-hil" else faults_cia402.selected(args.only)
    with bar(len(rows) + len(cia_rows), "faults", args.quiet, getattr(args, "progress", False), unit="row") as b:
        for i, row in enumerate(rows):
            d = out / f"row{i:02d}"
            b.set_postfix_str(row.inject, refresh=True)
            for attempt in range(1, RETRIES + 1):  # a natural host-stall fault before the injection: run it again
                rc, wall = _run(row, d, args.bus, clock)
                r = measure(row, d, rc, clock)
                r["wall_s"], r["attempts"] = wall, attempt
                if not (r.get("faulted_before_injection") or r.get("host_disturbed")):
                    break
            results.append((r, row))
            if not args.quiet:
                verdict = "ok" if not r["misses"] else "MISS " + "; ".join(r["misses"])
                say(f"[{i + 1}/{len(rows)}] {row.name}: {verdict} ({wall:.1f} s)")
            b.update(1)
        cia = faults_cia402.run_rows(out, args.bus, cia_rows, args.quiet, b) if cia_rows else []
    text = "\n\n".join(t for t in (table(results, clock) if results else "",
                                    faults_cia402.table(cia) if cia else "") if t)
    (out / "faults.md").write_text(text + "\n")
    (out / "faults.json").write_text(json.dumps([r for r, _ in results], indent=1) + "\n")
    (out / "faults_cia402.json").write_text(json.dumps([r for r, _ in cia], indent=1) + "\n")
    missed = [r for r, _ in results + cia if r["misses"]]
    print(text)
    print(f"{len(results) + len(cia) - len(missed)}/{len(results) + len(cia)} rows met their bounds "
          f"({time.monotonic() - t0:.1f} s); wrote {out / 'faults.md'}, faults.json and faults_cia402.json")
    return 1 if missed else 0
