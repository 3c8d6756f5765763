"""Write a simulation's outputs: metrics.json, timeseries.npz (and timeseries.csv on request), figures, and a
text summary; `simulate_and_write` is `bsm-hil sim` (a two-link or an N-joint scenario,
tools.sim.simulator_n.simulate_scenario): the laws run side by side on the two cores (tools.sim.forked) while a
drawer forked at the command's start imports matplotlib; then the drawer and its own fork draw the figures from
the decimated lines while this process writes metrics.json and the series (docs/benchmarks.md, the fourth
session of round 3: matplotlib was imported twice, after the loops).

Why .npz: one array per column, written at disk speed (20 MB for the paper's 200 001 ticks in ~30 ms, against
~0.7 s to format the same as text) and read back by name with numpy.load(path)["q1"]; the CSV stays for
outside tools and for byte comparisons (`bsm-hil sim --csv`; `bsm-hil run` writes both).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil_contracts.scenario import Scenario
from tools.optional import plotting_missing
from tools.sim.forked import Forked, Prewarmed, parallel_ok
from tools.sim.metrics import compute_metrics, settings
from tools.sim.simulator import COLUMNS, SimResult
from tools.sim.simulator_n import simulate_scenario  # two-link or N-joint

Metrics = dict[str, Any]
Lines = dict[str, tuple[np.ndarray, np.ndarray]]  # a run's decimated figure lines (tools.sim.plots.figure_lines)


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


def _arm_plots(out: Path, res: SimResult) -> list[str] | str:
    """The N-joint figure's file names, or the one line saying matplotlib is missing."""
    if why := plotting_missing():
        return why
    from tools.sim.plots_arm import write_arm_plots

    return [p.name for p in write_arm_plots(out, res)]


def _law_run(sc: Scenario, law: str, lines: bool) -> tuple[SimResult, Metrics, Lines | None]:
    """One law's run, its metrics and (`lines`) its figures' decimated lines: what a comparison's child does.
    The result goes back without its series (an empty one, the same columns): the parent writes only the
    primary's series, and sending 20 MB through the pipe cost both processes more than the lines do."""
    res = simulate_scenario(sc.with_overrides(law=law))
    figure = _figure_lines(res, False) if lines else None
    return dataclasses.replace(res, series=res.series[:0]), compute_metrics(res), figure


def _figure_lines(res: SimResult, primary: bool) -> Lines | None:
    if hasattr(res, "joint_bounds"):  # an N-joint result: its figure (plots_arm) draws from the series
        return None
    from tools.sim.plots import figure_lines  # numpy only: the lines are decimated where the series is

    return figure_lines(res, primary)


def simulate_and_write(out: Path, sc: Scenario, laws: list[str], plots: bool = True, csv: bool = False,
                       progress: Callable[[str], Callable[[float], None]] | None = None,
                       drawer: Prewarmed | None = None) -> str:
    """`bsm-hil sim`: the scenario under each of `laws` (the first is the primary), then the outputs. The other
    law runs in a forked child beside the primary, its metrics and its figures' lines computed there too; with
    one CPU they run one after the other, with the same results. `drawer`: a child that has been importing
    matplotlib since the command started (tools.sim.plots.figures_drawer); it draws the figures while this
    process writes."""
    side = parallel_ok()
    others = {law: Forked(_law_run, sc, law, plots, run_here=not side) for law in laws[1:]}
    try:
        primary = simulate_scenario(sc.with_overrides(law=laws[0]),
                                    None if progress is None else progress(laws[0]))
        results, metrics = {laws[0]: primary}, {}
        # the primary's lines while the comparison's child still works (its metrics): the figures wait for both
        lines = {laws[0]: _figure_lines(primary, True) if plots else None}
        for law, f in others.items():
            results[law], metrics[law], lines[law] = f.result()
    finally:
        for f in others.values():
            f.stop()
    return write_sim_outputs(out, results, plots, csv, metrics, drawer=drawer, lines=lines)


def write_sim_outputs(out: Path, results: dict[str, SimResult], plots: bool = True, csv: bool = True,
                      metrics: dict[str, Metrics] | None = None, drawer: Prewarmed | None = None,
                      lines: dict[str, Lines | None] | None = None) -> str:
    """The first entry of `results` is the primary run; the others are comparisons (`metrics`, `lines`: those
    already computed, by law). `drawer` (tools.sim.plots.figures_drawer): the figures are drawn there, by one
    process a CPU, while this one writes the metrics and the series; without one they are drawn here after
    them."""
    out.mkdir(parents=True, exist_ok=True)
    primary_law, primary = next(iter(results.items()))
    parts, files = [], ["metrics.json", "timeseries.npz"] + (["timeseries.csv"] if csv else [])
    split = drawer is not None and drawer.proc is not None  # a drawer child: it forks more of them
    drawer = Prewarmed((), run_here=True) if drawer is None else drawer  # or the same call, here, later
    if plots:  # the figures start first: they are the longest part
        if hasattr(primary, "joint_bounds"):  # an N-joint result: one panel per joint (plots_arm)
            drawer.send(_arm_plots, out, primary)
        else:
            from tools.sim.plots import draw, drawers, figure_spec

            by_law = {law: (lines or {}).get(law) or _figure_lines(r, law == primary_law)
                      for law, r in results.items()}
            drawer.send(draw, out, figure_spec(primary), by_law, drawers() if split else 1)
    doc = {"settings": settings(primary), **compute_metrics(primary)}
    comparisons = {law: (metrics or {}).get(law) or compute_metrics(r) for law, r in results.items()
                   if law != primary_law}
    if comparisons:
        doc["comparison"] = comparisons
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    write_timeseries_npz(out / "timeseries.npz", primary)
    if csv:
        write_timeseries(out / "timeseries.csv", primary)
    if plots:
        drawn = drawer.result()
        if isinstance(drawn, str):  # matplotlib is missing: the one line
            parts.append(drawn)
        else:
            files += drawn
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

