"""`bsm-hil analyze` of an N-joint arm recording: what the bus shows per frame group and per joint.

Why apart from the two-link sections: those read the controller's telemetry (/ctrl/state) and the two-link
frames (0x100, 0x110); an arm run's recording holds the arm profile's frames only (its nodes have no telemetry
side channel), described by the file's "arm" metadata record (tools/recording/arm_decoder.py). Everything here
is read from the raw frames with can_dbc.arm_frames' own decoders:

- frames: count, rate, CRC/length rejects, lost and repeated counters per frame group, and how many samples and
  answers were complete;
- bus load: worst-case bits per control period (docs/bus.md's frame lengths), and over wall time in realtime;
- the latency chain per tick: a sample's first part on the bus -> its last part -> the last part of the torque
  answer that echoes it (the recorder's kernel receive stamps, one host clock);
- constraints per joint: D1 = q - q* from the encoder counts and the reference at t = k T (the controller's own
  tick time), |D1|/Kb1, and the torque against its limit. D2 = q' - q*' and s = rho D1 + D2 need the controller's
  velocity estimate, which no frame carries: they are not read from the bus (metrics.json of the run has them).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from can_dbc.codec import MAX_COUNTER_GAP
from tools.analysis.bus import bus_load_section, frames_section, worst_case_bits
from tools.analysis.load import RunData
from tools.analysis.stats import stats
from tools.recording.arm_decoder import ARM_META, ArmInfo, message_names

NOT_ON_BUS = ("D2 = q' - q*' and s = rho D1 + D2 need the controller's velocity estimate q'-hat, which the arm "
              "frames do not carry (and the arm nodes send no telemetry): see the run's metrics.json")


def is_arm(rd: RunData) -> bool:
    return ARM_META in rd.metadata


def _unwrap(c: np.ndarray) -> np.ndarray:
    """An 8-bit counter in arrival order as a tick index from its first value (a step back of < 128: a repeat)."""
    if len(c) == 0:
        return c.astype(np.int64)
    step = ((np.diff(c.astype(np.int64)) + 128) & 0xFF) - 128
    return int(c[0]) + np.concatenate(([0], np.cumsum(step)))


def _decode(rd: RunData, info: ArmInfo) -> dict[str, Any]:
    """Every arm frame decoded: per part counts, rejects; per sample k its parts' times and counts; per answer."""
    fr, lay, kinds = rd.frames, info.layout, message_names(info)
    rejects: dict[int, int] = {fid: 0 for fid in kinds}
    rows: dict[str, list] = {"encoder": [], "torque": []}  # (t_ns, part, counter, values) in arrival order
    for i in np.flatnonzero(np.isin(fr.id, list(kinds)) & ~fr.is_extended & ~fr.is_error).tolist():
        fid = int(fr.id[i])
        data = bytes(fr.data[i, : int(fr.length[i])])
        _, kind, _ = kinds[fid]
        d = lay.decode_sample(fid, data) if kind == "encoder" else lay.decode_torque(fid, data, info.torque_lsb)
        if d is None:
            rejects[fid] += 1
            continue
        counter = d[2] if kind == "encoder" else d[3]  # an answer is keyed by the sample it echoes
        rows[kind].append((int(fr.t_ns[i]), d[0], counter, d[1]))
    return {"rejects": rejects, **rows}


def _counter_gaps(counters: list[int]) -> dict[str, int]:
    """Lost, repeated and out-of-window steps of one part's sample counter (or echo) in arrival order, with the
    contract's window (can_dbc.codec.MAX_COUNTER_GAP), as the two-link frames' counter check."""
    gaps = np.diff(np.array(counters, dtype=np.int64)) & 0xFF
    jump = (gaps > 1) & (gaps <= MAX_COUNTER_GAP)
    return {"lost": int((gaps[jump] - 1).sum()), "duplicate": int((gaps == 0).sum()),
            "out_of_window": int((gaps > MAX_COUNTER_GAP).sum())}


