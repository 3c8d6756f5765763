"""PNG figures in the style of the paper's figures 3-7 (matplotlib, Agg backend).

Why decimated: a figure 990 px wide shows about 2000 points per line, so each line is drawn from its min/max
envelope (every peak kept) rather than from the 200 001 ticks of a 10 kHz run; drawing them all cost most of
`bsm-hil sim`'s time. The figures are laid out by hand (no tight_layout, which draws each figure once more) and
written with light PNG compression.

Why this module imports only numpy at its top: `bsm-hil sim` forks its figure drawer (figures_drawer) right
after numpy is imported and before the simulator's modules, so the drawer's matplotlib import starts as early
as it can without importing anything twice; the drawer imports this module and matplotlib, nothing else."""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from tools.sim.forked import Prewarmed
    from tools.sim.simulator import SimResult

MAX_POINTS = 2000       # per line: about the figure's width in pixels
PNG = {"compress_level": 3}  # zlib level: 6 (the default) costs twice the time for 10 % smaller files
LAW_STYLE = {"bsm": dict(color="tab:blue", lw=1.0), "smc": dict(color="tab:red", lw=0.8, alpha=0.8)}


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation: keeps every peak visible (a constraint plot must not hide one)."""
    n = len(t)
    if n <= max_points:
        return t, y
    b = -(-n // (max_points // 2))  # samples per bucket, rounded up: at most max_points points
    m = (n // b) * b
    tb = t[:m].reshape(-1, b)
    yb = y[:m].reshape(-1, b)
    lo, hi = yb.argmin(axis=1), yb.argmax(axis=1)
    rows = np.arange(len(tb))
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    if m < n:  # the last, partial bucket: its peaks too
        i, j = sorted((m + int(np.argmin(y[m:])), m + int(np.argmax(y[m:]))))
        tt, yy = np.append(tt, (t[i], t[j])), np.append(yy, (y[i], y[j]))
    return tt, yy


Line = tuple[np.ndarray, np.ndarray]  # (t, y), decimated


def figure_lines(res: SimResult, primary: bool = True) -> dict[str, Line]:
    """Every line the figures draw from one run, decimated (`envelope`), by name: computed where the series
    lives, so a comparison law's process sends ~0.3 MB of lines instead of its 20 MB series, and the drawing
    needs nothing but these (draw_figures). A comparison (`primary` False) draws no velocity or reference."""
    from tools.sim.metrics import reference_velocity

    t = res.column("t")
    vref = reference_velocity(res.scenario.controller.reference, t)
    lines = {}
    for j in range(2):
        n = str(j + 1)
        q, dq_hat = res.column("q" + n), res.column(f"dq{n}_hat")
        if primary:
            if res.ground_truth:
                lines["dq" + n] = envelope(t, res.column("dq" + n))
            lines[f"dq{n}_hat"] = envelope(t, dq_hat)
            lines["qd" + n] = envelope(t, res.column("qd" + n))
        lines["q" + n] = envelope(t, q)
        lines["s" + n] = envelope(t, res.column("s" + n))
        lines["delta1_" + n] = envelope(t, q - res.column("qd" + n))
        lines["delta2_" + n] = envelope(t, dq_hat - vref[:, j])
    return lines


def figure_spec(primary: SimResult) -> dict[str, Any]:
    """What the figures take from the primary run besides its lines: the titles' name and law, the bounds."""
    c = primary.scenario.controller
    return {"name": primary.scenario.name, "law": c.law, "ks": tuple(c.ks), "kb1": tuple(c.kb1),
            "kb2": tuple(c.kb2)}


def _bounds(ax, bound: float, label: str) -> None:  # noqa: ANN001
    ax.axhline(bound, color="k", ls="--", lw=0.8, label=label)
    ax.axhline(-bound, color="k", ls="--", lw=0.8)


FIGURES = ("fig3_velocity_estimate.png", "fig4_tracking.png", "fig5_sliding_surface.png", "fig6_delta1.png",
           "fig7_delta2.png")


def figures_drawer() -> Prewarmed:
    """A child importing matplotlib from now on (and drawing a first text: the fonts), beside the caller's runs,
    to draw the figures later (`draw`, sent by tools.sim.report.write_sim_outputs); without two CPUs the
    drawing is the caller's."""
    from tools.sim.forked import Prewarmed, parallel_ok

    return Prewarmed(("matplotlib.figure", "matplotlib.backends.backend_agg"), run_here=not parallel_ok(),
                     warm=warm)


