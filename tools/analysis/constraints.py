"""The control sections: constraint verdicts and margins against Kb1, Kb2, Ks, the torque's total
variation, peak and RMS, and the telemetry side channel's lost datagrams."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from can_dbc import codec
from tools import recording as ml
from tools.analysis.bus import crc_ok
from tools.analysis.load import RunData, _state_rows
from tools.analysis.stats import distinct

ENABLED = codec.STATE_ENABLED


def _json_list(meta: dict[str, str], key: str) -> list[float] | None:
    v = meta.get(key)
    try:
        return [float(x) for x in json.loads(v)] if v else None
    except (ValueError, TypeError):
        return None



def bounds(rd: RunData, config: str | None) -> dict[str, list[float]] | None:
    run = dict(rd.run)
    if config:
        from hil_contracts.scenario import load_scenario

        c = load_scenario(config).controller
        run.update({"kb1": json.dumps(list(c.kb1)), "kb2": json.dumps(list(c.kb2)), "ks": json.dumps(list(c.ks)),
                    "rho": json.dumps(list(c.rho))})
    b = {k: _json_list(run, k) for k in ("kb1", "kb2", "ks", "rho")}
    return b if all(v is not None for v in b.values()) else None


def constraints_section(rd: RunData, config: str | None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    st = _state_rows(rd)
    if st is None or "qd1" not in st:
        return {"available": False}, {}
    law = (st["sample_index"] >= 0) & (st["state"] == ENABLED)
    si = st["sample_index"][law].astype(np.int64)
    t = st["t"][law]
    b = bounds(rd, config)
    truth_idx = None
    if rd.truth is not None and len(rd.truth):
        ti, tidx = np.unique(rd.truth["index"].astype(np.int64), return_index=True)
        pos = np.searchsorted(ti, si)
        pos_c = np.minimum(pos, len(ti) - 1)
        has = (pos < len(ti)) & (ti[pos_c] == si)
        truth_idx = np.where(has, tidx[pos_c], -1)
    out: dict[str, Any] = {"available": True, "ticks": int(law.sum()), "bounds": b,
                           "bounds_source": "--config" if config else "metadata"}
    series: dict[str, np.ndarray] = {"t": t}
    joints = []
    held = held_true = True
    for j in (1, 2):
        qd, dqd = st[f"qd{j}"][law], st[f"dqd{j}"][law]
        q_meas, dq_hat, s = st[f"q{j}"][law], st[f"dq{j}_hat"][law], st[f"s{j}"][law]
        if truth_idx is not None:
            ok = truth_idx >= 0
            q_true = np.where(ok, rd.truth[f"q{j}"][np.maximum(truth_idx, 0)], np.nan)
            dq_true = np.where(ok, rd.truth[f"dq{j}"][np.maximum(truth_idx, 0)], np.nan)
            q_src = np.where(ok, q_true, q_meas)
        else:
            dq_true, q_src = None, q_meas
        d1, d2 = q_src - qd, dq_hat - dqd
        m: dict[str, Any] = {"max_abs_delta1": _mx(d1), "max_abs_delta2": _mx(d2), "max_abs_s": _mx(s),
                             "delta1_from": "truth" if truth_idx is not None else "measured q"}
        series[f"d1_{j}"], series[f"d2_{j}"], series[f"s_{j}"] = d1, d2, s
        if dq_true is not None:
            d2t = dq_true - dqd
            m["max_abs_delta2_true"] = _mx(d2t)
            if b:
                m["max_abs_s_true"] = _mx(b["rho"][j - 1] * d1 + d2t)
        if b:
            kb1, kb2, ks = b["kb1"][j - 1], b["kb2"][j - 1], b["ks"][j - 1]
            m.update({"kb1": kb1, "kb2": kb2, "ks": ks, "margin_delta1": _r(m["max_abs_delta1"] / kb1),
                      "margin_delta2": _r(m["max_abs_delta2"] / kb2), "margin_s": _r(m["max_abs_s"] / ks)})
            finite = bool(np.all(np.isfinite(d1)) and np.all(np.isfinite(d2)) and np.all(np.isfinite(s)))
            m["holds"] = {"delta1": finite and m["margin_delta1"] <= 1, "delta2": finite and m["margin_delta2"] <= 1,
                          "s": finite and m["margin_s"] <= 1}
            held = held and all(m["holds"].values())
            if "max_abs_delta2_true" in m:
                m["margin_delta2_true"] = _r(m["max_abs_delta2_true"] / kb2)
                m["margin_s_true"] = _r(m["max_abs_s_true"] / ks)
                m["holds_true"] = {"delta1": m["holds"]["delta1"], "delta2": m["margin_delta2_true"] <= 1,
                                   "s": m["margin_s_true"] <= 1}
                held_true = held_true and all(m["holds_true"].values())
        joints.append(m)
    out["joints"] = joints
    if b:
        out["all_constraints_held"] = held
        out["all_true_constraints_held"] = held_true if truth_idx is not None else None
    return out, series


def _mx(x: np.ndarray) -> float:
    return _r(float(np.nanmax(np.abs(x)))) if len(x) and np.any(np.isfinite(x)) else float("nan")


def _r(x: float) -> float:
    return float(f"{x:.9g}") if math.isfinite(x) else x


def torque_section(rd: RunData) -> dict[str, Any]:
    out: dict[str, Any] = {}
    st = _state_rows(rd)
    if st is not None and "tau1" in st:
        law = (st["sample_index"] >= 0) & (st["state"] == ENABLED)
        if rd.truth is not None and len(rd.truth):  # the tick grid of timeseries.csv (docs/metrics.md)
            law &= np.isin(st["sample_index"], rd.truth["index"])
        out["ctrl"] = {f"joint{j}": _torque_stats(st[f"tau{j}"][law]) for j in (1, 2)}
    fr = rd.frames
    tq = fr.select((fr.id == codec.TORQUE_ID) & ~fr.is_extended)
    if len(tq):
        tq = tq.select(crc_ok(tq, codec.TORQUE_ID) & ((tq.data[:, 6] & codec.FLAG_ENABLED) > 0))
        tq = tq.select(np.argsort(tq.t_ns, kind="stable"))
        out["bus"] = {}
        for j, (lo, hi) in ((1, (0, 1)), (2, (2, 3))):
            raw = tq.data[:, lo].astype(np.int16) | (tq.data[:, hi].astype(np.int16) << 8)
            out["bus"][f"joint{j}"] = _torque_stats(raw * codec.TORQUE_LSB)
    return out


def _torque_stats(tau: np.ndarray) -> dict[str, float]:
    tau = tau[np.isfinite(tau)]
    if len(tau) == 0:
        return {"n": 0}
    return {"n": int(len(tau)), "total_variation": _r(float(np.abs(np.diff(tau)).sum())),
            "peak": _r(float(np.abs(tau).max())), "rms": _r(float(np.sqrt(np.mean(tau * tau))))}


def telemetry_section(rd: RunData) -> dict[str, Any]:
    """Side-channel datagrams lost, from each sender's sequence numbers (ctrl + controller events share one
    counter, truth + emulator events another)."""
    out: dict[str, Any] = {"counts": {k: v for k, v in rd.counts.items() if not k.startswith(ml.DECODED_PREFIX)}}
    ev_seq = {"controller": [], "emulator": []}
    for e in rd.events:
        if e.get("source") in ev_seq:
            ev_seq[e["source"]].append(int(e["seq"]))
    for name, table, src in (("controller", rd.state, "controller"), ("emulator", rd.truth, "emulator")):
        if table is None or len(table) == 0 or "seq" not in table:
            continue
        seq = distinct(np.concatenate([table["seq"].astype(np.int64), np.array(ev_seq[src], dtype=np.int64)]))
        expected = int(seq.max() - seq.min() + 1)
        out[name] = {"received": int(len(seq)), "first_seq": int(seq.min()), "last_seq": int(seq.max()),
                     "lost_in_sequence": expected - len(seq)}
    stats_meta = rd.metadata.get("recorder_stats")
    if stats_meta:
        out["recorder"] = {k: json.loads(v) for k, v in stats_meta.items()}
    return out
