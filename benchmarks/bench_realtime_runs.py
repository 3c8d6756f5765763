"""README command 1's scenario, N consecutive realtime runs: how many ran their whole duration and held every
constraint, with the host's own latency (cyclictest, run at the same time) beside each run.

Each run is `bsm-hil run --config config/digital-1k.yaml` (20 s, 1 kHz, udp-netns, recorded, world clock by
default; pass --clock wall for the strict mode). During each run cyclictest measures the host: one SCHED_FIFO 50
thread per CPU (below the loop's 80 / 70, above everything else), 1 ms interval. Printed per run: verdict, law
coverage, controller final state, world pauses / real-time factor / who stalled, CPU of the whole process tree
(user+sys / wall) and per process, and the latency chain (tools/analysis on run.mcap); then
`N/M ran the whole 20 s and held every constraint`, the CPU figure and the pooled latency percentiles.
Also per run: the CPU of the `bsm-hil run` command itself (user+sys of it and all its children, from the
kernel's rusage, over its wall time, start-up and report included: issue 22's measure).

`--hog` runs a CPU hog beside every run, as a user's laptop does: one busy process at normal priority
(SCHED_OTHER, nice 0, free to run on any CPU: not pinned), started before the first run and stopped after the
last; the share of a CPU it got is printed. The run's loop is at SCHED_FIFO on its own CPU and preempts it.
No timed assertion: this prints what the host did.

Usage: python benchmarks/bench_realtime_runs.py [--runs 10] [--duration 20] [--clock auto|world|wall]
       [--out /tmp/bench-rt] [--config config/digital-1k.yaml] [--hog]   (root; rt-tests for cyclictest)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def start_cyclictest(seconds: float) -> subprocess.Popen | str:
    exe = shutil.which("cyclictest")
    if exe is None:
        return "cyclictest not installed (apt-get install -y rt-tests)"
    return subprocess.Popen([exe, "-q", "-m", "-S", "-p", "50", "-i", "1000", "-D", f"{int(seconds)}",
                             "-h", "20000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_cyclictest(p: subprocess.Popen | str) -> dict[str, float] | str:
    if isinstance(p, str):
        return p
    out, err = p.communicate(timeout=120)
    counts: dict[int, int] = {}
    for line in out.splitlines():
        m = re.match(r"^(\d+)((?:\s+\d+)+)\s*$", line)
        if m:
            counts[int(m.group(1))] = sum(int(x) for x in m.group(2).split())
    mx = re.search(r"# Max Latencies:((?:\s+\d+)+)", out)
    if not counts:
        return f"cyclictest gave no histogram (exit {p.returncode}: {err.strip()[:120]})"
    us = np.array(sorted(counts))
    c = np.cumsum([counts[u] for u in us])

    def pct(q: float) -> float:
        return float(us[np.searchsorted(c, q / 100 * c[-1])])

    worst = max(int(x) for x in mx.group(1).split()) if mx else float(us[-1])
    return {"p50": pct(50), "p99": pct(99), "p99.9": pct(99.9), "max": float(worst), "samples": int(c[-1])}


HOG = "while True:\n    pass\n"


def _normal_and_unpinned() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))  # every CPU, whatever this benchmark was started with
    except OSError:
        pass


def start_hog() -> subprocess.Popen:
    """One busy process at normal priority, on whichever CPU the scheduler gives it (its own session: the runs'
    signals never reach it)."""
    return subprocess.Popen([sys.executable, "-c", HOG], start_new_session=True,
                            preexec_fn=_normal_and_unpinned)


def stop_hog(p: subprocess.Popen, t0: float) -> str:
    """'hog: N % of one CPU over the session'."""
    try:
        ticks = [int(x) for x in Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13]]
        share = sum(ticks) / os.sysconf("SC_CLK_TCK") / (time.time() - t0)
    except (OSError, ValueError, IndexError):
        share = float("nan")
    p.kill()
    p.wait()
    return f"CPU hog beside the runs (SCHED_OTHER, not pinned): {100 * share:.0f} % of one CPU over the session"


def chain(run: Path) -> dict[str, dict[str, float]]:
    an = run / "analysis"
    subprocess.run([sys.executable, "-m", "tools.cli", "analyze", str(run / "run.mcap"), "--out", str(an)],
                   cwd=ROOT, capture_output=True, text=True, timeout=600)
    try:
        rep = json.loads((an / "report.json").read_text())
    except (OSError, ValueError):
        return {}
    r = rep["runs"][0] if "runs" in rep else rep
    return r.get("latency_chain", {}).get("stages_us", {})


def start_rows(run: Path, ticks: int = 50) -> np.ndarray | None:
    """The first law ticks' (sample index from the first, q1, q2, tau1, tau2), or None without a log."""
    from can_dbc import codec
    from firmware_py.runtime import TICK_COLUMNS

    try:
        rows = np.load(run / "controller" / "controller.npy")
    except (OSError, ValueError):
        return None
    c = {n: i for i, n in enumerate(TICK_COLUMNS)}
    law = rows[rows[:, c["state"]] == int(codec.STATE_ENABLED)][:ticks]
    if not len(law):
        return None
    out = law[:, [c[n] for n in ("sample_index", "q1", "q2", "tau1", "tau2")]].copy()
    out[:, 0] -= out[0, 0]
    return out


