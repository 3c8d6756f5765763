"""Wall time of the 20 s paper scenario, 10 kHz plant and 10 kHz controller (issue 2 target: <= 1 s), and of the
whole `bsm-hil sim --config config/paper.yaml` command against an independent numpy simulation (issue 25: the
command <= 0.15x the reference).

Prints the median of several runs beside a numpy-array transcription of the same plant step
measured in the same process (docs/benchmarks.md (timing anchors): RK4 plain floats 2.8 us vs numpy 49 us per
step). The reference for the whole command is a plain numpy RK4 of the same two-link arm over the same 20 s at
10 kHz (200 000 steps), timed in this process, interleaved round by round with the command run as a user runs
it (a fresh process, both laws, figures, outputs), so both see the same machine; the ratio is per round.
`--stages` prices the command stage by stage instead (CPU-seconds, which the host's load changes less than
wall time): each import in a fresh interpreter, then in this process one after the other the scenario, each
law's loop, metrics, the figures' decimated lines, the writes and each figure.
Usage: python benchmarks/bench_sim.py [--runs N] [--rounds R] [--only-command] [--stages]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from hil_contracts.scenario import load_scenario  # noqa: E402
from plant_emulator.emulator import EmulatedDrive  # noqa: E402
from tools.sim.simulator import simulate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def numpy_rk4_step_us(n: int = 20000) -> float:
    """Per-step cost of the same RK4 written with numpy 2-vectors (what plain floats avoid); n = 200 000 is the
    independent numpy simulation of the paper's 20 s at 10 kHz."""
    v1, v2, v3, v4, v5 = 0.288, 0.054, 0.108, 4.704, 1.764

    def f(x, u):
        a, b, da, db = x
        cb, sb = np.cos(b), np.sin(b)
        m = np.array([[v1 + v2 + 2 * v3 * cb, v2 + v3 * cb], [v2 + v3 * cb, v2]])
        c = v3 * sb * np.array([[-db, -(da + db)], [da, 0.0]])
        p = np.array([v4 * np.cos(a) + v5 * np.cos(a + b), v5 * np.cos(a + b)])
        acc = np.linalg.solve(m, u - c @ x[2:] - p)
        return np.concatenate([x[2:], acc])

    x, u, h = np.array([0.1, 0.2, 0.3, 0.4]), np.array([1.0, 0.5]), 1e-4
    t0 = time.perf_counter()
    for _ in range(n):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return (time.perf_counter() - t0) / n * 1e6


def plain_rk4_step_us(sc, n: int = 20000) -> float:
    plant = EmulatedDrive(sc.plant_model, sc.plant, sc.sensors, 1e-4, 0).plant
    t0 = time.perf_counter()
    for _ in range(n):
        plant._rk4(0.0, 1e-4)
    return (time.perf_counter() - t0) / n * 1e6


def command_vs_numpy(rounds: int) -> None:
    """The whole `bsm-hil sim` of paper.yaml beside the numpy reference of 200 000 RK4 steps, interleaved."""
    cmd = [sys.executable, "-m", "tools.cli", "sim", "--config", str(ROOT / "config" / "paper.yaml"), "--quiet"]
    ratios, walls, refs = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([*cmd, "--out", f"{tmp}/warm", "--duration", "0.1"], cwd=ROOT, check=True)  # caches warm
        for r in range(rounds):
            ref = numpy_rk4_step_us(200_000) * 0.2  # us per step x 200 000 steps -> s
            t0 = time.perf_counter()
            subprocess.run([*cmd, "--out", f"{tmp}/r{r}"], cwd=ROOT, check=True)
            wall = time.perf_counter() - t0
            walls.append(wall)
            refs.append(ref)
            ratios.append(wall / ref)
            print(f"  round {r + 1}: bsm-hil sim {wall:.2f} s, numpy reference {ref:.2f} s: ratio {wall / ref:.3f}",
                  flush=True)
    print(f"whole `bsm-hil sim --config config/paper.yaml` (both laws, 5 figures, metrics.json, timeseries.npz): "
          f"median {statistics.median(walls):.2f} s against the numpy reference's median "
          f"{statistics.median(refs):.2f} s, ratio median {statistics.median(ratios):.3f} "
          f"(min {min(ratios):.3f}, max {max(ratios):.3f}); issue 25 target <= 0.15; load average "
          f"{os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs")


