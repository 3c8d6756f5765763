"""Write a simulation's outputs: metrics.json, timeseries.npz (and timeseries.csv on request), figures, and a
text summary; `simulate_and_write` is `bsm-hil sim` (a two-link or an N-joint scenario,
tools.sim.simulator_n.simulate_scenario): the laws run side by side on the two cores, then the
figures are drawn by two processes at once (tools.sim.forked).

Why .npz: one array per column, written at disk speed (20 MB for the paper's 200 001 ticks in ~30 ms, against
~0.7 s to format the same as text) and read back by name with numpy.load(path)["q1"]; the CSV stays for
outside tools and for byte comparisons (`bsm-hil sim --csv`; `bsm-hil run` writes both).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

import numpy as np

from hil_contracts.scenario import Scenario
from tools.optional import plotting_missing
from tools.sim.forked import Forked, parallel_ok
from tools.sim.metrics import compute_metrics, settings
from tools.sim.simulator import COLUMNS, SimResult
from tools.sim.simulator_n import simulate_scenario  # two-link or N-joint

Metrics = dict[str, Any]


def write_timeseries(path: Path, res: SimResult) -> None:
    cols = getattr(res, "columns", COLUMNS)  # an N-joint result names its own
    np.savetxt(path, res.series, delimiter=",", header=",".join(cols), comments="", fmt="%.10g")


def write_timeseries_npz(path: Path, res: SimResult) -> None:
    """One array per column (uncompressed: the time is in the formatting, not the bytes)."""
    cols = getattr(res, "columns", COLUMNS)
    np.savez(path, **{name: np.ascontiguousarray(res.series[:, i]) for i, name in enumerate(cols)})


def verdict_table(metrics: dict[str, Any]) -> str:
    """Per-joint max |x| / bound, paper's definition and true velocity."""
    truth = metrics.get("ground_truth", True)
    lines = [f"{'':8}{'|D1|/Kb1':>10}{'|D2|/Kb2':>10}{'|s|/Ks':>9}" + (f"{'true D2':>9}{'true s':>8}" if truth else "")
             + f"{'peak tau':>10}{'TV tau':>11}{'hits':>6}"]
    for j, m in enumerate(metrics["joints"]):
        lines.append(f"joint {j + 1:<2}{m['margin_delta1']:>10.3f}{m['margin_delta2']:>10.3f}{m['margin_s']:>9.3f}"
                     + (f"{m['margin_delta2_true']:>9.3f}{m['margin_s_true']:>8.3f}" if truth else "")
                     + f"{m['peak_torque']:>10.3f}{m['torque_total_variation']:>11.4g}{m['barrier_hits']:>6}")
    return "\n".join(lines)


def _law_run(sc: Scenario, law: str) -> tuple[SimResult, Metrics]:
    res = simulate_scenario(sc.with_overrides(law=law))
    return res, compute_metrics(res)


def simulate_and_write(out: Path, sc: Scenario, laws: list[str], plots: bool = True, csv: bool = False,
                       progress: Callable[[str], Callable[[float], None]] | None = None) -> str:
    """`bsm-hil sim`: the scenario under each of `laws` (the first is the primary), then the outputs. The other
    law runs in a forked child beside the primary, its metrics computed there too; with one CPU they run one
    after the other, with the same results."""
    side = parallel_ok()
    others = {law: Forked(_law_run, sc, law, run_here=not side) for law in laws[1:]}
    try:
        primary = simulate_scenario(sc.with_overrides(law=laws[0]),
                                    None if progress is None else progress(laws[0]))
        results, metrics = {laws[0]: primary}, {}
        for law, f in others.items():
            results[law], metrics[law] = f.result()
    finally:
        for f in others.values():
            f.stop()
    return write_sim_outputs(out, results, plots, csv, metrics, side)


def write_sim_outputs(out: Path, results: dict[str, SimResult], plots: bool = True, csv: bool = True,
                      metrics: dict[str, Metrics] | None = None, side_by_side: bool = False) -> str:
    """The first entry of `results` is the primary run; the others are comparisons (`metrics`: those already
    computed, by law). `side_by_side`: the figures are drawn by a forked child and this process at once."""
    out.mkdir(parents=True, exist_ok=True)
    primary_law, primary = next(iter(results.items()))
    parts, files = [], ["metrics.json", "timeseries.npz"] + (["timeseries.csv"] if csv else [])
    drawer: Forked | None = None
    mine: Collection[str] | None = None
    if plots and hasattr(primary, "joint_bounds"):  # an N-joint result (tools.sim.simulator_n)
        parts.append("figures: the paper's figures are drawn for the two-link arm only (docs/arm.md)")
        plots = False
    if plots and side_by_side:  # the child finds out whether matplotlib imports (its import is the slow part)
        from tools.sim.plots import FIGURES

        mine, theirs = FIGURES[:2], FIGURES[2:]  # this process also writes the metrics and the series
        drawer = Forked(_plots, out, results, theirs)
    try:
        doc = {"settings": settings(primary), **compute_metrics(primary)}
        comparisons = {law: (metrics or {}).get(law) or compute_metrics(r) for law, r in results.items()
                       if law != primary_law}
        if comparisons:
            doc["comparison"] = comparisons
        (out / "metrics.json").write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
        write_timeseries_npz(out / "timeseries.npz", primary)
        if csv:
            write_timeseries(out / "timeseries.csv", primary)
        drawn = [_plots(out, results, mine)] if plots else []
        if drawer is not None:
            drawn.append(drawer.result())
    finally:
        if drawer is not None:
            drawer.stop()
    for d in drawn:
        if isinstance(d, str):  # matplotlib is missing: one line, once
            parts += [d] if d not in parts else []
        else:
            files += d
    for law, r in results.items():
        m = doc if law == primary_law else comparisons[law]
        ok = "HELD" if m["all_constraints_held"] else "VIOLATED"
        if r.ground_truth:
            ok_true = "on true velocity: " + ("held" if m["all_true_constraints_held"] else "violated")
        else:
            ok_true = "measured positions and the observer's velocity: no ground truth from a real drive"
        parts.append(f"{r.scenario.name} {law.upper()} at {r.scenario.controller.rate_hz:g} Hz, seed "
                     f"{r.scenario.run.seed}: constraints {ok} ({ok_true}); "
                     f"sim {r.wall_s:.2f} s wall\n{verdict_table(m)}")
    parts.append(f"wrote {', '.join(files)} to {out}")
    return "\n".join(parts)


def _plots(out: Path, results: dict[str, SimResult], only: Collection[str] | None) -> list[str] | str:
    """The figures' file names, or the one line saying why there are none (matplotlib missing)."""
    if why := plotting_missing():
        return why
    from tools.sim.plots import write_plots  # matplotlib only when drawing

    return [p.name for p in write_plots(out, results, only)]
