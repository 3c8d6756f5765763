"""Sweep throughput, local process pool vs Dask with 2 local workers, against issue 12's and issue 25's goals.

Goals: issue 25: 100 runs of digital-1k (20 s, 10 kHz plant) in <= 10 s and 1000 runs in <= 90 s on the 2 local
cores (issue 12: 1000 in <= 120 s); through the distributed executor with 2 local workers within 1.3x of local.
The per-run overhead is priced against the loop alone (simulate() of the same run in this process, timed
beside the sweeps): (sweep wall x jobs / runs) - loop. This runs N (default 100) of
the same runs through both executors, interleaved round by round so that both see the same machine, and
extrapolates linearly to 1000 (said in the output: the per-run cost does not depend on N, the parent holds no
rows; start-up is measured apart and added once). It also samples the parent's RSS during the local sweep,
to show it stays flat. Prints; asserts nothing. The overhead's parts, stage by stage: bench_sweep_price.py.
Usage: python benchmarks/bench_sweep.py [--runs N] [--rounds R] [--duration S] [--jobs J]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tools.sim.sweep import run_sweep  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = str(ROOT / "config" / "digital-1k.yaml")
GOAL_RUNS, GOAL_S, GOAL_RATIO = 1000, 90.0, 1.3   # issue 25 (issue 12: 120 s)
GOAL_100_S = 10.0


class PeakRss:
    """The parent's resident set, sampled every 50 ms on a thread (psutil comes with distributed)."""

    def __init__(self) -> None:
        import psutil

        self.proc, self.peak, self.stop = psutil.Process(), 0, threading.Event()
        self.start = self.proc.memory_info().rss
        self.t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.05):
            self.peak = max(self.peak, self.proc.memory_info().rss)

    def __enter__(self) -> PeakRss:
        self.t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.t.join()


CPU_OF_WORKERS: dict[str, list[float]] = {"local": [], "dask": []}


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # the workers, once reaped (pool shut down, cluster closed)
    return ru.ru_utime + ru.ru_stime


def one(executor: str, runs: int, duration: float, jobs: int, out: Path) -> float:
    c0, t0 = _children_cpu_s(), time.perf_counter()
    res = run_sweep([CONFIG], runs, {"m1": 0.2, "m2": 0.2}, jobs, out, duration=duration, quiet=True,
                    executor=executor)
    wall = time.perf_counter() - t0
    assert res.done == runs, res
    CPU_OF_WORKERS.setdefault(executor, []).append((_children_cpu_s() - c0) / runs)
    return wall


def loop_alone_s(duration: float) -> float:
    """The loop of one run alone (simulate(), in this process, median of 3): what the sweep's overhead is priced
    against."""
    from hil_contracts.scenario import load_scenario
    from tools.sim.simulator import simulate

    sc = load_scenario(CONFIG).with_overrides(duration_s=duration)
    return statistics.median(simulate(sc.with_overrides(seed=s)).wall_s for s in range(3))


def cluster_start_s(jobs: int) -> float:
    from distributed import Client

    from tools.sim.sweep_dask import _local_cluster

    t0 = time.perf_counter()
    with _local_cluster(jobs) as cluster, Client(cluster) as client:
        client.submit(sum, [1, 2]).result()  # the workers up and answering
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0, help="run length [s] (the goal's: 20)")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    walls: dict[str, list[float]] = {"local": [], "dask": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            for ex in ("local", "dask") if r % 2 == 0 else ("dask", "local"):
                walls[ex].append(one(ex, a.runs, a.duration, a.jobs, Path(tmp) / f"{ex}{r}"))
                print(f"round {r + 1} {ex:5s}: {a.runs} runs in {walls[ex][-1]:.1f} s "
                      f"({a.runs / walls[ex][-1]:.2f} runs/s)", flush=True)
        loop = loop_alone_s(a.duration)
        start = statistics.median(cluster_start_s(a.jobs) for _ in range(2))
        flat = {}
        for n in (100, 1600):  # short runs, after the sweeps above warmed the parent up (imports, matplotlib)
            with PeakRss() as m:
                one("local", n, 0.05, a.jobs, Path(tmp) / f"rss{n}")
            flat[n] = (m.peak - m.start) / 1e6
    local, dask = statistics.median(walls["local"]), statistics.median(walls["dask"])
    per_local = local / a.runs
    per_dask = (dask - start) / a.runs
    ext_local = GOAL_RUNS * per_local
    ext_dask = GOAL_RUNS * per_dask + start
    load = os.getloadavg()
    print(f"\nmachine: {os.cpu_count()} CPUs, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}; "
          f"{a.rounds} rounds interleaved, medians; digital-1k {a.duration:g} s runs, --jobs {a.jobs}")
    print(f"measured N = {a.runs} runs and extrapolated linearly to {GOAL_RUNS} (the Dask cluster's start-up, "
          f"{start:.1f} s, counted once)")
    print("| goal | measured | met |")
    print("|---|---|---|")
    if a.runs == 100 and a.duration == 20.0:
        print(f"| 100 runs of digital-1k in <= {GOAL_100_S:g} s on {a.jobs} local cores (issue 25) | local: "
              f"{local:.1f} s measured | {'yes' if local <= GOAL_100_S else 'no'} |")
    over = local * a.jobs / a.runs - loop
    print(f"| (the price of a run) the loop alone {loop:.3f} s in-process; a run in the sweep "
          f"{local * a.jobs / a.runs:.3f} s of a worker's time: {over * 1e3:+.0f} ms of overhead per run (process "
          f"start, scenario, metrics, the row, margins.png, spread over the runs) | | |")
    print(f"| {GOAL_RUNS} runs of digital-1k in <= {GOAL_S:g} s on {a.jobs} local cores | local: {a.runs} runs in "
          f"{local:.1f} s = {a.runs / local:.2f} runs/s -> {ext_local:.0f} s for {GOAL_RUNS} (extrapolated) | "
          f"{'yes' if ext_local <= GOAL_S else 'no'} |")
    cpu = statistics.median(CPU_OF_WORKERS["local"][: a.rounds])
    print(f"| (projection, not a measurement) the same on {a.jobs} idle cores | the workers' CPU per run {cpu:.3f} s "
          f"(getrusage of the reaped workers, imports included) -> {GOAL_RUNS * cpu / a.jobs:.0f} s for {GOAL_RUNS} | "
          f"{'yes' if GOAL_RUNS * cpu / a.jobs <= GOAL_S else 'no'} |")
    print(f"| Dask with {a.jobs} local workers within {GOAL_RATIO:g}x of local | dask: {a.runs} runs in {dask:.1f} s "
          f"(incl. {start:.1f} s start-up) = {dask / local:.2f}x local side by side; {ext_dask / ext_local:.2f}x "
          f"for {GOAL_RUNS} runs (extrapolated); the workers' CPU per run "
          f"{statistics.median(CPU_OF_WORKERS['dask']):.3f} s | {'yes' if ext_dask / ext_local <= GOAL_RATIO else 'no'}"
          " |")
    print("parent's peak RSS growth during a local sweep (margins.png included): "
          + ", ".join(f"{n} runs of 0.05 s: {v:.1f} MB" for n, v in flat.items())
          + " (rows stream to disk; the parent keeps ~200 bytes per run)")


if __name__ == "__main__":
    main()
