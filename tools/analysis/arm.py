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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from can_dbc.codec import MAX_COUNTER_GAP
from tools.analysis.bus import bus_load_section, frames_section, worst_case_bits
from tools.analysis.load import RunData
from tools.analysis.stats import stats
from tools.recording.arm_decoder import ARM_META, ArmInfo, message_names

NOT_ON_BUS = ("D2 = q' - q*' and s = rho D1 + D2 need the controller's velocity estimate q'-hat, which these "
              "frames do not carry (and the arm nodes send no telemetry): see the run's metrics.json")
NOT_ON_BUS_DRIVE = ("D2 and s here are from the drive's own velocity estimate (Get_Encoder_Estimates; the emulated "
                    "drive reports the true velocity at the sample), not the controller's observer q'-hat, which no "
                    "frame carries: the run's metrics.json has the controller's")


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


@dataclass
class BusTicks:
    """What the bus shows per control tick k, whatever the profile: the complete samples (k, their first and last
    part's receive time [ns], q per joint [rad], the drive's velocity estimate per joint [rad/s] when the profile
    carries one), the complete answers (k, their last part's time, tau per joint [N m]), the frame ids of each
    direction and the per-id annotations for the frames table."""

    ke: np.ndarray
    e_first: np.ndarray
    e_last: np.ndarray
    q: np.ndarray
    kt: np.ndarray
    t_last: np.ndarray
    tau: np.ndarray
    encoder_ids: list[int]
    torque_ids: list[int]
    per_id: dict[int, dict[str, Any]]
    dq: np.ndarray | None = None
    source: str = "the bus: encoder counts x 2 pi / CPR against q*(k T)"
    misses: dict[str, Any] = field(default_factory=dict)
    sections: dict[str, Any] = field(default_factory=dict)  # the profile's own sections (odrive, cia402)
    layout: str = ""
    parts: int = 0


def _group_ticks(rd: RunData, info: ArmInfo) -> BusTicks:
    """The bsm-hil arm profile: groups (or one CAN FD frame) each way, keyed by their sample counter / echo."""
    n, parts, kinds = info.n, info.layout.parts(), message_names(info)
    dec = _decode(rd, info)
    ke, e_first, e_last, counts = _by_tick(dec["encoder"], parts, n)
    kt, _, t_last, tau = _by_tick(dec["torque"], parts, n)
    per_id = {fid: {"name": name, "joints": info.part_joints(part), "crc_or_length_fail": dec["rejects"][fid],
                    "direction": "emulator -> controller" if kind == "encoder" else "controller -> emulator",
                    **_counter_gaps([r[2] for r in dec[kind] if r[1] == part])}
              for fid, (name, kind, part) in kinds.items()}
    return BusTicks(ke, e_first, e_last, counts * info.rad_per_count, kt, t_last, tau,
                    [f for f, (_, k, _) in kinds.items() if k == "encoder"],
                    [f for f, (_, k, _) in kinds.items() if k == "torque"], per_id,
                    layout="CAN FD" if info.fd else "frame groups", parts=parts)