def start_digest(rows: np.ndarray | None, ticks: int = 10) -> str:
    """sha1 of the first law ticks, bit for bit (the same digest = the same start)."""
    import hashlib

    if rows is None:
        return "no controller log"
    return hashlib.sha1(np.ascontiguousarray(rows[:ticks]).tobytes()).hexdigest()[:12]


def same_start(starts: list[np.ndarray]) -> str:
    """How many leading law ticks are bit-identical in every run, and what differs first. In realtime a torque
    acts at its real arrival (plus the modelled delay), so the runs part once the transport's own jitter moves a
    sample across an encoder count; the start itself (issue 22 item 3) must not part."""
    if len(starts) < 2:
        return "start: fewer than two runs with a log"
    n = min(len(s) for s in starts)
    a = np.array([s[:n] for s in starts])
    same = np.all(a == a[0], axis=(0, 2))
    k = int(np.argmin(same)) if not same.all() else n
    if k == n:
        return f"start: the first {n} law ticks bit-identical in all {len(starts)} runs"
    d = np.abs(a[:, k] - a[0, k]).max(axis=0)
    return (f"start: the first {k} law ticks bit-identical in all {len(starts)} runs; at tick {k} they part by "
            f"|dq| <= {max(d[1], d[2]):.3g} rad, |dtau| <= {max(d[3], d[4]):.3g} N m")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--config", default="config/digital-1k.yaml")
    ap.add_argument("--clock", default="auto", choices=("auto", "world", "wall"))
    ap.add_argument("--out", default="/tmp/bench-rt")
    ap.add_argument("--hog", action="store_true", help="a busy process at normal priority beside every run")
    ap.add_argument("--seed", type=int, help="the scenario's seed (issue 22: seed 7's start); each run then prints "
                    "a digest of its first 10 law ticks (sample index, q, tau): the same digest = the same start")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    t0 = time.time()
    print(f"{a.runs} x bsm-hil run --config {a.config} --duration {a.duration:g} --clock {a.clock} "
          f"({time.strftime('%Y-%m-%d %H:%M', time.gmtime(t0))} UTC, load {os.getloadavg()[0]:.2f})"
          + (", a CPU hog beside" if a.hog else ""), flush=True)
    hog = start_hog() if a.hog else None
    ok = 0
    rows = []
    pooled: dict[str, list[float]] = {}
    starts: list[np.ndarray] = []
    for i in range(a.runs):
        run = out / f"run{i:02d}"
        ct = start_cyclictest(a.duration + 3)
        ru0, w0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic()
        p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", a.config, "--duration",
                            str(a.duration), "--out", str(run), "--no-plots", "--clock", a.clock,
                            *(["--seed", str(a.seed)] if a.seed is not None else [])], cwd=ROOT,
                           capture_output=True, text=True, timeout=10 * a.duration + 120, env=env)
        ru1, wall = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic() - w0
        cmd_cores = (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime) / wall
        cyc = read_cyclictest(ct)
        try:
            hil = json.loads((run / "hil.json").read_text())
        except (OSError, ValueError):
            print(f"run {i}: no hil.json (exit {p.returncode}): {(p.stderr or p.stdout).strip()[-300:]}")
            rows.append({"run": i, "ok": False})
            continue
        good = p.returncode == 0 and hil.get("verdict") == "HELD"
        ok += good
        st = chain(run)
        start = start_rows(run) if a.seed is not None else None
        for k in ("sample_to_applied", "sample_to_bus", "encoder_bus_to_torque_bus", "torque_bus_to_applied"):
            if k in st:
                pooled.setdefault(k, []).append(st[k]["p99"])
        w = hil.get("world", {})
        cpu = hil.get("cpu", {})
        s = w.get("stalled", {})
        cyc_txt = (cyc if isinstance(cyc, str) else
                   f"cyclictest p99 {cyc['p99']:.0f} us max {cyc['max']:.0f} us")
        lat = st.get("sample_to_applied", {})
        print(f"run {i}: {hil.get('verdict')}, law {hil.get('duration_covered_s', 0):.2f} s of {a.duration:g} s, "
              f"controller {hil['controller']['final_state']} {hil['controller']['fault_bits'] or ''}; "
              + (f"RTF {w.get('real_time_factor', 1):.4f}, {w.get('pauses', 0)} world pauses (longest "
                 f"{1e3 * w.get('longest_pause_s', 0):.1f} ms; emulator alone {s.get('emulator_alone', {}).get('n')},"
                 f" controller alone {s.get('controller_alone', {}).get('n')}, both {s.get('both', {}).get('n')}); "
                 if w else "") +
              f"CPU {cpu.get('tree_cores', float('nan')):.3f} cores (the command {cmd_cores:.3f}); "
              f"sample->applied p50 {lat.get('p50', 0):.0f} "
              f"p99 {lat.get('p99', 0):.0f} us; {cyc_txt}"
              + (f"; start digest {start_digest(start)}" if a.seed is not None else ""), flush=True)
        if start is not None:
            starts.append(start)
        rows.append({"run": i, "ok": good, "verdict": hil.get("verdict"), "covered_s": hil.get("duration_covered_s"),
                     "final_state": hil["controller"]["final_state"], "world": {k: v for k, v in w.items()
                                                                                if k != "pause_list"},
                     "cpu": cpu, "command_cores": cmd_cores, "chain_us": st, "cyclictest_us": cyc})
    if hog is not None:
        print(stop_hog(hog, t0))
    (out / "bench.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(f"{ok}/{a.runs} ran the whole {a.duration:g} s and held every constraint")
    if a.seed is not None:
        print(same_start(starts))
    cores = [r["cpu"]["tree_cores"] for r in rows if r.get("cpu", {}).get("tree_cores")]
    if cores:
        per: dict[str, list[float]] = {}
        for r in rows:
            for k, v in r.get("cpu", {}).get("per_process_cores", {}).items():
                per.setdefault(k, []).append(v)
        print(f"CPU (user+sys of the whole process tree / wall): mean {np.mean(cores):.3f} cores, max "
              f"{np.max(cores):.3f}; per process (mean): " + ", ".join(f"{k} {np.mean(v):.3f}" for k, v in per.items()))
        cmd = [r["command_cores"] for r in rows if "command_cores" in r]
        print(f"CPU of the command (user+sys of bsm-hil run and its children / its wall time): mean "
              f"{np.mean(cmd):.3f}, max {np.max(cmd):.3f} cores")
    for k, v in pooled.items():
        print(f"latency {k}: p99 per run median {np.median(v):.0f} us, worst {np.max(v):.0f} us")
    cycs = [r["cyclictest_us"] for r in rows if isinstance(r.get("cyclictest_us"), dict)]
    if cycs:
        print(f"cyclictest (same runs): p99 median {np.median([c['p99'] for c in cycs]):.0f} us, worst max "
              f"{max(c['max'] for c in cycs):.0f} us")
    print(f"wrote {out / 'bench.json'} ({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
