"""The frame-level sections: per-ID counts, rates, CRC, rolling-counter loss and duplication, and bus load
with the worst-case frame length of docs/bus.md."""

from __future__ import annotations

from typing import Any

import numpy as np

from can_dbc import codec
from tools import recording as ml
from tools.analysis.load import Frames, RunData
from tools.analysis.stats import distinct, stats

# byte holding the rolling counter of each contract frame (docs/bus.md)
COUNTER_BYTE = {codec.ESTOP_ID: 6, codec.ENABLE_ID: 6, codec.ENCODER_ID: 6, codec.TORQUE_ID: 4,
                codec.CTRL_STATUS_ID: 6, codec.EMU_STATUS_ID: 6}
_CRC_TABLE = np.array(codec._CRC_TABLE, dtype=np.uint8)


def crc_ok(fr: Frames, fid: int) -> np.ndarray:
    """Vectorised contract CRC check (CRC-8/SAE-J1850 over the ID and bytes 0..6) for frames of one ID."""
    if len(fr) == 0:
        return np.zeros(0, dtype=bool)
    c = np.full(len(fr), codec._crc_seed(fid), dtype=np.uint8)
    for b in range(7):
        c = _CRC_TABLE[c ^ fr.data[:, b]]
    return ((c ^ 0xFF) == fr.data[:, 7]) & (fr.length == 8)


def worst_case_bits(fr: Frames) -> np.ndarray:
    """Worst-case bits on the wire per frame (docs/bus.md): classic 11-bit 47 + 8n + floor((34 + 8n - 1)/4),
    29-bit 67 + 8n + floor((54 + 8n - 1)/4), RTR without data bits; CAN FD approximated at the
    nominal rate (header + data + CRC 17/21 + fixed stuff bits + trailer). Error frames count 0."""
    n = np.where(fr.is_rtr, 0, fr.length).astype(np.int64)
    base = np.where(fr.is_extended, 67, 47)
    stuffed = np.where(fr.is_extended, 54, 34) + 8 * n
    bits = base + 8 * n + (stuffed - 1) // 4
    fd_head = np.where(fr.is_extended, 41, 22)  # SOF..DLC incl. EDL/BRS/ESI (and SRR/IDE/ID-B)
    crc = np.where(n <= 16, 17, 21)
    fd_bits = fd_head + 8 * n + (fd_head + 8 * n - 1) // 4 + 4 + crc + (crc + 4 + 3) // 4 + 1 + 2 + 7 + 3
    bits = np.where(fr.is_fd, fd_bits, bits)
    return np.where(fr.is_error, 0, bits)



def frames_section(rd: RunData) -> dict[str, Any]:
    fr = rd.frames
    if len(fr) == 0:
        return {"total": 0, "per_id": {}}
    dur = (fr.t_ns.max() - fr.t_ns.min()) / 1e9 if len(fr) > 1 else 0.0
    per_id: dict[str, Any] = {}
    keys = fr.id + np.where(fr.is_extended, 1 << 32, 0)
    for key in distinct(keys).tolist():
        sel = keys == key
        fid, ext = key & 0x1FFFFFFF, bool(key >> 32)
        sub = fr.select(sel)
        name = ml.CONTRACT_NAMES.get(fid, "") if not ext else ""
        d: dict[str, Any] = {"name": name, "count": int(sel.sum()),
                             "rate_hz": round(float(sel.sum()) / dur, 3) if dur > 0 else None,
                             "error_frames": int(sub.is_error.sum()), "rtr": int(sub.is_rtr.sum())}
        if len(sub) > 1:
            d["period_us"] = stats(np.diff(sub.t_ns), 1e-3)
        if name:
            ok = crc_ok(sub, fid) & ~sub.is_error & ~sub.is_rtr
            d["crc_fail"] = int(len(sub) - ok.sum())
            d.update(counter_check(sub.select(ok), fid))
        per_id[f"0x{fid:08X}x" if ext else f"0x{fid:03X}"] = d
    return {"total": int(len(fr)), "duration_s": round(float(dur), 6), "per_id": per_id}


def counter_check(fr: Frames, fid: int) -> dict[str, int]:
    """Loss, duplication and out-of-window jumps of one sender's rolling counter (EStop: per Source)."""
    pos = COUNTER_BYTE[fid]
    groups = [fr.data[:, 0]] if fid == codec.ESTOP_ID else [None]
    lost = dup = oow = 0
    for g in groups:
        sources = np.unique(g).tolist() if g is not None else [None]
        for s in sources:
            c = fr.data[:, pos] if s is None else fr.data[g == s, pos]
            gaps = np.diff(c.astype(np.int64)) & 0xFF
            dup += int((gaps == 0).sum())
            jump = (gaps > 1) & (gaps <= codec.MAX_COUNTER_GAP)
            lost += int((gaps[jump] - 1).sum())
            oow += int((gaps > codec.MAX_COUNTER_GAP).sum())
    return {"lost": lost, "duplicate": dup, "out_of_window": oow}


def bus_load_section(rd: RunData, bitrate: float) -> dict[str, Any]:
    fr = rd.frames
    if len(fr) < 2:
        return {"bitrate": bitrate, "frames": int(len(fr))}
    bits = worst_case_bits(fr)
    t = (fr.t_ns - fr.t_ns.min()) / 1e9
    dur = float(t.max())
    out: dict[str, Any] = {"bitrate": bitrate, "formula": "worst-case stuffing, docs/bus.md (135 bits for DLC 8)",
                           "bits_total": int(bits.sum()), "duration_s": round(dur, 6),
                           "bits_per_s": round(bits.sum() / dur, 1) if dur > 0 else None}
    if rd.run.get("timing") == "lockstep":
        # lockstep runs as fast as the processes allow, not in real time: bits per wall second say nothing about
        # the bus at the control rate; the bits per control period do
        out["lockstep"] = True
        out["note"] = "lockstep: not real time, so no load over wall time; see bits_per_period"
        period = 1.0 / float(rd.run["rate_hz"]) if rd.run.get("rate_hz") else None
        ticks = len(rd.state) if rd.state is not None else 0
        if period and ticks:
            out["bits_per_period"] = round(bits.sum() / ticks, 1)
            out["load_at_control_rate"] = round(bits.sum() / ticks / period / bitrate, 5)
        return out
    if dur > 0:
        out["load_mean"] = round(bits.sum() / dur / bitrate, 5)
        for w in (0.01, 0.1):
            if dur >= w:
                # the occupied windows only (bincount over their indices), never one bin per window of the
                # duration: a file with one absurd timestamp would ask for 10^11 bins (found by the fuzz)
                _, inv = np.unique(np.floor(t / w).astype(np.int64), return_inverse=True)
                per = np.bincount(inv.ravel(), weights=bits)
                out[f"load_peak_{int(w * 1000)}ms"] = round(float(per.max()) / w / bitrate, 5)
        ids = distinct(fr.id)
        out["bits_per_s_by_id"] = {f"0x{i:03X}": round(float(bits[fr.id == i].sum()) / dur, 1) for i in ids.tolist()}
    return out
