"""The analysis' figures, its self-contained report.html and the one-line summary per run."""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from tools.analysis.bus import worst_case_bits
from tools.analysis.cia402_bus import cia402_brief
from tools.analysis.latency import STAGES
from tools.analysis.load import Analysis, _state_rows
from tools.analysis.odrive_bus import ODRIVE_HEAD, odrive_plots, odrive_rows, odrive_summary


def _label(a: Analysis, i: int) -> str:
    return f"{chr(65 + i) if i < 26 else i}: {Path(a.rd.path).name}"


FIGURES = ("lateness_hist.png", "work_hist.png", "loop_timeline.png", "latency_chain.png", "bus_load.png",
           "constraint_margins.png", "odrive")  # write_plots' figures in their order ("odrive": that bus' own)


def write_plots(out: Path, runs: list[Analysis], figures: Collection[str] = FIGURES) -> list[Path]:
    """The figures named in `figures` (all by default; tools.analysis.split draws them in two processes), in
    FIGURES' order; the paths of those drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tools.sim.plots import envelope

    files: list[Path] = []

    def save(f: Any, name: str) -> None:
        f.tight_layout()
        p = out / name
        f.savefig(p, dpi=100)
        plt.close(f)
        files.append(p)

    # wake-up lateness and work time histograms (log x), all runs overlaid
    for key, title, name in (("lateness_hist", "wake-up lateness", "lateness_hist.png"),
                             ("work_hist", "per-tick work time", "work_hist.png")):
        if name not in figures:
            continue
        hists = [(a, a.report["loop"].get(key)) for a in runs]
        if not any(h and sum(h["counts"][1:]) for _, h in hists):  # nothing above 0.1 us (lockstep)
            continue
        f, ax = plt.subplots(figsize=(8, 4))
        for i, (a, h) in enumerate(hists):
            if h and h["counts"]:
                e = np.array(h["edges_us"])
                ax.stairs(np.array(h["counts"]), np.maximum(e, e[1] / 2), label=_label(a, i))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("us")
        ax.set_ylabel("ticks")
        ax.set_title(title)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(f, name)
    # lateness and work over time (primary run)
    a0 = runs[0]
    st = _state_rows(a0.rd)
    if "loop_timeline.png" in figures and st is not None and len(st) > 1:
        t = (st["mono_ns"] - st["mono_ns"][0]) / 1e9
        f, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        rx, start = a0.chain.get("ctrl_rx"), a0.chain.get("law_start")
        if world_clock(a0.report) and rx is not None and start is not None and np.isfinite(start).any():
            ok = np.isfinite(start) & np.isfinite(rx)  # lateness is 0 by construction: what measures it there
            axes[0].plot(*envelope((start[ok] - st["mono_ns"][0]) / 1e9, (start[ok] - rx[ok]) / 1e3), lw=0.7)
            axes[0].set_ylabel("sample arrival ->\nlaw start [us]")
            axes[0].set_title("world clock: the tick follows the sample (wake-up lateness is 0 by construction)",
                              fontsize=9)
        else:
            axes[0].plot(*envelope(t, st["lateness_ns"] / 1e3), lw=0.7)
            axes[0].set_ylabel("lateness [us]")
        axes[1].plot(*envelope(t, st["work_ns"] / 1e3), lw=0.7, color="tab:orange")
        axes[1].set_ylabel("work [us]")
        axes[1].set_xlabel("t [s]")
        for ax in axes:
            ax.grid(alpha=0.3)
        save(f, "loop_timeline.png")
    # latency chain: one box per stage, runs side by side
    data, labels, colors = [], [], []
    for name, (x, y) in STAGES.items() if "latency_chain.png" in figures else ():
        for i, a in enumerate(runs):
            if x in a.chain and y in a.chain:
                d = (a.chain[y] - a.chain[x]) / 1e3
                d = d[np.isfinite(d)]
                if len(d):
                    data.append(d if len(d) < 200_000 else np.random.default_rng(0).choice(d, 200_000))
                    labels.append(name.replace("_", " ") + (f" [{chr(65 + i)}]" if len(runs) > 1 else ""))
                    colors.append(f"C{i}")
    if data:
        f, ax = plt.subplots(figsize=(9, 0.45 * len(data) + 1.5))
        bp = ax.boxplot(data, orientation="horizontal", whis=(1, 99), showfliers=False, patch_artist=True)
        for patch, c in zip(bp["boxes"], colors, strict=True):
            patch.set_facecolor(c)
            patch.set_alpha(0.4)
        ax.set_yticks(range(1, len(labels) + 1), labels, fontsize=8)
        ax.invert_yaxis()  # chain order from the top
        ax.set_xlabel("us (box: p25-p75, whiskers p1-p99)")
        ax.set_title("sensor -> actuator latency chain")
        ax.grid(alpha=0.3)
        save(f, "latency_chain.png")
    # bus load over 100 ms windows
    f, ax = plt.subplots(figsize=(9, 3.5)) if "bus_load.png" in figures else (None, None)
    drew = False
    for i, a in enumerate(runs if f is not None else ()):
        fr = a.rd.frames
        if len(fr) > 1:
            t = (fr.t_ns - fr.t_ns.min()) / 1e9
            w = 0.1
            edges = np.arange(0.0, t.max() + w, w)
            if len(edges) > 1:
                per, _ = np.histogram(t, bins=edges, weights=worst_case_bits(fr))
                ax.step(edges[:-1], 100 * per / w / a.report["bus_load"]["bitrate"], where="post", label=_label(a, i))
                drew = True
    if drew:
        ax.set_xlabel("t [s]")
        ax.set_ylabel("bus load [%] (100 ms, worst case)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save(f, "bus_load.png")
    elif f is not None:
        plt.close(f)
    # constraint margins over time (primary run)
    c, cons = a0.cons, a0.report.get("constraints", {})
    b = cons.get("bounds") if cons.get("available") else None
    if "constraint_margins.png" in figures and c and b and len(c.get("t", [])):
        f, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        for j, ax in enumerate(axes, start=1):
            t = c["t"]
            ax.plot(*envelope(t, np.abs(c[f"d1_{j}"]) / b["kb1"][j - 1]), lw=0.7, label="|D1|/Kb1")
            ax.plot(*envelope(t, np.abs(c[f"d2_{j}"]) / b["kb2"][j - 1]), lw=0.7, label="|D2|/Kb2")
            ax.plot(*envelope(t, np.abs(c[f"s_{j}"]) / b["ks"][j - 1]), lw=0.7, label="|s|/Ks")
            ax.axhline(1.0, color="k", ls="--", lw=0.8)
            ax.set_ylabel(f"joint {j} margin")
            ax.legend(fontsize=8, loc="upper right")
            ax.grid(alpha=0.3)
        axes[-1].set_xlabel("t [s] (controller time)")
        save(f, "constraint_margins.png")
    if "odrive" in figures and "odrive" in a0.report:  # an ODrive bus: per-axis latency and state from the frames
        odrive_plots(a0.rd, a0.report["odrive"], plt, save)
    return files


def _table(rows: list[list[Any]], head: list[str]) -> str:
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(x))}</td>" for x in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}" if math.isfinite(x) else str(x)
    if x is None:
        return "-"
    return str(x)


def _stats_rows(runs: list[Analysis], getter: Any, keys: tuple[str, ...]) -> list[list[Any]]:
    rows = []
    for k in keys:
        rows.append([k, *[(getter(a) or {}).get(k) for a in runs]])
    return rows


WORLD_CLOCK_NOTE = ("On the world clock the emulator is the clock: the controller's tick starts when a sample "
                    "arrives, so it has no wall-clock deadline to wake late from, and its wake-up lateness is 0 by "
                    "construction. What measures the loop's promptness there is the time from the sample's arrival "
                    "at the controller to the start of the control law (sample arrival -> law start), shown instead.")


def world_clock(report: dict[str, Any]) -> bool:
    """A realtime run on the world clock: said by the recording (run.clock, from `bsm-hil run`), else seen in it:
    every tick's lateness is exactly 0, which only a tick triggered by its sample has (a timer-woken tick is
    always late by some ns)."""
    clock = report["run"].get("clock")
    if clock:
        return clock == "world"
    lat = report["loop"].get("lateness_us", {})
    return report["loop"].get("timing") == "realtime" and lat.get("n", 0) > 0 and lat.get("max") == 0.0


def _verdict(a: Analysis) -> tuple[str, str]:
    """(word, sentence) of a run's verdict, for the top of the report: a verdict covers only what was observed."""
    c = a.report["constraints"]
    held = c.get("all_constraints_held")
    ticks = a.report["loop"].get("ticks", 0)
    if not c.get("available") or held is None:
        return "NOT JUDGED", "no constraint bounds or controller telemetry in this file: nothing to judge"
    if not ticks:
        return "NOT JUDGED", "no controller tick was recorded"
    true = c.get("all_true_constraints_held")
    word = "HELD" if held else "VIOLATED"
    text = f"constraints {word} over {ticks} recorded ticks"
    if true is not None:
        text += f" (on the true velocity: {'held' if true else 'violated'})"
    if a.report.get("truncated"):
        text += "; the file is truncated: the verdict covers the part read"
    return word, text


