"""PNG figures in the style of the paper's figures 3-7 (matplotlib, Agg backend).

Why decimated: a figure 990 px wide shows about 2000 points per line, so each line is drawn from its min/max
envelope (every peak kept) rather than from the 200 001 ticks of a 10 kHz run; drawing them all cost most of
`bsm-hil sim`'s time. The figures are laid out by hand (no tight_layout, which draws each figure once more) and
written with light PNG compression."""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path

import numpy as np

from tools.sim.metrics import reference_velocity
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


def _ref_velocity(res: SimResult) -> np.ndarray:
    return reference_velocity(res.scenario.controller.reference, res.column("t"))


def _bounds(ax, t: np.ndarray, bound: float, label: str) -> None:  # noqa: ANN001
    ax.axhline(bound, color="k", ls="--", lw=0.8, label=label)
    ax.axhline(-bound, color="k", ls="--", lw=0.8)


FIGURES = ("fig3_velocity_estimate.png", "fig4_tracking.png", "fig5_sliding_surface.png", "fig6_delta1.png",
           "fig7_delta2.png")


def write_plots(out: Path, results: dict[str, SimResult], only: Collection[str] | None = None) -> list[Path]:
    """Figures for the primary run and, where given, the comparison law (`only`: those of FIGURES). Returns the
    files."""
    from matplotlib.figure import Figure  # here, not at the top: envelope() and FIGURES are used without drawing

    out.mkdir(parents=True, exist_ok=True)
    primary = next(iter(results.values()))
    c = primary.scenario.controller
    ks = c.ks
    vref = {law: _ref_velocity(r) for law, r in results.items()} if only is None or FIGURES[4] in only else {}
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
            draw(j, ax)
            ax.relim()
            ax.autoscale_view()
            ax.legend(loc="upper right", fontsize=8)
        f.suptitle(title)
        path = out / name
        f.savefig(path, dpi=110, pil_kwargs=PNG)
        files.append(path)

    def velocity(j: int, ax) -> None:  # noqa: ANN001
        n = str(j + 1)
        t = primary.column("t")
        if primary.ground_truth:
            ax.plot(*envelope(t, primary.column("dq" + n)), color="k", lw=1.0, label=f"q'{n} (true)")
        ax.plot(*envelope(t, primary.column(f"dq{n}_hat")), color="tab:orange", lw=0.8, ls="--",
                label=f"q'{n} estimate")
        ax.set_ylabel(f"joint {n} velocity [rad/s]")

    def tracking(j: int, ax) -> None:  # noqa: ANN001
        n = str(j + 1)
        t = primary.column("t")
        ax.plot(*envelope(t, primary.column("qd" + n)), color="k", ls="--", lw=1.0, label=f"q*{n}")
        for law, r in results.items():
            ax.plot(*envelope(r.column("t"), r.column("q" + n)), label=law.upper(), **LAW_STYLE[law])
        ax.set_ylabel(f"q{n} [rad]")

    def sliding(j: int, ax) -> None:  # noqa: ANN001
        n = str(j + 1)
        for law, r in results.items():
            ax.plot(*envelope(r.column("t"), r.column("s" + n)), label=f"{law.upper()} s{n}", **LAW_STYLE[law])
        _bounds(ax, primary.column("t"), ks[j], f"±Ks = {ks[j]:g}")
        ax.set_ylabel(f"s{n}")

    def delta1(j: int, ax) -> None:  # noqa: ANN001
        n = str(j + 1)
        for law, r in results.items():
            ax.plot(*envelope(r.column("t"), r.column("q" + n) - r.column("qd" + n)), label=law.upper(),
                    **LAW_STYLE[law])
        _bounds(ax, primary.column("t"), c.kb1[j], f"±Kb1 = {c.kb1[j]:g}")
        ax.set_ylabel(f"Δ1,{n} [rad]")

    def delta2(j: int, ax) -> None:  # noqa: ANN001
        n = str(j + 1)
        for law, r in results.items():
            d2 = r.column(f"dq{n}_hat") - vref[law][:, j]
            ax.plot(*envelope(r.column("t"), d2), label=f"{law.upper()} (estimate)", **LAW_STYLE[law])
        _bounds(ax, primary.column("t"), c.kb2[j], f"±Kb2 = {c.kb2[j]:g}")
        ax.set_ylabel(f"Δ2,{n} [rad/s]")

    name = primary.scenario.name
    fig(FIGURES[0], f"{name}: velocity estimate vs truth ({c.law.upper()})", velocity)
    fig(FIGURES[1], f"{name}: tracking", tracking)
    fig(FIGURES[2], f"{name}: sliding variable s (controller's) with ±Ks", sliding)
    fig(FIGURES[3], f"{name}: position error Δ1 with ±Kb1", delta1)
    fig(FIGURES[4], f"{name}: velocity error Δ2 (q̂' − q*') with ±Kb2", delta2)
    return files
