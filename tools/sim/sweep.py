"""`bsm-hil sweep`: one scenario (or several, side by side) over seeds and plant-only perturbations.

Each run is the deterministic in-process simulation (tools.sim.simulator) with its own seed (sensor
jitter) and plant parameters drawn uniformly in [1 - p, 1 + p] x nominal for every
`--perturb name=±p%` (`name=xF`: exactly F x nominal); the controller keeps the nominal model. `dist=±p%`
scales the amplitude of
every disturbance sinusoid on the plant by one factor per run; `payload=P` or `payload=LO:HI` (kg,
uniform) is a point mass at the tip of link 2: the model's link masses are point masses at the
link ends, so it is exactly m2 + P on the plant, l2 unchanged. `--seeds N` is seeds 0..N-1,
`--seeds A:B` seeds A..B-1. Runs go to a process pool on the local cores, or to a Dask cluster
(`--executor dask [--address ADDR]`, tools.sim.sweep_dask). Each finished run's row is appended to
rows.jsonl as it arrives (tools.sim.sweep_out), so the parent holds no run's results and an interrupted
sweep keeps the rows done so far; sweep.csv and sweep.json (one row per run with the metrics.json fields
flattened, and the run's `attempts`), margins.png (max |x| / bound per joint and run) and the summary
`N/M runs held all constraints` per config are derived from that file. docs/sweep.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import random
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from hil_contracts.scenario import ConfigError, Scenario, scenario_from_text
from hil_contracts.schema import read_yaml_text
from tools.sim.sweep_arm import arm_perturbed, is_arm_name, spread_for
from tools.sim.sweep_exec import MAX_ATTEMPTS

PERTURBABLE = ("m1", "m2", "l1", "l2", "g", "dist")  # model factors, and the disturbance amplitude factor
POSITIVE_FACTORS = ("m1", "m2", "l1", "l2")  # g = 0 (no gravity) and dist = 0 (no disturbance) are plants too
FACTOR_MIN = 1e-3  # a mass or length factor at least this (a thousandth of the nominal link)
MAX_RUNS = 100_000           # --seeds x configs: the rows stream to disk; the tables are written from the file
JOBS_PER_CPU = 4             # --jobs at most os.cpu_count() x this (each worker is a whole Python process)


def parse_seeds(text: str) -> range:
    """'N' -> seeds 0..N-1, 'A:B' -> seeds A..B-1; one-line ConfigError on anything else."""
    lo, sep, hi = str(text).partition(":")
    try:
        seeds = range(int(lo), int(hi)) if sep else range(int(lo))
    except ValueError:
        raise ConfigError(f"--seeds: {text!r}: expected N (seeds 0..N-1) or A:B (seeds A..B-1)") from None
    if seeds.stop - seeds.start < 1 or seeds.start < 0:
        raise ConfigError(f"--seeds: {text!r}: needs at least one seed, none negative")
    if seeds.stop - seeds.start > MAX_RUNS or seeds.stop > 2**63:
        raise ConfigError(f"--seeds: {text!r}: at most {MAX_RUNS} seeds, each below 2**63")
    return seeds


def _payload(part: str, val: str) -> tuple[float, float]:
    lo, sep, hi = val.partition(":")
    try:
        rng = (float(lo), float(hi if sep else lo))
    except ValueError:
        raise ConfigError(f"--perturb: {part!r}: expected payload=KG or payload=LO:HI (kg)") from None
    if not (0.0 <= rng[0] <= rng[1] <= 100.0):
        raise ConfigError(f"--perturb: {part!r}: need 0 <= LO <= HI <= 100 kg")
    return rng


def parse_perturb(text: str | None) -> dict[str, Any]:
    """'m1=±20%,m2=20%' -> {'m1': 0.2, 'm2': 0.2}; 'dist=x1.5' -> {'dist': (1.5, 1.5)} (a fixed factor);
    'payload=0:0.2' -> {'payload': (0.0, 0.2)} (kg);
    one-line ConfigError on anything else."""
    out: dict[str, Any] = {}
    if not text:
        return out
    for part in text.split(","):
        name, sep, val = part.strip().partition("=")
        if sep and name in out:  # never "the last one wins": the spread says two things
            raise ConfigError(f"--perturb: {name!r} given twice ({text.strip()!r})")
        if sep and name == "payload":
            out[name] = _payload(part.strip(), val.strip())
            continue
        known = name in PERTURBABLE or is_arm_name(name)  # an N-joint arm's links and joints (sweep_arm)
        if sep and known and val.strip()[:1] in ("x", "×"):  # a fixed factor: dist=x1.5
            try:
                fac = float(val.strip()[1:])
            except ValueError:
                raise ConfigError(f"--perturb: {part.strip()!r}: expected NAME=xFACTOR") from None
            if not 0.0 <= fac <= 100.0:
                raise ConfigError(f"--perturb: {part.strip()!r}: factor must be in [0, 100]")
            if fac < FACTOR_MIN and name in POSITIVE_FACTORS:
                raise ConfigError(f"--perturb: {part.strip()!r}: a {'mass' if name[0] == 'm' else 'length'} factor "
                                  f"must be >= {FACTOR_MIN:g} (> 0: the plant's dynamics divide by it)")
            out[name] = (fac, fac)
            continue
        if not sep or not known:
            raise ConfigError(f"--perturb: {part.strip()!r}: expected NAME=±P% with NAME in "
                              f"{', '.join(PERTURBABLE)}, or payload=KG[:KG] (an N-joint arm: mass, inertia, "
                              "mass.LINK, inertia.LINK, dist.JOINT)")
        val = val.strip().lstrip("±+").rstrip("%")
        try:
            frac = float(val) / 100.0
        except ValueError:
            raise ConfigError(f"--perturb: {part.strip()!r}: {val!r} is not a percentage") from None
        if not 0.0 <= frac < 1.0:
            raise ConfigError(f"--perturb: {part.strip()!r}: must be in [0, 100)%")
        out[name] = frac
    return out


def draw_factors(seed: int, spread: dict[str, Any]) -> dict[str, float]:
    """Plant factors of one run: uniform in [1 - p, 1 + p] (payload: in [LO, HI] kg), seeded by the
    run's seed alone."""
    rng = random.Random(f"bsm-hil/perturb/{seed}")
    out: dict[str, float] = {}
    # model factors in name order, then dist, then payload: adding dist or payload to a spread leaves the
    # model factors of every seed as they were; a fixed factor (xF) takes no draw
    for name in sorted(spread, key=lambda n: (n in ("dist", "payload"), n == "payload", n)):
        p = spread[name]
        if isinstance(p, tuple):
            out[name] = p[0] if p[0] == p[1] else round(rng.uniform(*p), 6)
        else:
            out[name] = round(1.0 + rng.uniform(-p, p), 6)
    return out


