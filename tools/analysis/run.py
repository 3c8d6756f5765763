"""Analysing runs: the sections of one run, report.json of one or several (compared), `bsm-hil analyze`."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tools.analysis.arm import arm_report, is_arm, write_arm_html
from tools.analysis.bus import bus_load_section, frames_section
from tools.analysis.cia402_bus import cia402_section
from tools.analysis.constraints import constraints_section, telemetry_section, torque_section
from tools.analysis.latency import latency_chain, loop_section
from tools.analysis.load import Analysis, RunData, load
from tools.analysis.odrive_bus import odrive_section
from tools.analysis.report import summary_text, write_html, write_plots
from tools.analysis.split import analyze_split, split_ok
from tools.optional import plotting_missing
from tools.progress import DELAY_S, bar

DEFAULT_BITRATE = 1_000_000  # docs/bus.md: the rate to use for 1 kHz control


def analyze(rd: RunData, bitrate: float = DEFAULT_BITRATE, config: str | None = None) -> Analysis:
    t0 = time.perf_counter()
    secs, cons = other_sections(rd, bitrate, config)
    chain_out, chain = latency_chain(rd)
    return Analysis(rd, report_of(rd, loop_section(rd), chain_out, secs, t0), chain, cons)


def other_sections(rd: RunData, bitrate: float, config: str | None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Every section but the loop and the latency chain (tools.analysis.split computes those beside these), and
    the constraint series the figures draw."""
    cons_out, cons = constraints_section(rd, config)
    secs = {"frames": frames_section(rd), "bus_load": bus_load_section(rd, bitrate), "constraints": cons_out,
            "torque": torque_section(rd), "telemetry": telemetry_section(rd)}
    odrive, cia = odrive_section(rd), cia402_section(rd, bitrate)
    if odrive is not None:  # an ODrive CAN Simple bus: per-axis timing from frames alone
        secs["odrive"] = odrive
    if cia is not None:  # a CiA 402 bus: bits and timing per SYNC cycle
        secs["cia402"] = cia
    return secs, cons


def report_of(rd: RunData, loop: dict[str, Any], chain_out: dict[str, Any], secs: dict[str, Any],
              t0: float) -> dict[str, Any]:
    """One run's report, its keys in report.json's order."""
    rep: dict[str, Any] = {
        "file": rd.path, "format": rd.kind, "library": rd.library, "truncated": rd.truncated,
        "run": {k: v for k, v in rd.run.items()},
        "versions": rd.metadata.get("versions", {}),
        "dbc_sha256": rd.metadata.get("dbc", {}).get("sha256"),
        "loop": loop,
        "latency_chain": chain_out,
        **{k: secs[k] for k in ("frames", "bus_load", "constraints", "torque", "telemetry")},
        "events": rd.events[:200],
        **{k: secs[k] for k in ("odrive", "cia402") if k in secs},
    }
    rep["timing_s"] = {"load": round(rd.load_s, 3), "analysis": round(time.perf_counter() - t0, 3)}
    return rep


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run_analysis(paths: list[str], out: Path, bitrate: float = DEFAULT_BITRATE, config: str | None = None,
                 plots: bool = True, loaded: list[RunData] | None = None) -> dict[str, Any]:
    """Analyse one or more files (or the RunData already `loaded` from them); writes report.json, the PNGs
    and report.html into `out`. Every input is read before anything is written."""
    loaded = loaded if loaded is not None else [load(p) for p in paths]
    if any(is_arm(rd) for rd in loaded):  # an N-joint arm recording: its own sections (tools/analysis/arm.py)
        return _arm_analysis(loaded, out, bitrate, plots)
    plots = plots and not plotting_missing()
    out.mkdir(parents=True, exist_ok=True)
    if len(loaded) == 1 and split_ok(loaded[0]):  # one long run: its sections and figures on two cores
        a, images = analyze_split(loaded[0], out, bitrate, config, plots)
        runs = [a]
    else:
        runs = [analyze(rd, bitrate, config) for rd in loaded]
        images = write_plots(out, runs) if plots else []
    doc = runs[0].report if len(runs) == 1 else {"runs": [a.report for a in runs], "compare": _compare(runs)}
    doc = _clean(doc)
    (out / "report.json").write_text(json.dumps(doc, indent=1) + "\n")
    write_html(out, runs, images)
    return doc