def draw(out: Path, spec: dict[str, Any], lines: dict[str, dict[str, Line]], processes: int = 1) -> list[str] | str:
    """The figures' file names, or the one line saying why there are none (matplotlib missing). `processes`:
    the five figures in that many groups, the first drawn here, the others each by a process forked from this
    one with matplotlib imported (tools.sim.report passes drawers())."""
    from tools.optional import plotting_missing
    from tools.sim.forked import Forked

    if why := plotting_missing():
        return why
    size = -(-len(FIGURES) // max(1, processes))
    groups = [FIGURES[i:i + size] for i in range(0, len(FIGURES), size)]
    others = [Forked(draw_figures, out, spec, lines, g) for g in groups[1:]]
    try:
        files = draw_figures(out, spec, lines, groups[0])
        for f in others:
            files += f.result()
    finally:
        for f in others:
            f.stop()
    return [p.name for p in files]


def drawers() -> int:
    """How many processes draw the figures: one a CPU, at most one a figure (two here: three, one more than the
    CPUs, measured no faster side by side on this 2-vCPU host, docs/benchmarks.md)."""
    from tools.sim.forked import cpus, parallel_ok

    return min(len(FIGURES), cpus()) if parallel_ok() else 1


def warm() -> None:
    """A first text drawn on an Agg canvas: the font files loaded and the font lookups cached, in a drawer that
    waits for the series (tools.sim.report.figures_drawer) rather than on the way to the first figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    f = Figure(figsize=(1, 1))
    f.text(0.5, 0.5, "±Δ1,2 q̂' − q*'")
    FigureCanvasAgg(f).draw()


def write_plots(out: Path, results: dict[str, SimResult], only: Collection[str] | None = None) -> list[Path]:
    """Figures for the primary run and, where given, the comparison law (`only`: those of FIGURES). Returns the
    files."""
    lines = {law: figure_lines(r, i == 0) for i, (law, r) in enumerate(results.items())}
    return draw_figures(out, figure_spec(next(iter(results.values()))), lines, only)


def draw_figures(out: Path, spec: dict[str, Any], lines: dict[str, dict[str, Line]],
                 only: Collection[str] | None = None) -> list[Path]:
    """The figures from decimated lines (figure_lines, by law, the primary first) and the primary's
    figure_spec; `only`: those of FIGURES. Returns the files."""
    from matplotlib.figure import Figure  # here, not at the top: envelope() and FIGURES are used without drawing

    out.mkdir(parents=True, exist_ok=True)
    primary = next(iter(lines.values()))
    files = []
    # one figure for all five, its lines and legends replaced between them: the axes and their ticks (most of
    # matplotlib's cost per figure) are built once; the canvas is Agg (Figure without pyplot)
    f = Figure(figsize=(9, 6))
    axes = f.subplots(2, 1, sharex=True)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    f.subplots_adjust(left=0.09, right=0.98, bottom=0.08, top=0.93, hspace=0.08)

    def fig(name: str, title: str, draw) -> None:  # noqa: ANN001
        if only is not None and name not in only:
            return
        for j, ax in enumerate(axes):
            for line in list(ax.lines):
                line.remove()
            if (old := ax.get_legend()) is not None:
                old.remove()
            draw(str(j + 1), ax)
            ax.relim()
            ax.autoscale_view()
            ax.legend(loc="upper right", fontsize=8)
        f.suptitle(title)
        path = out / name
        f.savefig(path, dpi=110, pil_kwargs=PNG)
        files.append(path)

    def velocity(n: str, ax) -> None:  # noqa: ANN001
        if "dq" + n in primary:  # the true velocity: none from a real drive
            ax.plot(*primary["dq" + n], color="k", lw=1.0, label=f"q'{n} (true)")
        ax.plot(*primary[f"dq{n}_hat"], color="tab:orange", lw=0.8, ls="--", label=f"q'{n} estimate")
        ax.set_ylabel(f"joint {n} velocity [rad/s]")

    def tracking(n: str, ax) -> None:  # noqa: ANN001
        ax.plot(*primary["qd" + n], color="k", ls="--", lw=1.0, label=f"q*{n}")
        for law, ls in lines.items():
            ax.plot(*ls["q" + n], label=law.upper(), **LAW_STYLE[law])
        ax.set_ylabel(f"q{n} [rad]")

    def sliding(n: str, ax) -> None:  # noqa: ANN001
        for law, ls in lines.items():
            ax.plot(*ls["s" + n], label=f"{law.upper()} s{n}", **LAW_STYLE[law])
        ks = spec["ks"][int(n) - 1]
        _bounds(ax, ks, f"±Ks = {ks:g}")
        ax.set_ylabel(f"s{n}")

    def delta1(n: str, ax) -> None:  # noqa: ANN001
        for law, ls in lines.items():
            ax.plot(*ls["delta1_" + n], label=law.upper(), **LAW_STYLE[law])
        kb1 = spec["kb1"][int(n) - 1]
        _bounds(ax, kb1, f"±Kb1 = {kb1:g}")
        ax.set_ylabel(f"Δ1,{n} [rad]")

    def delta2(n: str, ax) -> None:  # noqa: ANN001
        for law, ls in lines.items():
            ax.plot(*ls["delta2_" + n], label=f"{law.upper()} (estimate)", **LAW_STYLE[law])
        kb2 = spec["kb2"][int(n) - 1]
        _bounds(ax, kb2, f"±Kb2 = {kb2:g}")
        ax.set_ylabel(f"Δ2,{n} [rad/s]")

    name = spec["name"]
    fig(FIGURES[0], f"{name}: velocity estimate vs truth ({spec['law'].upper()})", velocity)
    fig(FIGURES[1], f"{name}: tracking", tracking)
    fig(FIGURES[2], f"{name}: sliding variable s (controller's) with ±Ks", sliding)
    fig(FIGURES[3], f"{name}: position error Δ1 with ±Kb1", delta1)
    fig(FIGURES[4], f"{name}: velocity error Δ2 (q̂' − q*') with ±Kb2", delta2)
    return files