def arm_report(rd: RunData, bitrate: float, series: dict[str, Any] | None = None) -> dict[str, Any]:
    """The report of one arm recording (report.json's keys; no two-link section); `series` (a dict) gets the
    per-tick arrays the figures draw (tools/analysis/arm_plots.py). The bsm-hil arm profile's groups, or one drive
    node per joint (tools/analysis/arm_drive.py: ODrive CAN Simple, CiA 402)."""
    info = ArmInfo(rd.metadata[ARM_META])
    if info.bus is None:
        b = _group_ticks(rd, info)
    else:
        from tools.analysis.arm_drive import drive_ticks

        b = drive_ticks(rd, info)
    n = info.n
    frames = frames_section(rd)
    for fid, ann in b.per_id.items():
        d = frames["per_id"].get(f"0x{fid:03X}")
        if d is not None:
            d.update(ann)
    # the chain: the complete sample k -> the complete answer echoing it
    ke, kt = b.ke, b.kt
    common, ie, it = np.intersect1d(ke, kt, return_indices=True)
    chain = {"ticks_sampled": int(len(ke)), "ticks_answered": int(len(common)),
             "samples_unanswered": int(len(ke) - len(common)),
             "stages_us": {"encoder_first_to_last_part": stats(b.e_last - b.e_first, 1e-3),
                           "encoder_bus_to_torque_bus": stats(b.t_last[it] - b.e_last[ie], 1e-3),
                           "encoder_first_part_to_torque_bus": stats(b.t_last[it] - b.e_first[ie], 1e-3)},
             "clock": "the recorder's kernel receive stamps of the frames (one host clock)", **b.misses}
    if rd.run.get("timing") == "lockstep":
        chain["note"] = "lockstep: the processes run as fast as they can; these times are the host's, not a deadline"
    load = _load(rd, info, b, max(len(ke), 1), bitrate)
    t_k = ke / info.rate_hz
    joints, held = [], True
    for j, name in enumerate(info.joints):
        a, w, ph, off = info.reference[j]
        q = b.q[:, j]
        d1 = q - (off + a * np.sin(w * t_k + ph))
        m1 = _peak(d1) / info.kb1[j] if len(d1) else None
        t = b.tau[:, j]
        peak = _peak(t) if len(t) else None
        row = {"name": name, "samples": int(len(q)), "answers": int(len(t)), "margin_delta1": m1, "kb1": info.kb1[j],
               "delta1_max_rad": _peak(d1) if len(d1) else None,
               "q_min_rad": float(q.min()) if len(q) else None, "q_max_rad": float(q.max()) if len(q) else None}
        margins = [m1]
        if b.dq is not None and len(d1):  # the drive's own velocity estimate: D2 and s as well
            d2 = b.dq[:, j] - a * w * np.cos(w * t_k + ph)
            row.update(margin_delta2=_peak(d2) / info.kb2[j], kb2=info.kb2[j],
                       margin_s=_peak(info.rho[j] * d1 + d2) / info.ks[j], ks=info.ks[j])
            margins += [row["margin_delta2"], row["margin_s"]]
        held = held and all(m is not None and m < 1.0 for m in margins)
        row.update(torque_peak=peak, torque_rms=float(np.sqrt(np.mean(t * t))) if len(t) else None,
                   torque_limit=info.torque_limit[j],
                   margin_torque=peak / info.torque_limit[j] if peak is not None else None,
                   at_torque_limit=int(np.sum(np.abs(t) >= info.torque_limit[j] - info.torque_lsb / 2)))
        joints.append(row)
    if series is not None:
        ref = np.array([[off + a * math.sin(w * k / info.rate_hz + ph) for a, w, ph, off in info.reference]
                        for k in ke.tolist()]).reshape(-1, n)
        series.update(t_s=t_k, t_tau_s=kt / info.rate_hz, d1_ratio=np.abs(b.q - ref) / np.array(info.kb1),
                      tau_ratio=np.abs(b.tau) / np.array(info.torque_limit),
                      chain_us=(b.t_last[it] - b.e_last[ie]) / 1e3)
        if b.dq is not None:
            dref = np.array([[a * w * math.cos(w * k / info.rate_hz + ph) for a, w, ph, _ in info.reference]
                             for k in ke.tolist()]).reshape(-1, n)
            series["d2_ratio"] = np.abs(b.dq - dref) / np.array(info.kb2)
    not_on_bus = NOT_ON_BUS if b.dq is None else NOT_ON_BUS_DRIVE
    cons = {"available": bool(len(ke)), "source": b.source,
            "all_delta1_held" if b.dq is None else "all_held": held if len(ke) else None,
            "joints": joints, "not_on_bus": not_on_bus}
    if (logs := _run_logs(rd.path, info.joints)) is not None:
        cons["from_run_logs"] = logs
    arm = {"joints": info.joints, "layout": b.layout, "parts_each_way": b.parts, "rate_hz": info.rate_hz,
           "torque_lsb": info.torque_lsb, "encoder_cpr": info.encoder_cpr, "bus_profile": info.profile,
           "telemetry": "none: the arm nodes have no side channel (their logs: controller.npy, emulator.npy)"}
    if info.bus is not None:
        arm["nodes"] = dict(zip(info.joints, info.bus["node_ids"], strict=True))
    return {"file": rd.path, "format": rd.kind, "library": rd.library, "truncated": rd.truncated,
            "run": dict(rd.run), "versions": rd.metadata.get("versions", {}), "arm": arm,
            "frames": frames, "bus_load": load, "latency_chain": chain, "constraints": cons, **b.sections,
            "events": rd.events[:200]}