def _import_cpu(code: str, reps: int = 5) -> float:
    """Median CPU-seconds (user + sys) of a fresh interpreter running `code`."""
    cpu = []
    for _ in range(reps):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return statistics.median(cpu)


def stages() -> None:
    """The whole command's parts, one after the other in this process (the command runs them on two cores)."""
    from tools.sim import plots, report
    from tools.sim.metrics import compute_metrics
    from tools.sim.simulator_n import simulate_scenario

    base = _import_cpu("pass")
    numpy_ = _import_cpu("import numpy")
    tools_ = _import_cpu("import tools.cli, tools.commands.sim, tools.sim.report")
    mpl = _import_cpu("import numpy, matplotlib.figure, matplotlib.backends.backend_agg")
    print(f"stages of `bsm-hil sim --config config/paper.yaml`, CPU-s (wall s), load {os.getloadavg()[0]:.2f}")
    print(f"  interpreter start {base:.3f}; numpy import {numpy_ - base:.3f}; the command's modules "
          f"{tools_ - numpy_:.3f} more; matplotlib (figure, Agg) {mpl - numpy_:.3f} more than numpy")

    def stage(name: str, fn, *args):  # noqa: ANN001, ANN202
        c, w = time.process_time(), time.perf_counter()
        value = fn(*args)
        print(f"  {name:<34}{time.process_time() - c:7.3f} ({time.perf_counter() - w:.3f})", flush=True)
        return value

    sc = stage("scenario", load_scenario, ROOT / "config" / "paper.yaml")
    res = {law: stage(f"{law} loop", simulate_scenario, sc.with_overrides(law=law)) for law in ("bsm", "smc")}
    for law, r in res.items():
        stage(f"{law} metrics", compute_metrics, r)
    lines = {law: stage(f"{law} figure lines (decimated)", plots.figure_lines, r, law == "bsm")
             for law, r in res.items()}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        stage("timeseries.npz", report.write_timeseries_npz, out / "timeseries.npz", res["bsm"])
        stage("timeseries.csv (--csv)", report.write_timeseries, out / "timeseries.csv", res["bsm"])
        stage("matplotlib import (figure, Agg)", importlib.import_module, "matplotlib.backends.backend_agg")
        stage("matplotlib warm-up (a first text)", plots.warm)
        spec = plots.figure_spec(res["bsm"])
        for name in plots.FIGURES:
            stage(name, plots.draw_figures, out, spec, lines, (name,))
        stage("the five in one call (one figure)", plots.draw_figures, out, spec, lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the whole command against the reference")
    ap.add_argument("--only-command", action="store_true", help="only the whole command against the reference")
    ap.add_argument("--stages", action="store_true", help="only the command's stages, priced one by one")
    args = ap.parse_args()
    if args.stages:
        stages()
        return
    command_vs_numpy(args.rounds)
    if args.only_command:
        return
    sc = load_scenario(ROOT / "config" / "paper.yaml")
    pl = sc.controller.plausibility
    off = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller,
                                                                 plausibility=dataclasses.replace(pl, enabled=False)))
    walls, walls_off = [], []
    for _ in range(args.runs):  # interleaved, so that both see the same machine
        walls.append(simulate(sc).wall_s)
        walls_off.append(simulate(off).wall_s)
    med, med_off = statistics.median(walls), statistics.median(walls_off)
    ticks = int(sc.run.duration_s * sc.controller.rate_hz) + 1
    plain, npy = plain_rk4_step_us(sc), numpy_rk4_step_us()
    print(f"paper scenario 20 s, 10 kHz plant + 10 kHz controller, {args.runs} runs")
    print(f"  wall time median {med:.3f} s (min {min(walls):.3f}, max {max(walls):.3f}); target <= 1 s; "
          f"reference numpy simulation ~7 s")
    print(f"  per tick {med / ticks * 1e6:.2f} us (plant step + controller tick + encoder monitor + logging)")
    print(f"  without the encoder monitor (plausibility.enabled: false): median {med_off:.3f} s, "
          f"{med_off / ticks * 1e6:.2f} us per tick; the monitor costs {(med - med_off) / ticks * 1e6:.2f} us per tick "
          f"({med / med_off:.2f}x)")
    print(f"  RK4 step: plain floats {plain:.2f} us vs numpy {npy:.2f} us here (ratio {npy / plain:.1f}x); "
          f"notes anchor 2.8 us vs 49 us")


if __name__ == "__main__":
    main()
