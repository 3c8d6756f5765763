"""The report of a `bsm-hil run` (tools.hil.launcher): joins the controller's tick log with the emulator's truth into
sim's outputs plus hil.json (timing, frames, counters, host stalls, the world clock, CPU), and prints the summary."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from can_dbc import codec
from can_dbc.transport import BusSpec
from firmware_py.runtime import TICK_COLUMNS
from hil_contracts.scenario import Scenario
from plant_emulator.process import TRUTH_COLUMNS
from tools.analysis.stats import stats
from tools.hil.diskspace import disk_full_line
from tools.hil.locks import describe
from tools.hil.stalls import find_stalls, stall_line, who_stalled, world_line
from tools.sim.metrics import compute_metrics, settings
from tools.sim.report import verdict_table, write_sim_outputs
from tools.sim.simulator import COLUMNS, SimResult

LAUNCHER_SENT: dict[str, int] = {"enable": 0, "estop": 0}  # frames this launcher put on the bus (for hil.json)
LAUNCHER_CPU: dict[str, float] = {}  # user+sys of this launcher (supervise_s) and of the whole tree (tree_s)
T_START = time.monotonic()


def _load(out: Path, name: str) -> tuple[np.ndarray, dict]:
    info = json.loads((out / f"{name}.json").read_text())
    return np.load(out / f"{name}.npy"), info


def join_logs(sc: Scenario, ctrl: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """One row per controller tick that ran the law, in sim's COLUMNS, truth joined by sample index (a sample
    index the emulator logged twice: its last row). By sorted search, not a dict and a Python loop over every tick:
    the same values (copied, never computed), ~50x less CPU on a 20 s run's 20 k ticks."""
    ci = {n: i for i, n in enumerate(TICK_COLUMNS)}
    ti = {n: i for i, n in enumerate(TRUTH_COLUMNS)}
    used = ctrl[ctrl[:, ci["sample_index"]] >= 0]
    keys = truth[:, ti["index"]].astype(np.int64)  # int(), as the logs' indices were written: truncation
    order = np.argsort(keys, kind="stable")  # equal keys keep their order: the rightmost is the last logged
    sk = keys[order]
    want = used[:, ci["sample_index"]].astype(np.int64)
    pos = np.searchsorted(sk, want, side="right") - 1
    found = pos >= 0
    found[found] = sk[pos[found]] == want[found]
    used, tr = used[found], truth[order[pos[found]]]
    cols = [used[:, ci["t"]], tr[:, ti["q1"]], tr[:, ti["q2"]], tr[:, ti["dq1"]], tr[:, ti["dq2"]], used[:, ci["qd1"]],
            used[:, ci["qd2"]], used[:, ci["dq1_hat"]], used[:, ci["dq2_hat"]], used[:, ci["s1"]], used[:, ci["s2"]],
            tr[:, ti["tau1"]], tr[:, ti["tau2"]]]
    return np.column_stack(cols).astype(float).reshape(-1, len(COLUMNS))


def measured_series(ctrl: np.ndarray) -> np.ndarray:
    """A real drive has no ground truth: one row per tick that ran the law with the measured positions, the
    true-velocity columns NaN and the torque the controller sent (sim's COLUMNS)."""
    ci = {n: i for i, n in enumerate(TICK_COLUMNS)}
    used = ctrl[ctrl[:, ci["sample_index"]] >= 0]
    nan = np.full(len(used), np.nan)
    cols = {"t": used[:, ci["t"]], "q1": used[:, ci["q1"]], "q2": used[:, ci["q2"]], "dq1": nan, "dq2": nan}
    for name in COLUMNS:
        if name not in cols:
            cols[name] = used[:, ci[name]]
    return np.column_stack([cols[n] for n in COLUMNS]).reshape(-1, len(COLUMNS))