def perturbed(sc: Scenario, factors: dict[str, float]) -> Scenario:
    """The scenario with one run's plant factors applied (plant only; the controller keeps its model)."""
    if hasattr(sc, "joints"):  # an N-joint arm: its links and joints by name
        return arm_perturbed(sc, factors)  # type: ignore[arg-type]
    f = dict(factors)
    dist, payload = f.pop("dist", 1.0), f.pop("payload", 0.0)
    perturb = {**sc.plant.perturb, **f}
    if payload:  # point mass at the tip of link 2 = extra m2 (the model's m2 is a point mass there)
        perturb["m2"] = perturb.get("m2", 1.0) + payload / sc.model.m2
    disturbance = tuple(tuple(dataclasses.replace(d, amp=d.amp * dist) for d in joint)
                        for joint in sc.plant.disturbance)
    return dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, perturb=perturb, disturbance=disturbance))


# --- one run, as it travels to a worker --------------------------------------------------------------------
def make_job(run: int, text: str, source: str, seed: int, factors: dict[str, float], duration: float | None
             ) -> dict[str, Any]:
    """One run as plain data (builtins only: no path, no checkout, no project class), so a worker anywhere with
    the same bsm-hil installed runs it: the scenario's YAML text as the client read and validated it, the seed,
    the plant factors, the duration override and the client's version."""
    return {"run": run, "scenario": text, "source": source, "seed": seed, "factors": factors,
            "duration": duration, "bsm_hil": _version()}


