"""Write a simulation's outputs: metrics.json, timeseries.csv, figures, and a text summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from tools.optional import plotting_missing
from tools.sim.metrics import compute_metrics, settings
from tools.sim.simulator import COLUMNS, SimResult


def write_timeseries(path: Path, res: SimResult) -> None:
    cols = getattr(res, "columns", COLUMNS)  # an N-joint result names its own
    np.savetxt(path, res.series, delimiter=",", header=",".join(cols), comments="", fmt="%.10g")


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


def write_sim_outputs(out: Path, results: dict[str, SimResult], plots: bool = True) -> str:
    """The first entry of `results` is the primary run; the others are comparisons."""
    out.mkdir(parents=True, exist_ok=True)
    primary_law, primary = next(iter(results.items()))
    doc = {"settings": settings(primary), **compute_metrics(primary)}
    comparisons = {law: compute_metrics(r) for law, r in results.items() if law != primary_law}
    if comparisons:
        doc["comparison"] = comparisons
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    write_timeseries(out / "timeseries.csv", primary)
    files = ["metrics.json", "timeseries.csv"]
    parts = []
    if plots and (why := plotting_missing()):
        parts.append(why)
    elif plots and hasattr(primary, "joint_bounds"):
        parts.append("figures: the paper's figures are drawn for the two-link arm only (docs/arm.md)")
    elif plots:
        from tools.sim.plots import write_plots

        files += [p.name for p in write_plots(out, results)]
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