_LOG_KEYS = ("margin_delta1", "margin_delta2", "margin_s", "margin_delta2_true", "margin_s_true")


def _run_logs(path: str, names: list[str]) -> dict[str, Any] | None:
    """The per-joint margins of the run that wrote this recording, when its metrics.json sits beside it (`bsm-hil
    run --out DIR` writes both): D2 and s from the controller's estimate q'-hat and from the truth, which no frame
    carries. None when absent, unreadable or of other joints (a file moved away from its run)."""
    import json
    from pathlib import Path

    p = Path(path).with_name("metrics.json")
    try:
        m = json.loads(p.read_text())
        js = m["joints"]  # in joint order (metrics.json names them by position)
        if len(js) != len(names) or any(j.get("name", n) != n for j, n in zip(js, names, strict=True)):
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    out = {"file": str(p), "all_constraints_held": m.get("all_constraints_held"),
           "all_true_constraints_held": m.get("all_true_constraints_held"),
           "controller_faults": m.get("controller_faults"),
           "joints": [{"name": n, **{k: j.get(k) for k in _LOG_KEYS}} for j, n in zip(js, names, strict=True)]}
    try:  # the misses as the controller counted them, the emulator's world pauses and watchdogs (hil.json)
        h = json.loads(p.with_name("hil.json").read_text())
        c, e = h.get("controller", {}), h.get("emulator", {})
        out["hil"] = {"verdict": h.get("verdict"), **{k: c.get(k) for k in ("misses", "lost", "stale", "fault")},
                      **{k: e.get(k) for k in ("world_pauses", "world_paused_s", "watchdog_trips")}}
    except (OSError, ValueError, AttributeError):
        pass
    return out


def _peak(x: np.ndarray) -> float:
    return float(np.max(np.abs(x)))


def _load(rd: RunData, info: ArmInfo, b: BusTicks, ticks: int, bitrate: float) -> dict[str, Any]:
    """Worst-case bits per control period of each direction's frames and of all frames, and over wall time when
    the run was realtime (bus.bus_load_section)."""
    fr = rd.frames
    bits = worst_case_bits(fr) if len(fr) else np.zeros(0, dtype=np.int64)
    out = {"bitrate": bitrate, "formula": "worst-case stuffing, docs/bus.md",
           "samples": ticks}
    for kind, ids in (("encoder", b.encoder_ids), ("torque", b.torque_ids)):
        out[f"{kind}_bits_per_period"] = round(float(bits[np.isin(fr.id, ids)].sum()) / ticks, 1)
    per = float(bits.sum()) / ticks
    out["bits_per_period"] = round(per, 1)
    out["load_at_control_rate"] = round(per * info.rate_hz / bitrate, 5)
    if info.fd and info.bus is None:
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
    if c.get("all_held") is not None:
        line += f", |D1| < Kb1, |D2| < Kb2, |s| < Ks on the bus: {'HELD' if c['all_held'] else 'VIOLATED'}"
    if r.get("truncated"):
        line += " [file truncated: run `bsm-hil recover`]"
    lines = [line]
    for j in c["joints"]:
        m1, mt = j["margin_delta1"], j["margin_torque"]
        node = f" (node {r['arm']['nodes'][j['name']]})" if "nodes" in r["arm"] else ""
        vel = "".join(f", {label} max {_num(j.get(key))}" for key, label in
                      (("margin_delta2", "|D2|/Kb2"), ("margin_s", "|s|/Ks")) if key in j)
        lines.append(f"  {j['name']}{node}: {j['samples']} samples, |D1|/Kb1 max {_num(m1)}{vel}"
                     f", |tau|/limit max {_num(mt)}, {j['at_torque_limit']} ticks at the limit")
    lines += _drive_lines(r)
    if (logs := c.get("from_run_logs")) is not None:
        worst = {j["name"]: max((v for k, v in j.items() if k != "name" and v is not None), default=None)
                 for j in logs["joints"]}
        lines.append(f"  the run's metrics.json beside it (truth and the controller's q'-hat): constraints "
                     f"{'HELD' if logs['all_constraints_held'] else 'VIOLATED'}, true "
                     f"{'HELD' if logs['all_true_constraints_held'] else 'VIOLATED'}; worst margin per joint "
                     + ", ".join(f"{n} {_num(v)}" for n, v in worst.items()))
        if (h := logs.get("hil")) is not None:
            lines.append(f"  the run's hil.json: {h['verdict']}, controller misses {h['misses']}, lost {h['lost']}, "
                         f"stale {h['stale']}, fault {h['fault']}; emulator "
                         + (f"{h['world_pauses']} world pauses, " if h["world_pauses"] is not None else "")
                         + f"{h['watchdog_trips']} watchdog trips")
    lines.append(f"  {'not from the bus' if 'nodes' not in r['arm'] else 'note'}: {c['not_on_bus']}")
    return lines