@functools.lru_cache(maxsize=1)
def _version() -> str:
    from tools.cli import version

    return version()


@functools.lru_cache(maxsize=16)
def _scenario(text: str, source: str) -> Scenario:
    return scenario_from_text(text, source)  # a worker parses each config once, not once per run


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job and return its row: the metrics as scalars, never the timeseries (which stays in the
    worker and is freed with the run), so the parent's memory does not grow with the runs."""
    from tools.sim.metrics import compute_metrics
    from tools.sim.simulator_n import simulate_scenario as simulate  # two-link or N-joint

    if job["bsm_hil"] != _version():
        raise ConfigError(f"sweep worker: bsm-hil {_version()} here, the client runs {job['bsm_hil']}: install the "
                          "same version on every worker")
    seed, factors = job["seed"], job["factors"]
    sc = perturbed(_scenario(job["scenario"], job["source"]).with_overrides(seed=seed, duration_s=job["duration"]),
                   factors)
    m = compute_metrics(simulate(sc))
    row: dict[str, Any] = {"config": sc.name, "seed": seed, **{f"perturb_{k}": v for k, v in factors.items()},
                           "all_constraints_held": m["all_constraints_held"],
                           "all_true_constraints_held": m["all_true_constraints_held"],
                           "controller_faults": m["controller_faults"]}
    pl = m.get("plausibility")
    if pl is not None:  # a false alarm of the firmware's encoder monitor would show here
        row["plausibility_would_fault_at_s"] = pl["would_fault_at_s"]
        row["plausibility_residual_margin_max"] = max(pl["residual_margin"])
    for j, jm in enumerate(m["joints"], start=1):
        for key, val in jm.items():
            if isinstance(val, dict):
                for k2, v2 in val.items():
                    row[f"j{j}_{key}_{k2}"] = v2
            else:
                row[f"j{j}_{key}"] = val
    return row


# --- the sweep -----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Sweep:
    """What a finished (or interrupted) sweep reports; the rows themselves are on disk."""
    planned: int
    done: int = 0
    retried: int = 0            # rows whose run was retried after a worker died
    lost: list[str] = dataclasses.field(default_factory=list)  # runs given up after MAX_ATTEMPTS
    interrupted: bool = False
    summary: str = ""
    first_config_held: bool = True
    error: Exception | None = None  # a run that raised (after the rows done so far were finalised)


