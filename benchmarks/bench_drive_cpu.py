"""The controller's CPU in `bsm-hil run` of a drive profile, two trees side by side (issue 22 item 6).

A run's `cpu.per_process_s.controller` (hil.json) mixes the process' start-up and shut-down (imports, mlockall,
the SDO start-up, the output files: ~0.6 CPU-s here) with its periods. This prints both: that figure, and the
controller's steady CPU, read from the kernel's per-thread run time (/proc/PID/task/*/schedstat, ns: every thread,
OpenBLAS' included) over a window of the run (by default 10 s from 5 s after the controller process appeared).
The trees alternate (A B, B A, ...) so a loaded host weighs on both alike; quote the ratio, with the load printed
beside each run. No assertion: it prints.

Usage: python benchmarks/bench_drive_cpu.py --config config/cia402-two-axis.yaml --runs 3 \
           [--tree A=/work/base --tree B=.] [--duration 20] [--window 5:15]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stall_probe import _pid_of  # (benchmarks/: a script's own directory is first on sys.path)


def _run_ns(pid: int) -> int | None:
    """Run time of every thread of `pid` so far [ns] (None once it is gone)."""
    total = 0
    try:
        for t in os.listdir(f"/proc/{pid}/task"):
            total += int(Path(f"/proc/{pid}/task/{t}/schedstat").read_text().split()[0])
    except (OSError, ValueError):
        return None
    return total


def one_run(tree: Path, config: str, duration: float, window: tuple[float, float], out: Path) -> dict:
    load = os.getloadavg()[0]
    cmd = [str(tree / ".venv/bin/bsm-hil"), "run", "--config", config, "--duration", str(duration), "--out",
           str(out), "--no-plots", "--quiet", "--no-fail"]
    proc = subprocess.Popen(cmd, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    pid, steady = _pid_of(out / "controller", time.monotonic() + 60.0), None
    seen = time.monotonic()
    marks: list[tuple[float, int]] = []
    while proc.poll() is None:
        time.sleep(0.05)
        if pid is not None and len(marks) < 2 and time.monotonic() - seen >= window[len(marks)]:
            ns = _run_ns(pid)
            if ns is not None:
                marks.append((time.monotonic(), ns))
    err = proc.stderr.read() if proc.stderr else ""
    if len(marks) == 2:
        steady = (marks[1][1] - marks[0][1]) * 1e-9 / (marks[1][0] - marks[0][0])
    row = {"load": load, "steady_cores": steady, "rc": proc.returncode, "stderr": err.strip()[-160:]}
    try:
        cpu = json.loads((out / "hil.json").read_text())["cpu"]
        ctrl = json.loads((out / "controller" / "controller.json").read_text())
        row.update(run_cpu_s=cpu["per_process_s"]["controller"], run_cores=cpu["per_process_cores"]["controller"],
                   final_state=ctrl["final_state"], torque_frames=ctrl["counters"]["torque_sent"])
    except (OSError, KeyError, ValueError) as e:
        row["error"] = f"{type(e).__name__}: {e}"
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="config/cia402-two-axis.yaml")
    p.add_argument("--runs", type=int, default=3, help="runs per tree")
    p.add_argument("--tree", action="append", help="NAME=PATH of a checkout with its .venv (default: this one)")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--window", default="5:15", help="seconds after the controller appeared: FROM:TO")
    p.add_argument("--out", default=None, help="where the runs write (default: a temporary directory)")
    a = p.parse_args()
    trees = dict(t.split("=", 1) for t in (a.tree or [f"this={Path(__file__).resolve().parent.parent}"]))
    w0, w1 = (float(x) for x in a.window.split(":"))
    base = Path(a.out or tempfile.mkdtemp(prefix="bench-drive-cpu-"))
    names = list(trees)
    rows: dict[str, list[dict]] = {n: [] for n in names}
    for i in range(a.runs):
        for name in names if i % 2 == 0 else names[::-1]:
            r = one_run(Path(trees[name]).resolve(), a.config, a.duration, (w0, w1), base / f"{name}-{i}")
            rows[name].append(r)
            steady = "-" if r["steady_cores"] is None else f"{r['steady_cores']:.3f}"
            print(f"{time.strftime('%H:%M:%S')} {name} run {i}: load {r['load']:.1f}; controller steady {steady} core "
                  f"({w0:g}-{w1:g} s), whole run {r.get('run_cpu_s', float('nan')):.3f} CPU-s "
                  f"({r.get('run_cores', float('nan')):.3f} core); {r.get('final_state', r.get('error'))}, "
                  f"{r.get('torque_frames', '?')} torque frames" + (f"; {r['stderr']}" if "error" in r else ""),
                  flush=True)
    for name in names:
        s = [r["steady_cores"] for r in rows[name] if r["steady_cores"] is not None]
        c = [r["run_cpu_s"] for r in rows[name] if "run_cpu_s" in r]
        print(f"{name}: steady mean {sum(s) / max(1, len(s)):.3f} core over {len(s)} runs; whole run mean "
              f"{sum(c) / max(1, len(c)):.3f} CPU-s over {len(c)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