def _num(x: float | None) -> str:
    return f"{x:.3f}" if x is not None and math.isfinite(x) else "-"


def _drive_lines(r: dict[str, Any]) -> list[str]:
    """The drive sections' own lines (per node: streams, response latency, states; CiA 402: bits per cycle)."""
    out: list[str] = []
    if "odrive" in r:
        from tools.analysis.odrive_bus import odrive_summary

        out += odrive_summary(r["odrive"])
    if "cia402" in r and r["cia402"].get("cycles"):
        from tools.analysis.cia402_bus import cia402_brief

        out.append(f"  {cia402_brief(r['cia402'])}")
        for n, d in r["cia402"]["nodes"].items():
            t, rp = d["tpdo1_after_sync_us"], d["rpdo1_after_tpdo1_us"]
            out.append(f"  cia402 node {n}: SYNC->TPDO1 p50 {_num(t.get('p50'))} p99 {_num(t.get('p99'))} us, "
                       f"TPDO1->RPDO1 p50 {_num(rp.get('p50'))} p99 {_num(rp.get('p99'))} us, "
                       f"{d['syncs_unanswered']} SYNCs unanswered")
    return out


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
             "<h2>Joints</h2>" + _table([[j["name"], r["arm"].get("nodes", {}).get(j["name"]), j["samples"],
                                          j["margin_delta1"], j.get("margin_delta2"), j.get("margin_s"),
                                          j["margin_torque"], j["at_torque_limit"]]
                                         for j in r["constraints"]["joints"]],
                                        ["joint", "node", "samples", "|D1|/Kb1 max", "|D2|/Kb2 max", "|s|/Ks max",
                                         "|tau|/limit max", "at the limit"]),
             f"<p>{html.escape(r['constraints']['not_on_bus'])}</p>"]
    logs = r["constraints"].get("from_run_logs")
    if logs:
        parts.append("<h2>From the run's logs beside the file (metrics.json: the truth, the controller's estimates)"
                     "</h2>" + _table([[j["name"], *(j.get(k) for k in _LOG_KEYS)] for j in logs["joints"]],
                                      ["joint", *_LOG_KEYS]))
    parts += [f"<h3>{html.escape(p.stem)}</h3><img alt='{html.escape(p.stem)}' src='data:image/png;base64,"
              f"{base64.b64encode(p.read_bytes()).decode()}'>" for p in images]
    p = out / "report.html"
    p.write_text("<!doctype html><meta charset='utf-8'><title>bsm-hil arm report</title>" + "".join(parts) + "\n")
    return p
