"""An N-joint arm recorded over drive nodes, one per joint (ODrive CAN Simple, CiA 402): its frames per control tick.

Why apart from tools/analysis/arm.py: that module reports what a bus shows per tick and per joint, whatever the
profile (tools.analysis.arm.BusTicks); this one turns a drive bus' frames into those ticks, node by node, with the
units of the recording's "arm" record (node per joint, gear, sense, the CiA 402 increments and rated torque:
tools/recording/arm_decoder.py). The per-node stream timing and states are the two-link analyzers' own sections
(tools.analysis.odrive_bus, .cia402_bus, which take any number of nodes), included as they are.

- ODrive: no counter on this bus. Sample k is the k-th Get_Encoder_Estimates of every axis (the emulator sends each
  axis' estimate once per sample, only once every axis is armed; the controller's row k is that sample: firmware_py.
  arm_drive_node), q = pos x 2 pi x sense / gear and the drive's velocity estimate likewise, so D2 and s are read
  too. The answer of axis j to sample k is its first Set_Input_Torque after that estimate and before its next
  (tools.analysis.odrive_bus.response_pairs' rule), joint torque = motor torque x gear x sense.
- CiA 402: the master's SYNC is the cycle. Sample 0 is the first SYNC that every node answers (TPDO1 within the
  cycle) with the statusword OPERATION ENABLED, as both nodes count it; sample k is the k-th SYNC after it. q =
  position actual x 2 pi x sense / (gear x increments); the answer is each node's first RPDO1 in the cycle, joint
  torque = per mille x rated torque / 1000 x gear x sense. TPDO1 carries no velocity: D2 and s are not read.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from can_dbc import cia402 as co
from tools.analysis.arm import BusTicks
from tools.analysis.load import Frames, RunData
from tools.recording.arm_decoder import ArmInfo
from tools.recording.arm_drive_decoder import CIA402, ODRIVE, drive_joints


def drive_ticks(rd: RunData, info: ArmInfo) -> BusTicks:
    if info.profile == ODRIVE:
        return _odrive(rd, info)
    if info.profile == CIA402:
        return _cia402(rd, info)
    raise ValueError(f"metadata arm: bus_profile {info.profile}: no decoder for an arm over it (odrive-cansimple, "
                     "cia402, bsm-hil)")


def _data(fr: Frames) -> Frames:
    d = fr.select(~fr.is_rtr & ~fr.is_error & ~fr.is_extended)
    return d.select(np.argsort(d.t_ns, kind="stable"))


def _stream(d: Frames, fid: int, length: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(receive times [ns], payload rows, frames of a wrong length) of one id."""
    mine = d.id == fid
    ok = mine & (d.length == length)
    return d.t_ns[ok], d.data[ok, :length], int((mine & ~ok).sum())


def _first_in(t_ref: np.ndarray, t_next: np.ndarray, t_x: np.ndarray) -> np.ndarray:
    """Per reference instant, the index of the first t_x in [t_ref, t_next) (-1: none)."""
    i = np.searchsorted(t_x, t_ref, side="left")
    ok = i < len(t_x)
    ok[ok] &= t_x[i[ok]] < t_next[ok]
    return np.where(ok, i, -1)


