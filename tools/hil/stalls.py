"""Host stalls in a realtime run: found in the logs and reported, never silently blamed on the law.

A stall is any of: a tick that woke more than `late_frac` of a period late, skipped deadlines
(overruns: consecutive logged deadlines more than 1.5 periods apart), a tick without a fresh sample
(miss), or samples the emulator skipped (or, sampling at SYNC, sent late) because it was itself
stalled. The report says where they happened in the run's time and whether a controller fault
followed one closely, so a constraint verdict or a fault can be read against the host's behaviour.
"""

from __future__ import annotations

import bisect
from typing import Any

import numpy as np

from firmware_py.runtime import TICK_COLUMNS

_C = {n: i for i, n in enumerate(TICK_COLUMNS)}


def find_stalls(ticks: np.ndarray, period_s: float, emulator_counters: dict[str, int] | None = None,
                final_state: str = "", late_frac: float = 0.5, world: bool = False) -> dict[str, Any]:
    """Summarise host stalls from the controller's per-tick log (rows of TICK_COLUMNS). On the world clock
    (`world`) ticks follow the samples: a gap between them is a world pause (reported from the emulator's clock,
    tools.hil.stalls.who_stalled), not a skipped deadline, and only the misses counted from the counters flag."""
    period_ns = period_s * 1e9
    if len(ticks) == 0:
        return {"detected": False, "stalled_ticks": 0, "episodes": []}
    late = ticks[:, _C["lateness_ns"]]
    deadline = ticks[:, _C["deadline_ns"]]
    miss = ticks[:, _C["sample_index"]] < 0
    gaps = np.diff(deadline) > 1.5 * period_ns
    if world:
        gaps[:] = False
        late = np.zeros_like(late)
    flagged = (late > late_frac * period_ns) | miss
    flagged[1:] |= gaps
    idx = np.flatnonzero(flagged)
    episodes = []
    for i in idx:
        t = float(ticks[i, _C["t"]])
        if episodes and t - episodes[-1]["t_end_s"] <= 5 * period_s:
            episodes[-1]["t_end_s"] = t
            episodes[-1]["ticks"] += 1
            episodes[-1]["worst_lateness_us"] = max(episodes[-1]["worst_lateness_us"], float(late[i]) / 1e3)
            continue
        episodes.append({"t_start_s": t, "t_end_s": t, "ticks": 1, "worst_lateness_us": float(late[i]) / 1e3})
    skipped = int(gaps.sum())
    emu_skipped = int((emulator_counters or {}).get("samples_skipped", 0))
    emu_late = int((emulator_counters or {}).get("samples_late", 0))
    # the controller's last logged tick is the one before it faulted: a stall just before it is the cause
    t_last = float(ticks[-1, _C["t"]])
    fault_after_stall = bool(final_state == "FAULT" and episodes
                             and t_last - episodes[-1]["t_end_s"] <= 10 * period_s)
    out = {
        "detected": bool(len(idx) or emu_skipped or emu_late),
        "stalled_ticks": int(len(idx)),
        "late_ticks": int((late > late_frac * period_ns).sum()),
        "missed_samples": int(miss.sum()),
        "skipped_deadlines": skipped,
        "emulator_samples_skipped": emu_skipped,
        "emulator_samples_late": emu_late,
        "worst_lateness_us": float(late.max()) / 1e3,
        "episodes": episodes[:20],
        "episodes_total": len(episodes),
        "fault_followed_a_stall": fault_after_stall,
    }
    return out


def stall_line(s: dict[str, Any]) -> str:
    if not s.get("detected"):
        return "host stalls: none detected"
    where = ", ".join(f"t={e['t_start_s']:.3f}s ({e['ticks']} ticks, {e['worst_lateness_us']:.0f} us late)"
                      for e in s["episodes"][:3])
    more = f" and {s['episodes_total'] - 3} more" if s["episodes_total"] > 3 else ""
    tail = ("; the controller FAULT followed a stall: read the verdict as the host's, not the law's"
            if s["fault_followed_a_stall"] else "")
    return (f"HOST STALL detected: {s['stalled_ticks']} ticks (late {s['late_ticks']}, missed samples "
            f"{s['missed_samples']}, skipped deadlines {s['skipped_deadlines']}, emulator skipped "
            f"{s['emulator_samples_skipped']} samples" + (f", sent {s['emulator_samples_late']} late"
                                                          if s.get("emulator_samples_late") else "")
            + f") at {where}{more}{tail}")


def who_stalled(emulator_pauses: list, controller_stalls: list, slack_s: float = 1e-3) -> dict[str, Any]:
    """Which process stalled: each emulator world pause and each controller stall (epoch start, seconds) is the
    emulator's alone, the controller's alone, or both at once (a host stall): "both" when at least half of it
    overlaps a stall of the other (within `slack_s`: the two notice a common stall at slightly different times)."""
    emu = sorted((float(t), float(d)) for t, d in emulator_pauses)
    ctl = sorted((float(t), float(d)) for t, d in controller_stalls)
    starts = {id(emu): [b[0] for b in emu], id(ctl): [b[0] for b in ctl]}
    longest = {id(emu): max((b[1] for b in emu), default=0.0), id(ctl): max((b[1] for b in ctl), default=0.0)}

    def shared(a: tuple[float, float], others: list[tuple[float, float]]) -> bool:
        # only the others that can overlap [lo, hi] (a start within the longest other's duration before lo, up
        # to hi; a microsecond wider against rounding), in their sorted order: the others add 0.0 each, so the
        # sum is the one over all of them, bit for bit, without a run of 4000 pauses costing 4000 x 4000 terms
        lo, hi = a[0] - slack_s, a[0] + a[1] + slack_s
        st = starts[id(others)]
        first = bisect.bisect_left(st, lo - longest[id(others)] - 1e-6)
        last = bisect.bisect_right(st, hi + 1e-6)
        cover = sum(max(0.0, min(hi, b[0] + b[1]) - max(lo, b[0])) for b in others[first:last])
        return cover >= 0.5 * a[1]

    both = [e for e in emu if shared(e, ctl)]
    emu_only = [e for e in emu if not shared(e, ctl)]
    ctl_only = [c for c in ctl if not shared(c, emu)]

    def summary(x: list[tuple[float, float]]) -> dict[str, Any]:
        d = [v for _, v in x]
        return {"n": len(d), "total_ms": round(1e3 * sum(d), 3), "longest_ms": round(1e3 * max(d), 3) if d else 0.0}

    return {"emulator_alone": summary(emu_only), "controller_alone": summary(ctl_only), "both": summary(both)}


def world_line(w: dict[str, Any]) -> str:
    """One line: real-time factor, world pauses and who stalled."""
    s = w.get("stalled", {})
    rtf = w.get("real_time_factor")
    return (f"world clock: real-time factor {rtf:.4f}, {w['pauses']} world pauses ({1e3 * w['paused_s']:.1f} ms, "
            f"longest {1e3 * w['longest_pause_s']:.2f} ms); stalled: emulator alone {s['emulator_alone']['n']} "
            f"({s['emulator_alone']['total_ms']:.1f} ms), controller alone {s['controller_alone']['n']} "
            f"({s['controller_alone']['total_ms']:.1f} ms), both {s['both']['n']} ({s['both']['total_ms']:.1f} ms)"
            + (f"; {w['sync_pauses']} of the pauses waited for a late SYNC ({1e3 * w['sync_paused_s']:.1f} ms)"
               if w.get("sync_pauses") else "")
            if rtf is not None else "world clock: no time elapsed")
