"""The price of one `bsm-hil sweep` run, stage by stage (issue 25 item 4): what a run costs around its loop.

Why: a sweep of digital-1k on two cores is (runs x the worker's time per run) / 2 plus what is paid once, and only
a breakdown says which part to cut. Each stage is timed in this process on the sweep's own functions (the
worker's path, tools.sim.sweep.run_job), the once-per-sweep parts (imports, the pool, margins.png, the tables)
apart. Per run: median of --runs runs (seeds 0.., m1, m2 +-20 %). The in-process stages are CPU time of this
process (time.process_time: a host this loaded preempts a wall-clock figure by 2x), the fresh processes' their
own CPU (getrusage of the reaped child), the pool's round trip wall time. Prints a table; asserts nothing. Run it from
another checkout (PYTHONPATH=that checkout) to price that one side by side.
Usage: python benchmarks/bench_sweep_price.py [--runs N] [--duration S] [--rows R]
"""

from __future__ import annotations

import argparse
import os
import pickle
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from array import array
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = str(ROOT / "config" / "digital-1k.yaml")
SPREAD = {"m1": 0.2, "m2": 0.2}


def _fresh_s(code: str) -> float:
    """CPU time of a fresh interpreter running `code` (an import: what a process start pays)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime


def _noop(x: int) -> int:
    return x


def per_run(runs: int, duration: float) -> dict[str, list[float]]:
    """Seconds per stage of each run, on the worker's path."""
    import tools.sim.metrics
    import tools.sim.simulator_n as simulator_n
    from firmware_py.core.controller import Controller
    from hil_contracts.scenario import scenario_from_text
    from hil_contracts.schema import read_yaml_text
    from plant_emulator.emulator import EmulatedDrive
    from tools.sim import sweep
    from tools.sim.metrics import compute_metrics
    from tools.sim.simulator import simulate

    text = read_yaml_text(CONFIG)
    inner: list[float] = []  # run_job's own simulate and metrics, timed inside it: its rest is what is left
    sim_n, metrics_n = simulator_n.simulate_scenario, tools.sim.metrics.compute_metrics

    def timed(fn):
        def call(*a, **kw):
            t0 = time.process_time()
            out = fn(*a, **kw)
            inner.append(time.process_time() - t0)
            return out
        return call

    simulator_n.simulate_scenario, tools.sim.metrics.compute_metrics = timed(sim_n), timed(metrics_n)
    st: dict[str, list[float]] = {k: [] for k in ("parse", "perturb", "build", "loop", "metrics", "run_job",
                                                  "job+row pickled", "rest")}
    for seed in range(runs):
        t0 = time.process_time()
        base = scenario_from_text(text, CONFIG)
        t1 = time.process_time()
        factors = sweep.draw_factors(seed, SPREAD)
        sc = sweep.perturbed(base.with_overrides(seed=seed, duration_s=duration), factors)
        t2 = time.process_time()
        EmulatedDrive(sc.plant_model, sc.plant, sc.sensors, 1.0 / sc.controller.rate_hz, seed)
        Controller(sc.controller)  # what simulate() builds before its loop (the monitor is a few attributes)
        tb = time.process_time()
        res = simulate(sc)
        t3 = time.process_time()
        compute_metrics(res)
        t4 = time.process_time()
        job = sweep.make_job(seed, text, CONFIG, seed, factors, duration)
        inner.clear()
        row = sweep.run_job(job)
        t5 = time.process_time()
        st["rest"].append(t5 - t4 - sum(inner))
        pickle.loads(pickle.dumps(job))
        pickle.loads(pickle.dumps(row))
        t6 = time.process_time()
        for k, v in (("parse", t1 - t0), ("perturb", t2 - t1), ("build", tb - t2), ("loop", t3 - tb - (tb - t2)),
                     ("metrics", t4 - t3), ("run_job", t5 - t4), ("job+row pickled", t6 - t5)):
            st[k].append(v)
    simulator_n.simulate_scenario, tools.sim.metrics.compute_metrics = sim_n, metrics_n
    st["row size [bytes]"] = [float(len(pickle.dumps(row)))]
    st["job size [bytes]"] = [float(len(pickle.dumps(job)))]
    return st


