"""One long run's analysis on two cores: the loop and latency-chain sections and their figures in a forked child,
every other section and figure here, at the same time.

Why: after the parallel read (tools.recording.parallel) an hour's sections and figures ran on one core while the
other sat idle. The latency chain (unique, intersect and sort over millions of cycles) is about half of the
sections' CPU, and the four figures that read it or the loop section (the two histograms, the loop timeline, the
chain's boxes) about two thirds of the figures'. The child starts as a copy of this process, the run's columns
already in memory (fork: nothing is copied unless written), and sends back only its two sections and the paths
of its figures, never the per-cycle series. The report is built from the same section functions, key for key
in the same order (tools.analysis.run.report_of), and the figures go into report.html in write_plots' order, so
the outputs are those of one process (tests/test_analyze.py compares them).

Used for one run of at least SPLIT_MIN_FRAMES frames where fork and two CPUs are there (a short run: the
second process' matplotlib import would cost more than it saves); otherwise tools.analysis.run does it all here.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from tools.analysis.latency import latency_chain, loop_section
from tools.analysis.load import Analysis, RunData
from tools.analysis.report import FIGURES, write_plots

SPLIT_MIN_FRAMES = 500_000  # ~4 min of README command 1's recording (2 frames a ms)
TIMING_FIGURES = ("lateness_hist.png", "work_hist.png", "loop_timeline.png", "latency_chain.png")


def split_ok(rd: RunData) -> bool:
    from tools.sim.forked import parallel_ok

    return len(rd.frames) >= SPLIT_MIN_FRAMES and parallel_ok()


def _timing_part(rd: RunData, out: Path, plots: bool) -> tuple[dict[str, Any], dict[str, Any], list[Path]]:
    """(the loop section, the latency chain's, the paths of TIMING_FIGURES drawn): the child's share."""
    loop = loop_section(rd)
    chain_out, chain = latency_chain(rd)
    files: list[Path] = []
    if plots:  # these figures read the run, the loop section and the chain's series (report.world_clock too)
        files = write_plots(out, [Analysis(rd, {"run": dict(rd.run), "loop": loop, "latency_chain": chain_out},
                                           chain, {})], TIMING_FIGURES)
    return loop, chain_out, files


def analyze_split(rd: RunData, out: Path, bitrate: float, config: str | None, plots: bool
                  ) -> tuple[Analysis, list[Path]]:
    """The run's Analysis (its report complete; the chain's series stayed in the child) and the figures drawn."""
    from tools.analysis.run import other_sections, report_of
    from tools.sim.forked import Forked

    t0 = time.perf_counter()
    child = Forked(_timing_part, rd, out, plots)
    try:
        secs, cons = other_sections(rd, bitrate, config)
        mine: list[Path] = []
        if plots:  # these read only the other sections (bus load, constraints, an ODrive bus') and the run
            partial = Analysis(rd, report_of(rd, {}, {}, secs, t0), {}, cons)
            mine = write_plots(out, [partial], [f for f in FIGURES if f not in TIMING_FIGURES])
        loop, chain_out, theirs = child.result()
    finally:
        child.stop()
    return Analysis(rd, report_of(rd, loop, chain_out, secs, t0), {}, cons), theirs + mine
