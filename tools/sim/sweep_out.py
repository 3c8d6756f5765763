"""A sweep's outputs: the row stream (rows.jsonl) and what is derived from it (sweep.csv, sweep.json, margins.png).

Why a stream: a sweep of thousands of runs must not hold them in the parent. Each finished run's row is one
JSON line, appended and flushed as it arrives (in completion order, with its run index), so a Ctrl-C, a
killed parent or a lost cluster leaves every row done so far on disk. The tables are then derived from the
file in run order (config, then seed, as the sweep was planned) without loading it whole: one pass indexes
the lines' offsets, a second seeks them in order and writes the CSV and the JSON row by row; only the six
margins per run that margins.png plots (as doubles) and one float per run for the median are kept: about
200 bytes per run in the parent (with the line index), against 2.1 MB for one 20 s run's timeseries at
1 kHz (13 columns).
"""

from __future__ import annotations

import csv
import json
from array import array
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TextIO

from tools.optional import plotting_missing

MARGINS = tuple(f"j{j}_margin_{q}" for j in (1, 2) for q in ("delta1", "delta2", "s"))


class RowLog:
    """rows.jsonl, opened afresh for one sweep; `append` writes one row as one line and flushes it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f: TextIO | None = None

    def __enter__(self) -> RowLog:
        self.f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - closed in __exit__
        return self

    def append(self, run: int, row: dict[str, Any]) -> None:
        assert self.f is not None
        self.f.write(json.dumps({"run": run, **row}) + "\n")  # NaN as NaN, as sweep.json always had it
        self.f.flush()

    def __exit__(self, *exc: object) -> None:
        if self.f is not None:
            self.f.close()


def rows_in_order(path: Path) -> tuple[list[str], Iterator[dict[str, Any]]]:
    """The fields (in the order the planned runs first show them) and the rows sorted by run index, read back
    one at a time. A last line cut short (the parent killed mid-write) is skipped."""
    index: list[tuple[int, int]] = []
    first_keys: dict[str, tuple[int, list[str]]] = {}  # per config: the keys of its first planned run
    with open(path, "rb") as f:
        offset = 0
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                break
            index.append((r["run"], offset))
            offset += len(line)
            if r["config"] not in first_keys or r["run"] < first_keys[r["config"]][0]:
                first_keys[r["config"]] = (r["run"], [k for k in r if k != "run"])
    index.sort()
    keys = list(dict.fromkeys(k for _, ks in sorted(first_keys.values()) for k in ks))

    def rows() -> Iterator[dict[str, Any]]:
        with open(path, "rb") as f:
            for _, off in index:
                f.seek(off)
                r = json.loads(f.readline())
                r.pop("run")
                yield r

    return keys, rows()


def finalise(out: Path, meta: dict[str, Any], res: Any, summary: Callable[[Any], str],
             draw: Callable[..., Any] | None = None) -> tuple[str, bool]:
    """Write sweep.csv, sweep.json and margins.png from out/rows.jsonl; return the summary text and whether
    every run of the first config held. `res` (tools.sim.sweep.Sweep) gives the counts sweep.json records;
    `draw(plot, path, margins, names)` draws the figure elsewhere (a prewarmed process, tools.sim.forked)."""
    keys, rows = rows_in_order(out / "rows.jsonl")
    plotted: dict[str, dict[str, array]] = {}  # config -> margin field -> one double per run (8 bytes, not a dict)
    names: list[str] = []
    first_held = True
    head = {**meta, "runs_planned": res.planned, "runs_done": res.done, "runs_retried": res.retried,
            "runs_lost": res.lost, "interrupted": res.interrupted}

    def tee() -> Iterator[dict[str, Any]]:
        nonlocal first_held
        for r in rows:
            if not names or r["config"] not in names:
                names.append(r["config"])
            if r["config"] == names[0]:
                first_held = first_held and bool(r["all_constraints_held"])
            per = plotted.setdefault(r["config"], {k: array("d") for k in MARGINS})
            for k in MARGINS:
                per[k].append(r[k])
            yield r

    with open(out / "sweep.csv", "w", newline="", encoding="utf-8") as fc, \
            open(out / "sweep.json", "w", encoding="utf-8") as fj:
        w = csv.DictWriter(fc, fieldnames=keys)
        if keys:
            w.writeheader()
        fj.write(json.dumps(head, indent=1)[:-2] + ',\n "rows": [')
        sep = "\n  "

        def written() -> Iterator[dict[str, Any]]:
            nonlocal sep
            for r in tee():
                w.writerow(r)
                fj.write(sep + json.dumps(r))
                sep = ",\n  "
                yield r

        text = summary(written())
        fj.write("\n ]\n}\n")
    if plotted and draw is not None:
        draw(plot, out / "margins.png", plotted, names)
    elif plotted and not plotting_missing():
        plot(out / "margins.png", plotted, names)
    return text, first_held


def plot(path: Path, margins: dict[str, dict[str, array]], names: list[str]) -> None:
    """margins.png: per joint, every run's max |x| / bound of each quantity, one column group per config."""
    import numpy as np
    from matplotlib.figure import Figure  # Agg, without pyplot's figure manager

    fig = Figure(figsize=(11, 4.5))
    axes = fig.subplots(1, 2, sharey=True)
    for j, ax in enumerate(axes, start=1):
        for ci, name in enumerate(names):
            for qi, (q, marker) in enumerate((("delta1", "o"), ("delta2", "s"), ("s", "^"))):
                ys = np.frombuffer(margins[name][f"j{j}_margin_{q}"], dtype=float)
                xs = ci * 4 + qi + (np.arange(len(ys)) / max(1, len(ys)) - 0.5) * 0.6
                ax.plot(xs, ys, ls="none", marker=marker, ms=3, label=f"{name} {q}" if j == 1 else None)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_title(f"joint {j}: max |x| / bound per run (< 1 holds)")
        ax.set_xticks([ci * 4 + 1 for ci in range(len(names))], names)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    # laid out by hand: tight_layout measured every tick label once more, about half of the figure's 0.4-0.6 s
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.93, wspace=0.04)
    fig.savefig(path, dpi=110)