def run_sweep(configs: list[str], seeds: int | range, spread: dict[str, Any], jobs: int, out: Path,
              duration: float | None = None, quiet: bool = False, executor: str = "local",
              address: str | None = None, progress: bool = False,
              run_fn: Callable[[dict[str, Any]], dict[str, Any]] = run_job) -> Sweep:
    """Run the sweep, streaming each finished run's row to out/rows.jsonl, then derive sweep.csv, sweep.json,
    margins.png and the summary from that file (also after Ctrl-C: the rows done so far). `run_fn` is the
    worker's function; only tests pass another one (e.g. one that kills its worker once)."""
    from tools.optional import have
    from tools.sim.forked import Prewarmed
    from tools.sim.sweep_out import finalise

    # validate everything first: every config with the overrides (--duration <= 3600 s), the output directory
    texts = {c: read_yaml_text(c) for c in configs}
    spreads = {c: spread_for(scenario_from_text(texts[c], c).with_overrides(duration_s=duration), spread)
               for c in configs}  # an N-joint arm's `mass` is one entry per link of its own (tools.sim.sweep_arm)
    seeds = range(seeds) if isinstance(seeds, int) else seeds
    work = (make_job(i, texts[c], c, seed, draw_factors(seed, spreads[c]), duration)
            for i, (c, seed) in enumerate((c, s) for c in configs for s in seeds))
    res = Sweep(planned=len(configs) * len(seeds))
    out.mkdir(parents=True, exist_ok=True)
    meta = {"configs": configs, "seeds": [seeds.start, seeds.stop], "perturb": spread, "executor": executor}
    # margins.png's matplotlib imports in a child from now on, while this process imports what the runs need
    # (the local pool's workers are forked from it with the core loaded) and the runs go
    drawer = Prewarmed(("matplotlib.figure", "matplotlib.backends.backend_agg"), run_here=not have("matplotlib"))
    try:
        _sweep_runs(work, res, out / "rows.jsonl", (quiet, progress), executor, jobs, address, run_fn)
        with _sigint_ignored():  # nor leave half-written outputs
            res.summary, res.first_config_held = finalise(out, meta, res, summary,
                                                          drawer.call if drawer.proc is not None else None)
    finally:
        drawer.stop()
    if res.error is not None:
        raise res.error
    return res


