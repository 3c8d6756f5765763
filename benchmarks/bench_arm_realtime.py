"""The N-joint arm realtime over the bus: M consecutive `bsm-hil run` of an arm scenario (default the 6-DOF
config/arm/ur5-1k.yaml at --ctrl-hz 500, udp-netns, the bsm-hil arm profile: 3 frame groups each way, 41 % of
1 Mbit/s) with cyclictest beside each run (benchmarks/bench_realtime_runs.py's settings). Prints per run the
verdict, misses, world pauses, tick work and the worst margin per joint, and the recorder's CPU and run.mcap's size
per second (`--no-record`: without the recorder, for a side-by-side), how many samples had an answer acting
late (from the logs, `--read DIR...` for runs already made, by any tree), then `N/M held`. Nothing asserted.

Usage: python benchmarks/bench_arm_realtime.py [--runs 10] [--duration 20] [--ctrl-hz 500] [--can-fd] [--config F]
       [--no-record] [--read DIR ...]
       (--ctrl-hz 0 --can-fd: the scenario's 1 kHz over CAN FD)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime_runs import read_cyclictest, start_cyclictest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def answers_late(run: Path) -> str:
    """From the run's logs alone (any tree's): per emulator row m (the truth at sample m and the torque acting after
    it), how many of the controller's answers it is behind (0: the answer to the last sample the controller used,
    as in the sim). Up to the controller's fault, if any. Why here: the emulator used to apply answers a period or
    tens of periods late with no counter showing it (docs/arm.md, section 4b)."""
    import numpy as np

    try:
        c = np.load(run / "controller" / "controller.npy")
        e = np.load(run / "emulator" / "emulator.npy")
    except (OSError, ValueError):
        return "answers late: no logs"
    n = (e.shape[1] - 1) // 3
    if len(c) == 0:
        return "answers late: no ticks"
    faulted = np.nonzero(c[:, 4 * n + 1] > 0)[0]
    c = c[: faulted[0]] if len(faulted) else c
    ks, tau = c[:, 0].astype(int), c[:, 1 + 3 * n: 1 + 4 * n]
    behind = []
    for m in range(2, min(len(e), int(ks[-1]) + 2)):
        i = int(np.searchsorted(ks, m - 1, side="right")) - 1  # the last answer before sample m
        if i < 0:
            continue
        lag = 0
        for j in range(n):
            back = 0
            while i - back >= 0 and back < 200 and tau[i - back, j] != e[m, 1 + 2 * n + j]:
                back += 1
            lag = max(lag, back)
        behind.append(lag)
    b = np.array(behind)
    return (f"answers acting late: {int(np.sum(b > 0))} of {len(b)} samples, max {int(b.max())} periods behind"
            if len(b) else "answers late: none compared")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--ctrl-hz", type=float, default=500.0, help="0: the scenario's own rate")
    ap.add_argument("--can-fd", action="store_true", help="one CAN FD frame each way (the scenario's 1 kHz fits)")
    ap.add_argument("--config", default="config/arm/ur5-1k.yaml")
    ap.add_argument("--out", default="/tmp/bench-arm-rt")
    ap.add_argument("--no-record", action="store_true", help="without the recorder (run.mcap)")
    ap.add_argument("--read", nargs="*", help="only read these run directories (another tree's too): answers late")
    a = ap.parse_args()
    if a.read is not None:
        for d in a.read:
            print(f"{d}: {answers_late(Path(d))}")
        return 0
    out = Path(a.out)
    print(f"{a.runs} x bsm-hil run --config {a.config} --ctrl-hz {a.ctrl_hz:g}{' --can-fd' * a.can_fd} "
          f"--duration {a.duration:g} "
          f"({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, load {os.getloadavg()[0]:.2f})", flush=True)
    held = 0
    for i in range(a.runs):
        run = out / f"run{i:02d}"
        ct = start_cyclictest(a.duration + 3)
        p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", a.config,
                            *(["--ctrl-hz", str(a.ctrl_hz)] if a.ctrl_hz else []),
                            *(["--can-fd"] if a.can_fd else []), *(["--no-record"] if a.no_record else []),
                            "--duration", str(a.duration), "--timing", "realtime",
                            "--bus", "udp-netns", "--out", str(run), "--no-plots", "--quiet"], cwd=ROOT,
                           capture_output=True, text=True, timeout=10 * a.duration + 120)
        cyc = read_cyclictest(ct)
        try:
            hil = json.loads((run / "hil.json").read_text())
            m = json.loads((run / "metrics.json").read_text())
        except (OSError, ValueError):
            print(f"run {i}: no hil.json (exit {p.returncode}): {(p.stderr or p.stdout).strip()[-300:]}")
            continue
        held += hil["verdict"] == "HELD"
        c, e, w = hil["controller"], hil["emulator"], hil["tick_work_us"]
        worst = [max(j["margin_delta1"], j["margin_delta2"], j["margin_s"]) for j in m["joints"]]
        cyc_txt = cyc if isinstance(cyc, str) else f"cyclictest p99 {cyc['p99']:.0f} us max {cyc['max']:.0f} us"
        r = hil.get("recorder")
        if r:  # the recorder's two processes' CPU over the run, and the file's size per second of world time
            rx, wr = r["receive_cpu_s"], r["writer_cpu_s"]
            mb_s = (run / "run.mcap").stat().st_size / 1e6 / hil["duration_covered_s"]
            cyc_txt += (f"; recorder CPU {rx + wr:.2f} s (receive {rx:.2f}, writer {wr:.2f}) in "
                        f"{r['duration_s']:.1f} s, run.mcap {mb_s:.3f} MB/s")
        print(f"run {i}: {hil['verdict']}, {hil['duration_covered_s']:.2f} s, fault {c['fault']}, misses "
              f"{c['misses'] + c['lost']}, {e['world_pauses']} world pauses ({e['world_paused_s'] * 1e3:.1f} ms"
              + (f", longest {e['longest_world_pause_s'] * 1e3:.1f}" if "longest_world_pause_s" in e else "")
              + f"), {e['watchdog_trips']} watchdog trips, "
              + (f"{e['torques_late']} torques late (max {e['torque_late_max_s'] * 1e6:.0f} us), "
                 if "torques_late" in e else "")
              + (f"{e['rollbacks']} rollbacks, " if "rollbacks" in e else "")
              + f"{answers_late(run)}, "
              f"tick work p50 {w['median']:.0f} max {w['max']:.0f} us; worst margin per joint "
              + " ".join(f"{x:.2f}" for x in worst) + f"; {cyc_txt}", flush=True)
    print(f"{held}/{a.runs} runs of {a.duration:g} s held every constraint")
    return 0


if __name__ == "__main__":
    sys.exit(main())