def cpu_section(cinfo: dict, einfo: dict, recorder: dict[str, Any] | None) -> dict[str, Any]:
    """user+sys per process over the launcher's wall time (start-up included), and the whole tree's."""
    wall = LAUNCHER_CPU.get("tree_wall_s")
    per = {"controller": cinfo.get("cpu_s"), "emulator": einfo.get("cpu_s"),
           "launcher": LAUNCHER_CPU.get("supervise_s")}
    if recorder:
        per["recorder receive"], per["recorder writer"] = recorder.get("receive_cpu_s"), recorder.get("writer_cpu_s")
    res: dict[str, Any] = {"per_process_s": per, "tree_s": LAUNCHER_CPU.get("tree_s"), "tree_wall_s": wall}
    if wall:
        res["tree_cores"] = LAUNCHER_CPU["tree_s"] / wall
        res["per_process_cores"] = {k: v / wall for k, v in per.items() if v is not None}
    if "at_enable_s" in LAUNCHER_CPU:  # the launcher while it supervises (its start-up and calibration apart)
        run_wall = LAUNCHER_CPU["t_stop"] - LAUNCHER_CPU["t_enable"]
        res["launcher_supervising_cores"] = (LAUNCHER_CPU["supervise_s"] - LAUNCHER_CPU["at_enable_s"]) / run_wall
        res["launcher_startup_s"] = LAUNCHER_CPU["at_enable_s"]
    return res


def _percentiles(x: np.ndarray) -> dict[str, float]:
    """hil.json's timing figures: the analysis' own statistics (tools.analysis.stats), its percentiles only."""
    s = stats(x)
    return {k: s[k] for k in ("p50", "p90", "p99", "p99.9", "max")} if s["n"] else {}


def _metrics_intact(path: Path) -> bool:
    try:
        json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return True


def recorder_stats(out: Path, said: dict[str, Any] | None) -> dict[str, Any] | None:
    """The recorder's statistics: OUT/recorder.json, or (a full disk) what its process printed on stdout."""
    try:
        return json.loads((out / "recorder.json").read_text())
    except (OSError, ValueError):
        return said


def _starved_note(hil: dict[str, Any]) -> str:
    """'the controller was starved: ...' when it waited for its CPU long enough, or shared it with another run."""
    s = hil.get("scheduling", {})
    shared = hil.get("shared_with_runs") or []
    if not s.get("controller_starved") and not shared:
        return ""
    wait = s.get("controller", {}).get("run_queue_wait_ms")
    parts = []
    if s.get("controller_starved"):
        parts.append(f"waited {wait:.0f} ms of {s.get('run_s', 0):.1f} s runnable for CPU {hil.get('loop_cpu')} "
                     f"({s['controller']['involuntary_switches']} involuntary switches)")
    if shared:
        parts.append(f"that CPU also ran the loop of another realtime run ({'; '.join(map(describe, shared))})")
    return "the controller was starved: " + "; ".join(parts) + "; read the verdict as the host's, not the law's"


def _fault_reason(cinfo: dict) -> str:
    """The first FAULT's reason from the controller's events (one line: the event texts are one line each)."""
    return next((t.split(": ", 1)[-1] for _, t in cinfo.get("events", []) if "-> FAULT" in t), "")


def write_whole(path: Path, text: str, missing: dict[str, str]) -> None:
    """A small output, whole or not at all (a full disk: the partial file removed, its name in `missing`)."""
    try:
        path.write_text(text)
    except OSError as e:
        path.unlink(missing_ok=True)
        missing[path.name] = e.strerror or str(e)


