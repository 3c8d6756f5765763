"""Where a controller stall comes from: one realtime run, its controller watched from outside (docs/hil.md, "Where
the controller's own stalls come from").

The controller lists its own stalls (controller.json `own_stalls`: a wake-up more than 0.5 ms late, or a tick that
took that long). This samples, every ~0.5 ms from the other CPU, the kernel's view of the controller process:
/proc/PID/schedstat (time on the CPU, time runnable but waiting for it), /proc/PID/status (voluntary and
involuntary context switches), /proc/PID/stat (minor and major page faults) and /proc/stat's steal time of the
loop's CPU (the hypervisor ran another guest's vCPU there). For each of the controller's stalls longer than
--min-ms it prints what changed across it:
- on the CPU (run) grew by the stall: the process ran (Python work: a GC pass, an allocation, a page fault,
  or a vCPU stolen by the hypervisor while the guest thinks it ran: steal grows too);
- waiting grew: it was runnable and something else of equal or higher priority ran on its CPU (involuntary
  switches grow);
- neither grew: it was asleep, blocked in a call (voluntary switches grow), or the vCPU was not running at all.
No timed assertion: this prints what the host did.

Usage: python benchmarks/stall_probe.py [--config config/cia402-two-axis.yaml] [--duration 20] [--min-ms 2]
       [--out /tmp/stall-probe]   (root)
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
HZ = os.sysconf("SC_CLK_TCK")


def _pid_of(out: Path, deadline_s: float, module: bytes = b"firmware_py") -> int | None:
    """A process of this run (python -m <module> ... --out <out>/...)."""
    while time.monotonic() < deadline_s:
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if module in cmd and str(out).encode() in b" ".join(cmd):
                return int(d)
        time.sleep(0.05)
    return None


def _sample(pid: int, cpu: int) -> tuple[float, ...] | None:
    """(epoch s, run ns, wait ns, voluntary, involuntary, minflt, majflt, steal of `cpu` in ns)."""
    try:
        t = time.time()
        run_ns, wait_ns, _ = Path(f"/proc/{pid}/schedstat").read_text().split()
        vol = invol = 0
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches"):
                vol = int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches"):
                invol = int(line.split()[1])
        st = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        minflt, majflt = int(st[7]), int(st[9])
        steal = 0
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith(f"cpu{cpu} "):
                steal = int(line.split()[8]) * 1_000_000_000 // HZ
        return t, int(run_ns), int(wait_ns), vol, invol, minflt, majflt, steal
    except (OSError, ValueError, IndexError):
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="config/cia402-two-axis.yaml")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--min-ms", type=float, default=2.0, help="report the controller's stalls longer than this")
    ap.add_argument("--out", default="/tmp/stall-probe")
    ap.add_argument("--cpu", type=int, default=os.cpu_count() - 1, help="the loop's CPU (the launcher's default)")
    a = ap.parse_args()
    out = Path(a.out)
    os.sched_setaffinity(0, {c for c in range(os.cpu_count()) if c != a.cpu} or {a.cpu})
    run = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", a.config,
                            "--duration", str(a.duration), "--out", str(out), "--no-plots", "--cpu", str(a.cpu)],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pid = _pid_of(out / "controller", time.monotonic() + 30)
    epid = _pid_of(out / "emulator", time.monotonic() + 30, b"plant_emulator")
    samples: list[tuple[float, ...]] = []
    emu: list[tuple[float, ...]] = []  # the emulator (same CPU, below the controller): did it run meanwhile?
    while pid is not None and run.poll() is None:
        s = _sample(pid, a.cpu)
        e = _sample(epid, a.cpu) if epid is not None else None
        if s is None:
            break
        samples.append(s)
        if e is not None:
            emu.append(e)
        time.sleep(0.0005)
    text, _ = run.communicate()
    verdict = next((line for line in text.splitlines() if "verdict" in line.lower()), "")
    ctrl = json.loads((out / "controller" / "controller.json").read_text())
    stalls = [(t, s) for t, s in ctrl.get("own_stalls", []) if s * 1e3 >= a.min_ms]
    print(f"run: {a.config}, {a.duration:g} s; {len(samples)} samples of pid {pid}; {verdict.strip()}")
    print(f"controller: {ctrl.get('own_stalls_total', 0)} own stalls, {len(stalls)} of them >= {a.min_ms:g} ms; "
          f"final state {ctrl['final_state']}")
    if samples:
        f, l0 = samples[-1], samples[0]
        print(f"whole run: run {(f[1] - l0[1]) / 1e9:.2f} s, waiting {(f[2] - l0[2]) / 1e6:.1f} ms, voluntary "
              f"{f[3] - l0[3]}, involuntary {f[4] - l0[4]}, minflt {f[5] - l0[5]}, majflt {f[6] - l0[6]}, "
              f"steal cpu{a.cpu} {(f[7] - l0[7]) / 1e6:.0f} ms")
    print(" stall at   ms | window ms  run ms  wait ms  vol  invol  minflt  majflt  steal ms | emulator run ms"
          "  minflt")
    for t, s in stalls:
        before = [x for x in samples if x[0] <= t]
        after = [x for x in samples if x[0] >= t + s]
        if not before or not after:
            continue
        b, e = before[-1], after[0]
        eb = [x for x in emu if x[0] <= b[0] + 1e-4] or [None]
        ea = [x for x in emu if x[0] >= e[0] - 1e-4] or [None]
        em = ("" if eb[-1] is None or ea[0] is None else
              f"{(ea[0][1] - eb[-1][1]) / 1e6:15.2f} {ea[0][5] - eb[-1][5]:7d}")
        print(f" {t - ctrl['started']:8.3f} {s * 1e3:5.2f} | {(e[0] - b[0]) * 1e3:9.2f} {(e[1] - b[1]) / 1e6:7.2f} "
              f"{(e[2] - b[2]) / 1e6:8.2f} {e[3] - b[3]:4d} {e[4] - b[4]:6d} {e[5] - b[5]:7d} {e[6] - b[6]:7d} "
              f"{(e[7] - b[7]) / 1e6:9.1f} | {em}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
