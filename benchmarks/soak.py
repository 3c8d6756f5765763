"""Soak: one long realtime `bsm-hil run` (default 10 min of config/digital-1k.yaml at 1 kHz), not in CI.

Samples the resident memory (VmRSS, /proc) of the controller, the emulator and the recorder every few seconds;
the growth is measured from the end of a warm-up (10 % of the run, at least 10 s) to the end. Pass: growth
< 1 MB per process and, from hil.json, no encoder or torque frame lost in transport. Reported apart ("not
quiet"): samples the emulator skipped in its own stalls and a controller fault they caused (by design).
Writes OUT/soak.json and prints a report.
Usage: python benchmarks/soak.py [--duration S] [--out DIR] [--bus auto]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODULES = {"controller": "firmware_py", "emulator": "plant_emulator", "recorder": "tools.recording.recorder",
           # the recorder is two processes: receiver and writer (python -m tools.recording.record_writer --writer)
           "recorder-writer": "tools.recording.record_writer"}


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _tree(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        seen.append(p)
        todo += _children(p)
    return seen


def _find(pid: int) -> dict[str, int]:
    found = {}
    for p in _tree(pid):
        try:
            argv = Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        for name, mod in MODULES.items():
            if b"-m" in argv and mod.encode() in argv and (b"--writer" in argv) == name.endswith("-writer"):
                found[name] = p
    return found


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _steal_s() -> float | None:
    """CPU time the hypervisor took from this VM (all CPUs, /proc/stat steal column) [s]."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--out", default="out/soak")
    ap.add_argument("--bus", default="auto")
    ap.add_argument("--every", type=float, default=2.0, help="memory sample interval [s]")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", str(ROOT / "config" / "digital-1k.yaml"),
           "--duration", str(a.duration), "--bus", a.bus, "--out", str(out), "--no-plots", "--quiet"]
    t0 = time.monotonic()
    steal0 = _steal_s()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    warm = max(10.0, 0.1 * a.duration)
    samples: dict[str, list[tuple[float, int]]] = {k: [] for k in MODULES}
    pids: dict[str, int] = {}
    while proc.poll() is None:
        time.sleep(a.every)
        t = time.monotonic() - t0
        if len(pids) < len(MODULES):
            pids.update(_find(proc.pid))
        for name, pid in pids.items():
            kb = _rss_kb(pid)
            if kb is not None and t < a.duration:  # not while the processes write their logs at the end
                samples[name].append((t, kb))
    log = proc.stdout.read()
    steal1 = _steal_s()
    report: dict = {"duration_s": a.duration, "wall_s": round(time.monotonic() - t0, 1), "exit": proc.returncode,
                    "warmup_s": warm, "memory_kb": {}, "pass": True, "reasons": [],
                    "vm_steal_s": None if steal0 is None or steal1 is None else round(steal1 - steal0, 2),
                    "rss_series_kb": {k: [(round(t, 1), kb) for t, kb in v] for k, v in samples.items()}}
    for name, s in samples.items():
        after = [kb for t, kb in s if t >= warm]
        if len(after) < 2:
            report["reasons"].append(f"{name}: too few memory samples after the warm-up")
            report["pass"] = False
            continue
        growth = after[-1] - after[0]
        report["memory_kb"][name] = {"at_warmup": after[0], "end": after[-1], "max": max(after), "growth": growth}
        if growth >= 1024:
            report["pass"] = False
            report["reasons"].append(f"{name}: RSS grew {growth} kB >= 1 MB")
    hil_path = out / "hil.json"
    if hil_path.exists():
        hil = json.loads(hil_path.read_text())
        e, tq = hil["encoder_frames"], hil["torque_frames"]
        report.update(encoder_frames=e, torque_frames=tq, overruns=hil["overruns"],
                      final_state=hil["controller"]["final_state"], host_stalls=hil.get("host_stalls"),
                      duration_covered_s=hil.get("duration_covered_s"), wake_lateness_us=hil["wake_lateness_us"])
        # lost in transport: sent but never received (every received frame is accepted or rejected for a reason);
        # apart from that, samples the emulator never sent because it stalled itself (counter gaps, not losses)
        enc_transport = e["sent"] - e["accepted"] - e["bad_crc"] - e["repeat"]
        skipped = (hil.get("host_stalls") or {}).get("emulator_samples_skipped", 0)
        report["transport_lost"] = {"encoder": enc_transport, "torque": tq["lost"]}
        report["emulator_samples_skipped"] = skipped
        if enc_transport or tq["lost"]:
            report["pass"] = False
            report["reasons"].append(f"frames lost in transport: encoder {enc_transport}, torque {tq['lost']}")
        quiet = []
        if skipped:
            quiet.append(f"the emulator skipped {skipped} samples in its own stalls (counted as gaps: encoder "
                         f"'lost' {e['lost']})")
        if hil["controller"]["final_state"] == "FAULT":
            why = next((x for _, x in reversed(hil["controller"]["events"]) if "-> FAULT" in x), "")
            quiet.append(f"the controller faulted, as designed on missed samples ({why})")
        report["machine_quiet"] = not quiet
        report["not_quiet"] = quiet
    else:
        report["pass"] = False
        report["reasons"].append("no hil.json: " + " | ".join(log.strip().splitlines()[-3:]))
    (out / "soak.json").write_text(json.dumps(report, indent=1) + "\n")
    verdict = "PASS" if report["pass"] else "FAIL"
    if report["pass"] and not report.get("machine_quiet", True):
        verdict += " on memory and transport; the machine was NOT QUIET (the no-stall half is not shown)"
    print(f"soak {a.duration:g} s realtime at 1 kHz: {verdict}")
    for name, m in report["memory_kb"].items():
        print(f"  {name}: RSS {m['at_warmup']} kB after warm-up -> {m['end']} kB at the end (growth {m['growth']} kB)")
    if "encoder_frames" in report:
        e, tq = report["encoder_frames"], report["torque_frames"]
        print(f"  encoder frames sent {e['sent']} accepted {e['accepted']} lost {e['lost']}; torque sent {tq['sent']} "
              f"lost {tq['lost']}; overruns {report['overruns']}; final state {report['final_state']}; "
              f"law ran {report['duration_covered_s']} s")
    if report["vm_steal_s"] is not None:
        print(f"  CPU time stolen from this VM by its host during the run: {report['vm_steal_s']} s")
    for r in report.get("not_quiet", []):
        print(f"  not quiet: {r}")
    for r in report["reasons"]:
        print(f"  FAIL: {r}")
    return 0 if report["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