def _by_tick(rows: list, parts: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(k, first part's t_ns, last part's t_ns, values N-wide) of every complete sample / answer."""
    if not rows:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, np.zeros((0, n))
    k = _unwrap(np.array([r[2] for r in rows]))
    got: dict[int, dict[int, tuple[int, list]]] = {}
    for (t, part, _, vals), kk in zip(rows, k.tolist(), strict=True):
        got.setdefault(kk, {}).setdefault(part, (t, vals))  # the first copy of a part counts (a repeat is stale)
    ks, first, last, vals = [], [], [], []
    for kk in sorted(got):
        g = got[kk]
        if len(g) < parts:
            continue
        ks.append(kk)
        ts = [g[p][0] for p in range(parts)]
        first.append(min(ts))
        last.append(max(ts))
        vals.append([x for p in range(parts) for x in g[p][1]][:n])
    return np.array(ks), np.array(first), np.array(last), np.array(vals, dtype=float).reshape(-1, n)


def arm_report(rd: RunData, bitrate: float, series: dict[str, Any] | None = None) -> dict[str, Any]:
    """The report of one arm recording (report.json's keys; no two-link section); `series` (a dict) gets the
    per-tick arrays the figures draw (tools/analysis/arm_plots.py)."""
    info = ArmInfo(rd.metadata[ARM_META])
    n, parts, kinds = info.n, info.layout.parts(), message_names(info)
    dec = _decode(rd, info)
    ke, e_first, e_last, counts = _by_tick(dec["encoder"], parts, n)
    kt, _, t_last, tau = _by_tick(dec["torque"], parts, n)
    frames = frames_section(rd)
    for fid, (name, kind, part) in kinds.items():
        d = frames["per_id"].get(f"0x{fid:03X}")
        if d is not None:
            d.update(name=name, direction="emulator -> controller" if kind == "encoder" else "controller -> emulator",
                     joints=info.part_joints(part), crc_or_length_fail=dec["rejects"][fid],
                     **_counter_gaps([r[2] for r in dec[kind] if r[1] == part]))
    # the chain: the complete sample k -> the complete answer echoing it
    common, ie, it = np.intersect1d(ke, kt, return_indices=True)
    chain = {"ticks_sampled": int(len(ke)), "ticks_answered": int(len(common)),
             "samples_unanswered": int(len(ke) - len(common)),
             "stages_us": {"encoder_first_to_last_part": stats(e_last - e_first, 1e-3),
                           "encoder_bus_to_torque_bus": stats(t_last[it] - e_last[ie], 1e-3),
                           "encoder_first_part_to_torque_bus": stats(t_last[it] - e_first[ie], 1e-3)},
             "clock": "the recorder's kernel receive stamps of the frames (one host clock)"}
    if rd.run.get("timing") == "lockstep":
        chain["note"] = "lockstep: the processes run as fast as they can; these times are the host's, not a deadline"
    load = _load(rd, info, kinds, max(len(ke), 1), bitrate)
    joints, held = [], True
    for j, name in enumerate(info.joints):
        a, w, ph, off = info.reference[j]
        q = counts[:, j] * info.rad_per_count
        d1 = q - (off + a * np.sin(w * (ke / info.rate_hz) + ph)) if len(ke) else np.zeros(0)
        m1 = float(np.max(np.abs(d1)) / info.kb1[j]) if len(d1) else None
        t = tau[:, j]
        peak = float(np.max(np.abs(t))) if len(t) else None
        held = held and m1 is not None and m1 < 1.0
        joints.append({"name": name, "samples": int(len(q)), "answers": int(len(t)),
                       "margin_delta1": m1, "kb1": info.kb1[j],
                       "delta1_max_rad": float(np.max(np.abs(d1))) if len(d1) else None,
                       "q_min_rad": float(q.min()) if len(q) else None, "q_max_rad": float(q.max()) if len(q) else None,
                       "torque_peak": peak, "torque_rms": float(np.sqrt(np.mean(t * t))) if len(t) else None,
                       "torque_limit": info.torque_limit[j],
                       "margin_torque": peak / info.torque_limit[j] if peak is not None else None,
                       "at_torque_limit": int(np.sum(np.abs(t) >= info.torque_limit[j] - info.torque_lsb / 2))})
    if series is not None:
        ref = np.array([[off + a * math.sin(w * k / info.rate_hz + ph) for a, w, ph, off in info.reference]
                        for k in ke.tolist()]).reshape(-1, n)
        series.update(t_s=ke / info.rate_hz, t_tau_s=kt / info.rate_hz,
                      d1_ratio=np.abs(counts * info.rad_per_count - ref) / np.array(info.kb1),
                      tau_ratio=np.abs(tau) / np.array(info.torque_limit), chain_us=(t_last[it] - e_last[ie]) / 1e3)
    cons = {"available": bool(len(ke)), "source": "the bus: encoder counts x 2 pi / CPR against q*(k T)",
            "all_delta1_held": held if len(ke) else None, "joints": joints, "not_on_bus": NOT_ON_BUS}
    return {"file": rd.path, "format": rd.kind, "library": rd.library, "truncated": rd.truncated,
            "run": dict(rd.run), "versions": rd.metadata.get("versions", {}),
            "arm": {"joints": info.joints, "layout": "CAN FD" if info.fd else "frame groups", "parts_each_way": parts,
                    "rate_hz": info.rate_hz, "torque_lsb": info.torque_lsb, "encoder_cpr": info.encoder_cpr,
                    "telemetry": "none: the arm nodes have no side channel (their logs: controller.npy, emulator.npy)"},
            "frames": frames, "bus_load": load, "latency_chain": chain, "constraints": cons,
            "events": rd.events[:200]}


def _load(rd: RunData, info: ArmInfo, kinds: dict, ticks: int, bitrate: float) -> dict[str, Any]:
    """Worst-case bits per control period of each direction's frames and of all frames, and over wall time when
    the run was realtime (bus.bus_load_section)."""
    fr = rd.frames
    bits = worst_case_bits(fr) if len(fr) else np.zeros(0, dtype=np.int64)
    out = {"bitrate": bitrate, "formula": "worst-case stuffing, docs/bus.md",
           "samples": ticks}
    for kind in ("encoder", "torque"):
        ids = [f for f, (_, k, _) in kinds.items() if k == kind]
        out[f"{kind}_bits_per_period"] = round(float(bits[np.isin(fr.id, ids)].sum()) / ticks, 1)
    per = float(bits.sum()) / ticks
    out["bits_per_period"] = round(per, 1)
    out["load_at_control_rate"] = round(per * info.rate_hz / bitrate, 5)
    if info.fd:
        out["note"] = "CAN FD frames counted at the nominal bitrate (a data phase at a higher rate takes less)"
    if rd.run.get("timing") != "lockstep":
        wall = bus_load_section(rd, bitrate)
        out.update({k: wall[k] for k in ("load_mean", "load_peak_10ms", "load_peak_100ms") if k in wall})
    return out


def arm_summary(r: dict[str, Any]) -> list[str]:
    """The summary lines of one arm report: the bus, the chain, one line per joint."""
    from pathlib import Path

    fr, ch, bl, c = r["frames"], r["latency_chain"], r["bus_load"], r["constraints"]
    groups = [d for d in fr["per_id"].values() if "direction" in d]  # the arm's frames (not Enable, E-stop)
    bad, lost, dup = (sum(d.get(k) or 0 for d in groups) for k in ("crc_or_length_fail", "lost", "duplicate"))
    e2t = ch["stages_us"]["encoder_bus_to_torque_bus"]
    line = (f"{Path(r['file']).name}: N-joint arm, {len(r['arm']['joints'])} joints, {r['arm']['layout']} "
            f"({r['arm']['parts_each_way']} each way), {fr['total']} frames (CRC/length rejected {bad}, counter steps "
            f"lost {lost}, repeated {dup}), "
            f"{ch['ticks_sampled']} samples, {ch['ticks_answered']} answered")
    if e2t.get("n"):
        line += f", encoder->torque on the bus p50 {e2t['p50']:.1f} p99 {e2t['p99']:.1f} us"
    line += f", {bl['bits_per_period']:.0f} bits per period ({100 * bl['load_at_control_rate']:.1f} % at the rate)"
    if bl.get("load_mean") is not None:
        line += f", bus load {100 * bl['load_mean']:.1f} % over wall time"
    held = c.get("all_delta1_held")
    if held is not None:
        line += f", |D1| < Kb1 on the bus: {'HELD' if held else 'VIOLATED'}"
    if r.get("truncated"):
        line += " [file truncated: run `bsm-hil recover`]"
    lines = [line]
    for j in c["joints"]:
        m1, mt = j["margin_delta1"], j["margin_torque"]
        lines.append(f"  {j['name']}: {j['samples']} samples, |D1|/Kb1 max "
                     + (f"{m1:.3f}" if m1 is not None and math.isfinite(m1) else "-")
                     + ", |tau|/limit max " + (f"{mt:.3f}" if mt is not None else "-")
                     + f", {j['at_torque_limit']} ticks at the limit")
    lines.append(f"  not from the bus: {NOT_ON_BUS}")
    return lines


def write_arm_html(out: Any, r: dict[str, Any], images: list[Any] = ()) -> Any:
    """report.html of an arm recording: the run, the frame groups, the chain, one row per joint and the figures
    (inlined)."""
    import base64
    import html

    from tools.analysis.report import _table

    per = r["frames"]["per_id"]
    parts = ["<h1>bsm-hil N-joint arm recording</h1>", "<pre>" + html.escape("\n".join(arm_summary(r))) + "</pre>",
             "<h2>Frames</h2>" + _table([[k, d.get("name"), d.get("direction"), ", ".join(d.get("joints", [])),
                                          d["count"], d.get("rate_hz"), d.get("crc_or_length_fail")]
                                         for k, d in sorted(per.items())],
                                        ["id", "name", "direction", "joints", "count", "rate [Hz]", "rejected"]),
             "<h2>Latency chain [us]</h2>" + _table([[k, s.get("n"), s.get("p50"), s.get("p99"), s.get("max")]
                                                    for k, s in r["latency_chain"]["stages_us"].items()],
                                                   ["stage", "n", "p50", "p99", "max"]),
             "<h2>Joints</h2>" + _table([[j["name"], j["samples"], j["margin_delta1"], j["margin_torque"],
                                          j["at_torque_limit"]] for j in r["constraints"]["joints"]],
                                        ["joint", "samples", "|D1|/Kb1 max", "|tau|/limit max", "at the limit"]),
             f"<p>{html.escape(NOT_ON_BUS)}</p>"]
    parts += [f"<h3>{html.escape(p.stem)}</h3><img alt='{html.escape(p.stem)}' src='data:image/png;base64,"
              f"{base64.b64encode(p.read_bytes()).decode()}'>" for p in images]
    p = out / "report.html"
    p.write_text("<!doctype html><meta charset='utf-8'><title>bsm-hil arm report</title>" + "".join(parts) + "\n")
    return p