def _assemble(n: int, parts_t: list[np.ndarray], parts_v: list[np.ndarray], k_of: list[np.ndarray],
              width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(k, first part's time, last part's time, values (k x n x width)) of every tick all n nodes gave."""
    if not parts_t or any(len(k) == 0 for k in k_of):
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, np.zeros((0, n, width))
    ks = k_of[0]
    for k in k_of[1:]:
        ks = np.intersect1d(ks, k)
    t = np.empty((len(ks), n), dtype=np.int64)
    v = np.empty((len(ks), n, width))
    for j in range(n):
        pos = np.searchsorted(k_of[j], ks)
        t[:, j] = parts_t[j][pos]
        v[:, j, :] = parts_v[j][pos]
    return ks, t.min(axis=1), t.max(axis=1), v


def _odrive(rd: RunData, info: ArmInfo) -> BusTicks:
    d, b, n = _data(rd.frames), info.bus, info.n
    end = np.array([np.iinfo(np.int64).max])
    est_t, est_v, est_k, tau_t, tau_v, tau_k = [], [], [], [], [], []
    per_id: dict[int, dict[str, Any]] = {}
    enc_ids, tq_ids = [], []
    for dj in drive_joints(info):
        name, node, e_id, t_id = dj.name, dj.node, dj.pos_id, dj.tau_id
        te, pe, bad_e = _stream(d, e_id, 8)
        tt, pt, bad_t = _stream(d, t_id, 8)
        est = pe.copy().view("<f4").astype(float).reshape(-1, 2) * dj.rad  # q [rad], the drive's dq [rad/s]
        tau = pt.copy().view("<f4").astype(float).reshape(-1, 2)[:, :1] * dj.nm
        ans = _first_in(te, np.concatenate((te[1:], end)), tt)
        est_t.append(te)
        est_v.append(est)
        est_k.append(np.arange(len(te)))
        tau_t.append(tt[ans[ans >= 0]])
        tau_v.append(tau[ans[ans >= 0]])
        tau_k.append(np.flatnonzero(ans >= 0))
        enc_ids.append(e_id)
        tq_ids.append(t_id)
        per_id[e_id] = {"name": f"Get_Encoder_Estimates node {node}", "direction": "drive -> controller",
                        "joints": [name], "crc_or_length_fail": bad_e}
        per_id[t_id] = {"name": f"Set_Input_Torque node {node}", "direction": "controller -> drive",
                        "joints": [name], "crc_or_length_fail": bad_t,
                        "estimates_unanswered": int((ans < 0).sum())}
        per_id[dj.status_id] = {"name": f"Heartbeat node {node}", "joints": [name]}
    ke, e_first, e_last, ev = _assemble(n, est_t, est_v, est_k, 2)
    kt, _, t_last, tv = _assemble(n, tau_t, tau_v, tau_k, 1)
    counts = [len(t) for t in est_t]
    misses = {"samples_incomplete": int(max(counts) - len(ke)) if counts else 0,
              "sample_index": "the k-th Get_Encoder_Estimates of every axis is sample k (no counter on this bus)"}
    from tools.analysis.odrive_bus import odrive_section

    sec = odrive_section(rd)
    return BusTicks(ke, e_first, e_last, ev[:, :, 0], kt, t_last, tv[:, :, 0], enc_ids, tq_ids, per_id,
                    dq=ev[:, :, 1], source="the bus: each axis' Get_Encoder_Estimates (position and the drive's "
                    "velocity) x 2 pi x sense / gear against q*(k T), q*'(k T)", misses=misses,
                    sections={"odrive": sec} if sec is not None else {},
                    layout=f"ODrive CAN Simple, nodes {', '.join(str(x) for x in b['node_ids'])}", parts=n)


def _enabled(sw: np.ndarray) -> np.ndarray:
    """Statuswords showing OPERATION ENABLED (can_dbc.cia402.state_of's masks)."""
    return np.array([co.state_of(int(x)) == co.OPERATION_ENABLED for x in sw.tolist()], dtype=bool)


def _cia402(rd: RunData, info: ArmInfo) -> BusTicks:
    d, b, n = _data(rd.frames), info.bus, info.n
    sync = d.t_ns[d.id == co.SYNC_ID]
    nxt = np.concatenate((sync[1:], [np.iinfo(np.int64).max]))
    rows_t, rows_v, ok_en, rp_t, rp_v, rp_ok = [], [], [], [], [], []
    per_id: dict[int, dict[str, Any]] = {co.SYNC_ID: {"name": "SYNC", "direction": "master -> nodes"}}
    enc_ids, tq_ids = [], []
    for dj in drive_joints(info):
        name, node, rad, nm, tp_id, rp_id = dj.name, dj.node, dj.rad, dj.nm, dj.pos_id, dj.tau_id
        tt, pt, bad_t = _stream(d, tp_id, 6)
        rt, pr, bad_r = _stream(d, rp_id, 4)
        tp = pt.copy().view(np.dtype([("sw", "<u2"), ("pos", "<i4")])).reshape(-1)
        rp = pr.copy().view(np.dtype([("cw", "<u2"), ("tq", "<i2")])).reshape(-1)
        it, ir = _first_in(sync, nxt, tt), _first_in(sync, nxt, rt)
        rows_t.append(np.where(it >= 0, tt[np.maximum(it, 0)] if len(tt) else 0, -1))
        rows_v.append(np.where(it >= 0, tp["pos"][np.maximum(it, 0)] * rad if len(tt) else 0.0, np.nan))
        ok_en.append((it >= 0) & (_enabled(tp["sw"][np.maximum(it, 0)]) if len(tt) else False))
        rp_t.append(np.where(ir >= 0, rt[np.maximum(ir, 0)] if len(rt) else 0, -1))
        rp_v.append(np.where(ir >= 0, rp["tq"][np.maximum(ir, 0)] * nm if len(rt) else 0.0, np.nan))
        rp_ok.append(ir >= 0)
        enc_ids.append(tp_id)
        tq_ids.append(rp_id)
        per_id[tp_id] = {"name": f"TPDO1 node {node}", "direction": "node -> master", "joints": [name],
                         "crc_or_length_fail": bad_t, "syncs_unanswered": int((it < 0).sum())}
        per_id[rp_id] = {"name": f"RPDO1 node {node}", "direction": "master -> node", "joints": [name],
                         "crc_or_length_fail": bad_r}
    all_en = np.logical_and.reduce(ok_en) if ok_en else np.zeros(0, dtype=bool)
    first = np.flatnonzero(all_en)
    z = np.zeros(0, dtype=np.int64)
    if not len(first):
        ke = kt = e_first = e_last = t_last = z
        q = tau = np.zeros((0, n))
    else:
        i0 = int(first[0])
        t_e, t_r = np.array(rows_t).T[i0:], np.array(rp_t).T[i0:]
        have_e = np.logical_and.reduce([r[i0:] >= 0 for r in rows_t])
        have_r = np.logical_and.reduce([r[i0:] for r in rp_ok]) & have_e
        k = np.arange(len(have_e))
        ke, kt = k[have_e], k[have_r]
        e_first, e_last, t_last = t_e[have_e].min(axis=1), t_e[have_e].max(axis=1), t_r[have_r].max(axis=1)
        q, tau = np.array(rows_v).T[i0:][have_e], np.array(rp_v).T[i0:][have_r]
    misses = {"samples_incomplete": int(len(all_en) - (int(first[0]) if len(first) else len(all_en)) - len(ke)),
              "sample_index": "SYNC k after the first SYNC every node answered OPERATION ENABLED is sample k"}
    from tools.analysis.cia402_bus import cia402_section

    sec = cia402_section(rd, float(b.get("bitrate_bps") or 1e6))
    return BusTicks(ke, e_first, e_last, q.reshape(-1, n), kt, t_last, tau.reshape(-1, n), enc_ids, tq_ids, per_id,
                    source="the bus: each node's TPDO1 position actual x 2 pi x sense / (gear x increments) against "
                    "q*(k T)", misses=misses, sections={"cia402": sec} if sec is not None else {},
                    layout=f"CiA 402, nodes {', '.join(str(x) for x in b['node_ids'])}", parts=n)