def _sweep_runs(work: Iterator[dict[str, Any]], res: Sweep, rows: Path, show: tuple[bool, bool], executor: str,
                jobs: int, address: str | None, run_fn: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """The runs, each finished row appended to `rows` (rows.jsonl); a run that raised is kept in res.error."""
    import tools.sim.metrics
    import tools.sim.simulator  # noqa: F401 - loaded once here, inherited by the local pool's forked workers
    from tools.progress import bar
    from tools.sim.sweep_exec import executor_runs
    from tools.sim.sweep_out import RowLog

    with RowLog(rows) as log, bar(res.planned, "sweep", show[0], show[1]) as b:
        runs = executor_runs(executor, work, max(1, min(jobs, res.planned)), address, run_fn)
        try:
            for run, row, attempts, why in runs:
                if row is None:
                    res.lost.append(f"run {run}: {why}")
                else:
                    log.append(run, {**row, "attempts": attempts})
                    res.done += 1
                    res.retried += attempts > 1
                b.update(1)
        except KeyboardInterrupt:
            res.interrupted = True
        except Exception as e:  # noqa: BLE001 - a run that raised: the rows done so far are still finalised
            res.error = e
        finally:
            with _sigint_ignored():  # a second Ctrl-C must not stop the stopping half way
                runs.close()  # stops the workers (terminates them after Ctrl-C), closes a LocalCluster


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():  # only the main thread gets (and sets) signals
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _Summary:
    """The per-config summary, accumulated one row at a time (the rows are read back from disk)."""

    def __init__(self) -> None:
        self.by: dict[str, dict[str, Any]] = {}

    def add(self, r: dict[str, Any]) -> None:
        a = self.by.setdefault(r["config"], {"n": 0, "held": 0, "held_true": 0, "worst": {}, "tv": [],
                                             "pl": True, "alarms": 0, "residual": -math.inf})
        a["n"] += 1
        a["held"] += bool(r["all_constraints_held"])
        a["held_true"] += bool(r["all_true_constraints_held"])
        joints = range(1, 1 + sum(1 for k in r if k.endswith("_margin_delta1")))  # 2, or an N-joint arm's n
        for j in joints:
            for q in ("delta1", "delta2", "s"):
                k = f"j{j} {q}"
                a["worst"][k] = max(a["worst"].get(k, -math.inf), r[f"j{j}_margin_{q}"])
        a["tv"].append(sum(r[f"j{j}_torque_total_variation"] for j in joints))
        if "plausibility_would_fault_at_s" in r:
            a["alarms"] += r["plausibility_would_fault_at_s"] is not None
            a["residual"] = max(a["residual"], r["plausibility_residual_margin_max"])
        else:
            a["pl"] = False

    def text(self) -> str:
        lines = []
        for name, a in self.by.items():
            n, tv = a["n"], sorted(a["tv"])
            lines.append(f"{name}: {a['held']}/{n} runs held all constraints ({a['held_true']}/{n} on the true "
                         f"velocity); worst margins " + ", ".join(f"{k} {v:.3f}" for k, v in a["worst"].items())
                         + f"; median torque TV {tv[len(tv) // 2]:.4g} N m")
            if a["pl"]:
                lines.append(f"  encoder monitor: {a['alarms']}/{n} runs would have faulted; worst residual "
                             f"{a['residual']:.2f} of its limit")
        return "\n".join(lines)


def summary(rows: Iterable[dict[str, Any]]) -> str:
    """`N/M runs held all constraints` and the worst margins per config, in one pass over the rows."""
    acc = _Summary()
    for r in rows:
        acc.add(r)
    return acc.text()


EXECUTORS = ("local", "dask")


def _check_executor(args: Any, runs: int) -> None:
    """--executor / --address / --jobs, refused in one line before anything starts."""
    from tools.optional import have

    executor, address = getattr(args, "executor", "local"), getattr(args, "address", None)
    if address is not None and executor != "dask":
        raise ConfigError(f"--address: only with --executor dask (got --executor {executor})")
    if executor == "dask":
        if not have("distributed"):
            raise ConfigError("--executor dask: Dask distributed is not installed (pip install 'bsm-hil[sweep]')")
        if address is not None:
            from tools.sim.sweep_dask import check_address, probe_scheduler

            check_address(address)
            if args.jobs is not None:
                raise ConfigError("--jobs: not with --address (the cluster's workers set the parallelism)")
            probe_scheduler(address)  # bounded: a silent or garbage server is one line before anything starts


def cmd_sweep(args: Any) -> int:
    from tools.commands.common import out_problem

    problem = out_problem(args.out, "dir")
    if problem:
        raise ConfigError(problem)
    spread = parse_perturb(args.perturb)
    seeds = parse_seeds(args.seeds)
    runs = len(seeds) * len(args.config)
    if runs > MAX_RUNS:
        raise ConfigError(f"--seeds: at most {MAX_RUNS // len(args.config)} seeds with {len(args.config)} "
                          f"config(s), at most {MAX_RUNS} runs (got {len(seeds)})")
    cpus = os.cpu_count() or 1
    if args.jobs is not None and not 1 <= args.jobs <= cpus * JOBS_PER_CPU:
        raise ConfigError(f"--jobs: must be in [1, {cpus * JOBS_PER_CPU}] ({JOBS_PER_CPU} x {cpus} CPUs; got "
                          f"{args.jobs})")
    _check_executor(args, runs)
    res = run_sweep(args.config, seeds, spread, min(args.jobs or cpus, runs), Path(args.out), args.duration,
                    args.quiet, getattr(args, "executor", "local"), getattr(args, "address", None),
                    getattr(args, "progress", False))
    if res.summary:
        print(res.summary)
    if res.retried:
        print(f"{res.retried} runs retried after a worker died (attempts per run in sweep.csv)")
    if res.lost:
        print(f"{len(res.lost)} runs lost: their worker died on every one of {MAX_ATTEMPTS} attempts "
              f"({'; '.join(res.lost[:3])}{' ...' if len(res.lost) > 3 else ''})")
    print(f"wrote rows.jsonl, sweep.csv, sweep.json, margins.png to {args.out}")
    if res.interrupted:
        print(f"bsm-hil sweep: interrupted after {res.done}/{res.planned} runs; the rows done so far are in "
              f"{args.out}", file=sys.stderr)
        return 130
    if res.lost:
        return 1
    return 1 if (args.check and not res.first_config_held) else 0