def report(out: Path, sc: Scenario, args: Any, spec: BusSpec, interrupted: bool, external: bool = False,
           recorder: dict[str, Any] | None = None, placement: dict[str, Any] | None = None,
           missing: dict[str, str] | None = None) -> int:
    """hil.json and sim's outputs, the summary printed from memory (also when the disk is full: what could not be
    written is named in one line at the end, exit 1). `recorder`: the recorder's statistics (recorder.json);
    `placement`: the loop's CPU, the other runs sharing it and the scheduler's view (tools/hil/placement.py);
    `missing`: the launcher's own outputs it could not write."""
    missing = dict(missing or {})
    try:
        ctrl, cinfo = _load(out / "controller", "controller")
        if external:  # a real drive: its counters and truth are not ours to read
            einfo = {"counters": {}, "events": [], "completed": None}
            series = measured_series(ctrl)
        else:
            truth, einfo = _load(out / "emulator", "emulator")
            series = join_logs(sc, ctrl, truth)
    except (OSError, ValueError) as e:  # a log the process could not write (it said why): no verdict from here
        name = getattr(e, "filename", None) or str(e)
        full = disk_full_line(out, recorder, {**missing, Path(name).name if name else "a log": "not written by its "
                                                                                             "process"})
        print(f"bsm-hil: cannot judge the run: {Path(name).name} is missing or unreadable"
              + (f" ({e.strerror})" if getattr(e, "strerror", None) else "") + "; no report", file=sys.stderr)
        if full:
            print(full, file=sys.stderr)
        return 130 if interrupted else 1  # a signal during the start-up: the process it stopped wrote nothing
    if len(series) == 0:
        why = _fault_reason(cinfo)
        # still a hil.json (a signal during the start-up on a loaded host, or a fault before the first enabled
        # tick): what the processes did is kept, and the verdict says that nothing was judged
        write_whole(out / "hil.json", json.dumps({
            "bus": str(spec), "timing": args.timing, "interrupted": interrupted, "ticks_with_law": 0,
            "verdict": "NOT JUDGED", "verdict_note": "the controller never ran the law (no enabled ticks)",
            "controller": {"final_state": cinfo["final_state"], "fault_bits": codec.fault_names(cinfo["fault_bits"]),
                           "events": cinfo["events"]},
            "emulator": {"events": einfo["events"], "completed": einfo["completed"]}}, indent=1) + "\n", missing)
        print("bsm-hil: the controller never ran the law (no enabled ticks)"
              + (f": FAULT: {why}" if why else "; see controller.json")
              + ("; interrupted during the start-up" if interrupted else ""), file=sys.stderr)
        return 130 if interrupted else 1
    ci = {n: i for i, n in enumerate(TICK_COLUMNS)}
    lat_us = ctrl[:, ci["lateness_ns"]] / 1e3
    work_us = ctrl[:, ci["work_ns"]] / 1e3
    cc, ec = cinfo["counters"], einfo["counters"]
    res = SimResult(sc, series, tuple(cinfo.get("barrier_hits", (0, 0))), 0, 0.0, ground_truth=not external)
    metrics = {"settings": settings(res), **compute_metrics(res)}  # in memory: the verdict never needs the disk
    hil = {
        "bus": str(spec), "timing": args.timing, "interrupted": interrupted,
        "ticks_with_law": int(len(series)),
        "wake_lateness_us": _percentiles(lat_us) if args.timing == "realtime" else {},
        "work_us": _percentiles(work_us),
        "overruns": cinfo["overruns"],
        "drive": "external" if external else "emulated",
        "encoder_frames": {"sent": ec.get("encoder_sent"), "accepted": cc["encoder_ok"], "lost": cc["encoder_lost"],
                           "bad_crc": cc["encoder_bad_crc"], "repeat": cc["encoder_repeat"],
                           "stale": cc["encoder_stale"], "superseded": cc["encoder_superseded"],
                           "controller_misses": cc["misses"]},
        "torque_frames": {"sent": cc["torque_sent"], "accepted_enabled": ec.get("torque_ok"),
                          "lost": ec.get("torque_lost"), "bad_crc": ec.get("torque_bad_crc"),
                          "repeat": ec.get("torque_repeat"), "wrong_echo": ec.get("torque_wrong_echo")},
        "status_frames": {"ctrl_sent": cc["status_sent"], "emu_sent": ec.get("status_sent")},
        "launcher_frames": dict(LAUNCHER_SENT),
        "watchdog_trips": ec.get("watchdog_trips"),
        "controller": {"final_state": cinfo["final_state"], "fault_bits": codec.fault_names(cinfo["fault_bits"]),
                       "events": cinfo["events"], "rt_setup": cinfo["rt_setup"],
                       **({"drive_io": cinfo["drive_io"]} if "drive_io" in cinfo else {})},
        "emulator": {"events": einfo["events"], "completed": einfo["completed"],
                     **{k: einfo[k] for k in ("nodes", "sample_late_max_ms") if k in einfo}},
    }
    period = cinfo["period_s"]
    covered = float(series[-1, 0]) + period if len(series) else 0.0  # the law's last tick covers one period
    judged = covered >= sc.run.duration_s - 0.5 * period
    held = metrics["all_constraints_held"]
    hil["duration_covered_s"] = covered
    hil["verdict"] = ("HELD" if held else "VIOLATED") if judged else "NOT JUDGED"
    hil.update(placement or {})
    starved = _starved_note(hil)
    if starved and (hil["verdict"] != "HELD" or cinfo["fault_bits"]):  # a verdict read against what the host did
        hil["verdict_note"] = starved
    if args.timing == "realtime":  # lockstep is immune to host stalls by construction
        hil["host_stalls"] = find_stalls(ctrl, period, ec, cinfo["final_state"], world=cinfo.get("clock") == "world")
        hil["clock"] = cinfo.get("clock", "wall")
        wc = einfo.get("world_clock")
        if wc is not None:
            hil["world"] = {k: v for k, v in wc.items() if k not in ("pause_list", "sync_pause_list")}
            hil["world"]["stalled"] = who_stalled(wc.get("pause_list", []), cinfo.get("own_stalls", []))
            hil["world"]["pause_list"] = wc.get("pause_list", [])[:50]
            if "sync_pause_list" in wc:  # cia402: the world waited for a late SYNC (the master's stall)
                hil["world"]["sync_pause_list"] = wc["sync_pause_list"][:50]
        hil["controller_own_stalls"] = cinfo.get("own_stalls_total", 0)
    hil["cpu"] = cpu_section(cinfo, einfo, recorder)
    if recorder:
        st = recorder
        hil["recording"] = {"file": "run.mcap", "frames": st.get("frames"), "frames_by_id": st.get("frames_by_id"),
                            "telemetry": st.get("telemetry"), "messages": st.get("messages"),
                            "queue_max": st.get("queue_max"), "bus_socket_drops": st.get("bus_socket_drops"),
                            "complete": "bus_socket_drops" in st,
                            "telemetry_dropped_by_senders": {"controller": cinfo.get("telemetry", {}).get("dropped"),
                                                             "emulator": einfo.get("telemetry", {}).get("dropped")}}
        if "write_error" in st:
            hil["recording"]["write_error"] = st["write_error"]
            hil["recording"]["messages_lost"] = st.get("messages_lost")
    # the small files first (the recorder left room for them), then the rest as far as the disk allows
    write_whole(out / "hil.json", json.dumps(hil, indent=1) + "\n", missing)
    try:
        summary = write_sim_outputs(out, {sc.controller.law: res}, plots=not args.no_plots)
    except OSError as e:
        for name in ("timeseries.csv", *(() if args.no_plots else ("figures",))):
            missing[name] = e.strerror or str(e)
        law = sc.controller.law
        summary = (f"{sc.name} {law.upper()} at {sc.controller.rate_hz:g} Hz, seed {sc.run.seed}: constraints "
                   f"{'HELD' if metrics['all_constraints_held'] else 'VIOLATED'}\n{verdict_table(metrics)}")
        (out / "timeseries.csv").unlink(missing_ok=True)
        if not _metrics_intact(out / "metrics.json"):
            write_whole(out / "metrics.json", json.dumps(metrics, indent=2) + "\n", missing)
    if not args.quiet:
        text = summary.split("\nwrote")[0].replace(" sim 0.00 s wall", "")
        if not judged:  # a verdict covers only what was observed
            text = text.replace("constraints HELD", "constraints NOT JUDGED").replace(
                "constraints VIOLATED", "constraints NOT JUDGED (violated within the part observed)")
            text = text.replace(" (on true velocity: ", f" (the law ran {covered:.2f} s of {sc.run.duration_s:g} s, "
                                f"{100 * covered / sc.run.duration_s:.1f} %; within it, on true velocity: ", 1)
        print(text)
        lat = hil["wake_lateness_us"]
        if lat:
            print(f"wake-up lateness [us]: p50 {lat['p50']:.1f}  p99 {lat['p99']:.1f}  p99.9 {lat['p99.9']:.1f}  "
                  f"max {lat['max']:.1f};  overruns {hil['overruns']}")
        w = hil["work_us"]
        print(f"tick work [us]: p50 {w['p50']:.1f}  p99 {w['p99']:.1f}  max {w['max']:.1f}")
        e, t = hil["encoder_frames"], hil["torque_frames"]
        if external:
            print(f"encoder frames: accepted {e['accepted']}, lost {e['lost']}, stale {e['stale']}, misses "
                  f"{e['controller_misses']};  torque frames sent {t['sent']} (the drive's side is not visible "
                  "from here: read its own counters)")
        else:
            print(f"encoder frames: sent {e['sent']}, accepted {e['accepted']}, lost {e['lost']}, stale {e['stale']}, "
                  f"misses {e['controller_misses']};  torque frames: sent {t['sent']}, applied "
                  f"{t['accepted_enabled']}, lost {t['lost']};  watchdog trips {hil['watchdog_trips']}")
        print(f"controller final state {cinfo['final_state']} {hil['controller']['fault_bits'] or ''}")
        if "host_stalls" in hil:
            print(stall_line(hil["host_stalls"]))
            if "world" in hil:
                print(world_line(hil["world"]))
            if not judged:
                print(f"NOTE: the law ran for {covered:.2f} s of {sc.run.duration_s:g} s; "
                      "the verdicts above cover only that part")
        if "verdict_note" in hil:
            print(f"NOTE: {hil['verdict_note']}")
        c = hil["cpu"]
        if c.get("tree_cores") is not None:
            print(f"CPU [cores]: whole tree {c['tree_cores']:.3f} (user+sys {c['tree_s']:.2f} s over "
                  f"{c['tree_wall_s']:.2f} s); " + ", ".join(f"{k} {v:.3f}" for k, v in c["per_process_cores"].items())
                  + (f" (supervising {c['launcher_supervising_cores']:.3f}, start-up {c['launcher_startup_s']:.2f} s)"
                     if "launcher_supervising_cores" in c else ""))
        if not missing:
            print(f"wrote metrics.json, timeseries.csv, hil.json and figures to {out}")
    full = disk_full_line(out, recorder, missing)
    if full:  # the disk filled up: what was kept, in one line; the run's own verdict was printed above
        print(full, file=sys.stderr)
    if interrupted:
        return 130
    if full:
        return 1
    if args.check and hil["verdict"] != "HELD":
        return 1
    faulted = hil.get("controller", {}).get("fault_bits") or []
    if (hil["verdict"] == "VIOLATED" or faulted) and not getattr(args, "no_fail", False):
        why = ("constraints VIOLATED" if hil["verdict"] == "VIOLATED"
               else f"controller FAULT {faulted}: {_fault_reason(cinfo)}")
        if "verdict_note" in hil:
            why += f", {hil['verdict_note']}"
        print(f"bsm-hil: exit 1: {why} (--no-fail exits 0 for a run that did not hold)", file=sys.stderr)
        return 1
    return 0