def _event_rows(a: Analysis) -> tuple[list[list[Any]], str]:
    """The first run's events with times in seconds since the recording began (its first frame or event), not
    epoch seconds (1.798e+09 in every row)."""
    ev = a.report["events"]
    starts = [t for t in (e.get("t") for e in ev) if isinstance(t, (int, float))]
    if len(a.rd.frames):
        starts.append(float(a.rd.frames.t_ns.min()) / 1e9)
    t0 = min(starts) if starts else 0.0
    rows = [[round(e["t"] - t0, 6) if isinstance(e.get("t"), (int, float)) else None, e.get("source"), e.get("kind"),
             e.get("text")] for e in ev[:100]]
    return rows, "t [s since the recording began]"


def write_html(out: Path, runs: list[Analysis], images: list[Path]) -> Path:
    """One self-contained HTML file: the verdict first, then tables of the key figures, every plot inlined as
    base64 PNG."""
    names = [_label(a, i) for i, a in enumerate(runs)]
    keys = ("n", "mean", "p50", "p90", "p99", "p99.9", "max")
    parts = [f"<h1>bsm-hil run report</h1><p>{html.escape(', '.join(names))}</p>"]
    verdicts = []
    for i, a in enumerate(runs):
        word, text = _verdict(a)
        colour = {"HELD": "#176b2c", "VIOLATED": "#a11"}.get(word, "#555")
        verdicts.append(f"<p class='verdict' id='verdict-{i}'><b style='color:{colour}'>{html.escape(word)}</b> "
                        f"{html.escape(names[i])}: {html.escape(text)}</p>")
    parts.append("<h2>Verdict</h2>" + "".join(verdicts))
    info = [[k, *[a.report["run"].get(k) for a in runs]] for k in
            ("scenario", "law", "rate_hz", "timing", "bus", "duration_s", "seed", "started_utc")]
    info.append(["file truncated", *[a.report["truncated"] for a in runs]])
    parts.append("<h2>Run</h2>" + _table(info, ["", *names]))
    parts.append("<h2>Control loop</h2>")
    world = [world_clock(a.report) for a in runs]
    if any(world):
        parts.append(f"<p class='clock-note'>{html.escape(WORLD_CLOCK_NOTE)} (world clock: "
                     f"{html.escape(', '.join(n for n, w in zip(names, world, strict=True) if w))})</p>")
        parts.append("<h3>sample arrival -&gt; law start [us] (world clock)</h3>" + _table(_stats_rows(
            runs, lambda a: a.report["latency_chain"].get("stages_us", {}).get("ctrl_rx_to_law_start"), keys),
            ["", *names]))
    if not all(world):
        parts.append("<h3>wake-up lateness [us]</h3>" + _table(_stats_rows(
            runs, lambda a: None if world_clock(a.report) else a.report["loop"].get("lateness_us"), keys),
            ["", *names]))
    parts.append("<h3>tick work [us]</h3>" + _table(_stats_rows(runs, lambda a: a.report["loop"].get("work_us"),
                                                                keys), ["", *names]))
    parts.append(_table([["ticks", *[a.report["loop"].get("ticks") for a in runs]],
                         ["overruns", *[a.report["loop"].get("overruns") for a in runs]],
                         ["ticks without a sample", *[a.report["loop"].get("ticks_without_sample") for a in runs]]],
                        ["", *names]))
    parts.append("<h2>Latency chain [us] (p50 / p99 / max)</h2>")
    stage_keys = [k for k in STAGES if any(k in a.report["latency_chain"].get("stages_us", {}) for a in runs)]
    rows = []
    for k in stage_keys:
        row = [k]
        for a in runs:
            s = a.report["latency_chain"].get("stages_us", {}).get(k)
            row.append(f"{s['p50']:.1f} / {s['p99']:.1f} / {s['max']:.1f}" if s and s.get("n") else "-")
        rows.append(row)
    parts.append(_table(rows, ["stage", *names]))
    for a in runs:
        note = a.report["latency_chain"].get("note")
        if note:
            parts.append(f"<p><i>{html.escape(note)}</i></p>")
    parts.append("<h2>Frames</h2>")
    ids = sorted({k for a in runs for k in a.report["frames"]["per_id"]})
    rows = []
    for k in ids:
        for i, a in enumerate(runs):
            d = a.report["frames"]["per_id"].get(k)
            if d:
                rows.append([f"{k} {d['name']}", names[i], d["count"], d.get("rate_hz"), d.get("crc_fail"),
                             d.get("lost"), d.get("duplicate"), d.get("out_of_window")])
    parts.append(_table(rows, ["id", "run", "frames", "rate [Hz]", "CRC fail", "lost", "duplicate", "out of window"]))
    for i, a in enumerate(runs):
        if "odrive" in a.report:
            parts.append(f"<h2>ODrive axes, from the bus alone ({html.escape(names[i])})</h2>"
                         + _table(odrive_rows(a.report["odrive"]), ODRIVE_HEAD))
    parts.append("<h2>Bus load (worst-case frame length)</h2>" + _table(
        [[k, *[a.report["bus_load"].get(k) for a in runs]] for k in
         ("bitrate", "bits_per_s", "load_mean", "load_peak_10ms", "load_peak_100ms")], ["", *names]))
    parts.append("<h2>Constraints</h2>")
    rows = []
    for i, a in enumerate(runs):
        c = a.report["constraints"]
        for j, m in enumerate(c.get("joints", []), start=1):
            rows.append([names[i], j, m.get("margin_delta1"), m.get("margin_delta2"), m.get("margin_s"),
                         m.get("margin_delta2_true"), m.get("margin_s_true"),
                         all(m["holds"].values()) if "holds" in m else None])
    parts.append(_table(rows, ["run", "joint", "|D1|/Kb1", "|D2|/Kb2", "|s|/Ks", "true |D2|/Kb2", "true |s|/Ks",
                               "held"]))
    rows = []
    for i, a in enumerate(runs):
        for src, d in a.report["torque"].items():
            for jn, s in d.items():
                rows.append([names[i], src, jn, s.get("total_variation"), s.get("peak"), s.get("rms")])
    parts.append("<h2>Torque</h2>" + _table(rows, ["run", "source", "joint", "total variation [N.m]", "peak",
                                                   "rms"]))
    tel_rows = []
    for i, a in enumerate(runs):
        t = a.report["telemetry"]
        for s in ("controller", "emulator"):
            if s in t:
                tel_rows.append([names[i], s, t[s]["received"], t[s]["lost_in_sequence"]])
    if tel_rows:
        parts.append("<h2>Telemetry side channel</h2>" + _table(tel_rows, ["run", "sender", "received", "lost"]))
    for p in images:
        b64 = base64.b64encode(p.read_bytes()).decode()
        parts.append(f"<h3>{html.escape(p.stem.replace('_', ' '))}</h3><img alt='{html.escape(p.stem)}' "
                     f"src='data:image/png;base64,{b64}'>")
    if runs[0].report["events"]:
        rows, head = _event_rows(runs[0])
        parts.append("<h2>Events (first run)</h2>" + _table(rows, [head, "source", "kind", "text"]))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse;"
             "margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;font-size:13px;text-align:right}"
             "th{background:#eee}img{max-width:100%}")
    doc = f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>bsm-hil report</title><style>{style}</style>" \
          f"</head><body>{''.join(parts)}</body></html>"
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path



