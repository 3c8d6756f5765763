"""CANopen CiA 402 cycle timing and load from the bus alone: the report's "cia402" section.

Why per SYNC cycle: on a CiA 402 bus the master's SYNC is the cycle, so the load that matters is the bits one
cycle puts on the wire (SYNC, each drive's TPDO, the master's RPDOs, and whatever else falls in it), not a
mean over the run that its start-up and shut-down dilute. A cycle is [SYNC k, SYNC k+1); only cycles within
0.5..1.5 x the median SYNC period count (start-up, shut-down and stalls apart, reported as gaps). Bits are the
worst-case stuffed frame lengths of docs/bus.md (tools.analysis.bus.worst_case_bits) and, for comparison, the
unstuffed 47 + 8 x DLC. Per node: TPDO1 (0x180 + id) after its SYNC and the RPDO1 (0x200 + id) after that.
Works on any recording the analysis loads.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from can_dbc import cia402 as co
from tools.analysis.bus import worst_case_bits
from tools.analysis.load import RunData
from tools.analysis.odrive_bus import response_latency, stream_timing
from tools.analysis.stats import stats


def cia402_section(rd: RunData, bitrate: float) -> dict[str, Any] | None:
    """None unless the bus carries SYNC and TPDO1s (a CiA 402 cycle)."""
    fr = rd.frames.select(~rd.frames.is_rtr & ~rd.frames.is_error & ~rd.frames.is_extended)
    sync = np.sort(fr.t_ns[fr.id == co.SYNC_ID])
    tpdo = (fr.id > co.TPDO1_BASE) & (fr.id < co.TPDO1_BASE + 0x80)
    if len(sync) < 10 or not tpdo.any():
        return None
    order = np.argsort(fr.t_ns, kind="stable")
    t = fr.t_ns[order]
    worst = worst_case_bits(fr.select(order))
    plain = 47 + 8 * fr.length[order].astype(np.int64)
    period = np.diff(sync)
    med = float(np.median(period))
    steady = (period > 0.5 * med) & (period < 1.5 * med)
    if not steady.any():
        return {"sync": stream_timing(sync), "cycles": 0, "gaps": int(len(period))}
    k = np.searchsorted(sync, t, side="right") - 1          # the cycle each frame falls in (-1: before the first)
    inside = (k >= 0) & (k < len(period))
    w_cycle = np.bincount(k[inside], weights=worst[inside], minlength=len(period))[steady]
    p_cycle = np.bincount(k[inside], weights=plain[inside], minlength=len(period))[steady]
    nominal_s = float(period[steady].mean()) * 1e-9
    out: dict[str, Any] = {
        "sync": stream_timing(sync), "cycles": int(steady.sum()), "gaps": int((~steady).sum()),
        "bitrate": bitrate, "bits_per_cycle_worst": stats(w_cycle), "bits_per_cycle_unstuffed": stats(p_cycle),
        "load_worst_p50": round(float(np.median(w_cycle)) / nominal_s / bitrate, 5),
        "load_worst_max": round(float(w_cycle.max()) / nominal_s / bitrate, 5),
        "load_unstuffed_p50": round(float(np.median(p_cycle)) / nominal_s / bitrate, 5),
    }
    nodes = sorted(int(i) - co.TPDO1_BASE for i in np.unique(fr.id[tpdo]))
    out["nodes"] = {}
    for n in nodes:
        tp = np.sort(fr.t_ns[fr.id == co.TPDO1_BASE + n])
        rp = np.sort(fr.t_ns[fr.id == co.RPDO1_BASE + n])
        lat_t, unanswered = response_latency(sync, tp)
        lat_r, _ = response_latency(tp, rp)
        out["nodes"][str(n)] = {"tpdo1_after_sync_us": stats(lat_t), "syncs_unanswered": unanswered,
                                "rpdo1_after_tpdo1_us": stats(lat_r)}
    return out


def cia402_brief(cia: dict[str, Any]) -> str:
    """The section in a few words for a summary line (a section with steady cycles)."""
    b = cia["bits_per_cycle_worst"]
    return (f"CiA 402: {cia['cycles']} SYNC cycles, p50 {b['p50']:.0f} max {b['max']:.0f} bits each worst case, "
            f"{100 * cia['load_worst_p50']:.1f} % per cycle")