def _arm_analysis(loaded: list[RunData], out: Path, bitrate: float, plots: bool) -> dict[str, Any]:
    """report.json and report.html of one N-joint arm recording (the two-link figures do not apply to it)."""
    if len(loaded) > 1:
        raise ValueError(f"{loaded[0].path if is_arm(loaded[0]) else loaded[1].path}: an N-joint arm recording is "
                         "analysed on its own, not compared with others")
    series: dict[str, Any] = {}
    doc = _clean(arm_report(loaded[0], bitrate, series))
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(doc, indent=1) + "\n")
    images = []
    if plots and not plotting_missing():
        from tools.analysis.arm_plots import write_arm_plots

        images = write_arm_plots(out, series, doc)
    write_arm_html(out, doc, images)
    return doc


def _compare(runs: list[Analysis]) -> dict[str, Any]:
    """Key figures side by side (one list entry per run, in the order given)."""
    def g(a: Analysis, *path: str) -> Any:
        d: Any = a.report
        for p in path:
            d = d.get(p) if isinstance(d, dict) else None
        return d
    keys = {"lateness_p99_us": ("loop", "lateness_us", "p99"), "lateness_max_us": ("loop", "lateness_us", "max"),
            "work_p99_us": ("loop", "work_us", "p99"), "overruns": ("loop", "overruns"),
            "encoder_to_torque_p99_us": ("latency_chain", "stages_us", "encoder_bus_to_torque_bus", "p99"),
            "sample_to_applied_p99_us": ("latency_chain", "stages_us", "sample_to_applied", "p99"),
            "bus_load_mean": ("bus_load", "load_mean"), "all_constraints_held": ("constraints", "all_constraints_held")}
    return {"files": [a.rd.path for a in runs], **{k: [g(a, *p) for a in runs] for k, p in keys.items()}}



def read_problem(rd: RunData) -> tuple[str | None, str | None]:
    """(error, warning) of one loaded input: an error when nothing could be read from it, a warning with the
    count kept when a truncated or partly bad file was partly read."""
    if rd.kind == "mcap" and rd.truncated:
        if rd.records == 0:
            return f"{rd.path}: truncated, nothing readable ({rd.stop_reason or 'no complete record'})", None
        return None, f"{rd.path}: truncated ({rd.stop_reason}): analysed the {rd.records} messages read before it"
    if rd.bad_lines:
        if len(rd.frames) == 0:
            return f"{rd.first_bad_line}; no frame readable ({rd.bad_lines} bad lines)", None
        return None, f"{rd.first_bad_line}; skipped {rd.bad_lines} bad lines, kept {len(rd.frames)} frames"
    return None, None


def cmd_analyze(args: argparse.Namespace) -> int:
    from tools.commands.common import input_problem, out_problem, refuse

    for f in args.files:
        if (rc := refuse("analyze", input_problem(f))) is not None:
            return rc
    if (rc := refuse("analyze", out_problem(args.out, "dir"))) is not None:
        return rc
    if (rc := refuse("analyze", input_problem(args.config, "--config") if args.config else None)) is not None:
        return rc
    out = Path(args.out) if args.out else Path(args.files[0]).resolve().parent / "analysis"
    # a bar over the steps (read each file, then the analysis): an hour-long MCAP takes some 20 s
    steps = bar(len(args.files) + 1, "analyze", args.quiet, getattr(args, "progress", False), unit="step",
                delay=DELAY_S)
    try:
        with steps:
            loaded = []
            for f in args.files:
                loaded.append(load(f, getattr(args, "max_decompressed", None)))
                steps.update(1)
            for rd in loaded:
                error, warning = read_problem(rd)
                if error:
                    steps.close()
                    print(f"bsm-hil analyze: {error}", file=sys.stderr)
                    return 2
                if warning:
                    steps.write(f"bsm-hil analyze: warning: {warning}", file=sys.stderr)
            doc = run_analysis(args.files, out, args.bitrate, args.config, plots=not args.no_plots, loaded=loaded)
            steps.update(1)
    except ValueError as e:
        print(f"bsm-hil analyze: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary_text(doc))
        print(f"wrote report.json, report.html and plots to {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from tools.commands.analyze import add_arguments

    p = argparse.ArgumentParser(prog="bsm-hil analyze", description=__doc__.splitlines()[0])
    add_arguments(p)
    return cmd_analyze(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