def summary_text(doc: dict[str, Any]) -> str:
    reps = doc.get("runs", [doc])
    lines = []
    for r in reps:
        if "arm" in r:  # an N-joint arm recording (tools/analysis/arm.py)
            from tools.analysis.arm import arm_summary

            lines += arm_summary(r)
            continue
        lp, ch = r["loop"], r["latency_chain"]
        lat = lp.get("lateness_us", {})
        enc2tq = ch.get("stages_us", {}).get("encoder_bus_to_torque_bus", {})
        frames = r["frames"]
        lost = sum((d.get("lost") or 0) for d in frames["per_id"].values())
        dup = sum((d.get("duplicate") or 0) for d in frames["per_id"].values())
        crc = sum((d.get("crc_fail") or 0) for d in frames["per_id"].values())
        line = (f"{Path(r['file']).name}: {frames['total']} frames (lost {lost}, duplicated {dup}, CRC fail {crc}), "
                f"{lp.get('ticks', 0)} ticks")
        arrival = ch.get("stages_us", {}).get("ctrl_rx_to_law_start", {})
        if world_clock(r) and arrival.get("n"):  # lateness is 0 by construction there (WORLD_CLOCK_NOTE)
            line += f", sample arrival -> law start p99 {arrival['p99']:.1f} us max {arrival['max']:.1f} us"
        elif lat.get("n"):
            line += f", lateness p99 {lat['p99']:.1f} us max {lat['max']:.1f} us"
        if enc2tq.get("n"):
            line += f", encoder->torque on the bus p50 {enc2tq['p50']:.1f} p99 {enc2tq['p99']:.1f} us"
        bl = r["bus_load"].get("load_mean")
        if bl is not None:
            line += f", bus load {100 * bl:.1f} % @ {r['bus_load']['bitrate'] / 1e6:g} Mbit/s"
        elif r["bus_load"].get("load_at_control_rate") is not None:
            line += (f", bus load at the control rate {100 * r['bus_load']['load_at_control_rate']:.1f} % @ "
                     f"{r['bus_load']['bitrate'] / 1e6:g} Mbit/s (lockstep: bits per period)")
        if r.get("cia402", {}).get("cycles"):
            line += f" ({cia402_brief(r['cia402'])})"
        held = r["constraints"].get("all_constraints_held")
        if held is not None:
            line += f", constraints {'HELD' if held else 'VIOLATED'}"
        if r.get("truncated"):
            line += " [file truncated: run `bsm-hil recover`]"
        lines.append(line)
        if "odrive" in r:
            lines += odrive_summary(r["odrive"])
    return "\n".join(lines)