def once_per_sweep(rows: int) -> dict[str, float]:
    """Seconds of what a sweep pays once (or per row, for the tables: divided by `rows`)."""
    from tools.sim import sweep, sweep_out

    out: dict[str, float] = {}
    out["parent's imports (fresh process)"] = _fresh_s("import tools.cli, tools.sim.sweep, tools.sim.simulator, "
                                                       "tools.sim.metrics")
    out["matplotlib's imports (fresh process, the drawer)"] = _fresh_s(
        "import matplotlib.figure, matplotlib.backends.backend_agg")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as pool:
        list(pool.map(_noop, range(2)))
        t1 = time.perf_counter()
        n = 200
        for i in range(n):
            pool.submit(_noop, i).result()
        t2 = time.perf_counter()
    out["pool of 2 started and stopped"] = time.perf_counter() - t0 - (t2 - t1)
    out["one round trip through the warm pool (per run)"] = (t2 - t1) / n
    row = sweep.run_job(sweep.make_job(0, Path(CONFIG).read_text(), CONFIG, 0, {"m1": 1.1}, 0.05))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        t0 = time.process_time()
        with sweep_out.RowLog(d / "rows.jsonl") as log:
            for r in range(rows):
                log.append(r, {**row, "seed": r, "attempts": 1})
        out["row appended to rows.jsonl (per run)"] = (time.process_time() - t0) / rows
        res = sweep.Sweep(planned=rows, done=rows)
        t0 = time.process_time()
        sweep_out.finalise(d, {"configs": [CONFIG]}, res, sweep.summary, _no_figure)
        out["sweep.csv + sweep.json + summary (per run)"] = (time.process_time() - t0) / rows
        margins = {"digital-1k": {k: array("d", [0.1 + 1e-4 * i for i in range(rows)]) for k in sweep_out.MARGINS}}
        sweep_out.plot(d / "warm.png", margins, ["digital-1k"])  # the drawer's first figure warms matplotlib up
        t0 = time.process_time()
        sweep_out.plot(d / "margins.png", margins, ["digital-1k"])
        out["margins.png drawn (warm)"] = time.process_time() - t0
    return out


def _no_figure(*args: object) -> None:
    """finalise's drawer, replaced: the figure is timed apart."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rows", type=int, default=1000, help="rows for the per-row figures of the tables")
    a = ap.parse_args()
    import tools.core_build

    st = per_run(a.runs, a.duration)
    once = once_per_sweep(a.rows)
    med = {k: statistics.median(v) for k, v in st.items()}
    print(f"checkout {ROOT}; core {tools.core_build.describe()}; load {os.getloadavg()[0]:.2f}; digital-1k "
          f"{a.duration:g} s runs, medians of {a.runs}")
    print("| stage | per run | note |")
    print("|---|---|---|")
    rest = med["rest"]
    for name, v, note in (
            ("scenario parsed and validated", med["parse"], "once per worker (cached), not per run"),
            ("seed, factors, overrides, perturbed plant", med["perturb"], ""),
            ("drive, controller and monitor built", med["build"], ""),
            ("the loop (series to numpy included)", med["loop"], "simulate() minus the builds"),
            ("metrics", med["metrics"], "compute_metrics on the series"),
            ("the rest of run_job (parse cached, overrides, row dict)", rest, "run_job minus its simulate and metrics"),
            ("job and row pickled and unpickled", med["job+row pickled"],
             f"job {med['job size [bytes]']:.0f} B, row {med['row size [bytes]']:.0f} B")):
        print(f"| {name} | {v * 1e3:.2f} ms | {note} |")
    around = med["perturb"] + med["build"] + med["metrics"] + rest + med["job+row pickled"] + sum(
        v for k, v in once.items() if "per run" in k)
    print(f"| around the loop, per run (the stages above but the parse, and the per-run rows below) | "
          f"{around * 1e3:.1f} ms | {100 * around / (around + med['loop']):.1f} % of a run |")
    for name, v in once.items():
        unit = (v * 1e6, "µs") if "per run" in name else (v * 1e3, "ms")
        print(f"| {name} | {unit[0]:.0f} {unit[1]} | {'per run' if 'per run' in name else 'once per sweep'} |")


if __name__ == "__main__":
    main()
