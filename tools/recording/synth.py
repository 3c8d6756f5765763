"""A synthetic recording with a known timeline, for the analysis tests and benchmarks/bench_analyze.py.

Every cycle m of a 1 kHz loop follows the same schedule (CLOCK_MONOTONIC ns from the sample):
sampled 0 -> Encoder frame on the bus +50 us -> controller receive +55 us -> wake-up at the
deadline +500 us plus the lateness -> law start +10 us -> law done +20 us -> Torque frame on the
bus +30 us -> applied at the next sample (the truth of sample m + 1 carries torque m). Loss,
duplicates, bad CRCs and late ticks are injected where asked, so a test can check that the
analysis finds exactly those.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import can

from can_dbc import codec
from hil_contracts.telemetry import CTRL_FIELDS
from tools import recording as ml

OFFSET_NS = 1_700_000_000_000_000_000 - 1_000_000_000_000  # CLOCK_REALTIME - CLOCK_MONOTONIC
BASE_MONO_NS = 1_000_000_000_000
ENC_BUS_NS, CTRL_RX_NS, DEADLINE_NS, START_NS, WORK_NS, TORQUE_BUS_NS = 50_000, 55_000, 500_000, 10_000, 20_000, 30_000
LATENESS_NS = 2_000
KB1, KB2, RHO = (0.25, 0.15), (0.5, 0.18), (1.5, 1.5)
TORQUE_LIMIT = 30.0


@dataclass
class Synthetic:
    """What was injected (the analysis must find exactly this)."""

    cycles: int
    rate_hz: float = 1000.0
    drop_encoder: set[int] = field(default_factory=set)     # samples whose Encoder frame never appears
    dup_torque: set[int] = field(default_factory=set)       # cycles whose Torque frame appears twice
    bad_crc_torque: set[int] = field(default_factory=set)   # cycles whose Torque frame has a corrupt CRC
    late: dict[int, int] = field(default_factory=dict)      # cycle -> wake-up lateness [ns]
    timing: str = "realtime"                                # the run metadata's timing (lockstep: bits per period)
    margins: bool = False  # also /ctrl/margins, as the recorder derives it (README command 1's topic mix: 8.4/cycle)
    applied_delay_ns: int | None = None  # the emulator logs each torque's effect this long after its frame
                                         # (truth applied_index / applied_ns); None: read from the torque columns
    messages: int = 0

    def lateness(self, m: int) -> int:
        return self.late.get(m, LATENESS_NS)


def _msg(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, check=False)


def _tau(t: float) -> tuple[float, float]:
    return codec.quantize_torque(2.0 * math.sin(7 * t)), codec.quantize_torque(-1.0 + 0.5 * math.cos(t))


def write_synthetic_run(path: str | Path, syn: Synthetic, chunk_size: int = ml.CHUNK_SIZE,
                        first: int = 0) -> Synthetic:
    """Write the synthetic run to `path` with the recorder's conventions; returns `syn` (messages set).
    `first`: start at that cycle, every counter and sequence as the whole run has it there, so that the data
    sections of segments written in parallel concatenate into the whole run (benchmarks/synth_hour.py)."""
    period = int(round(1e9 / syn.rate_hz))
    sink = ml.McapSink(path, library="bsm-hil synthetic run", chunk_size=chunk_size)
    dbc = codec.DBC_PATH.read_bytes()
    ks = [r * a + b for r, a, b in zip(RHO, KB1, KB2, strict=True)]
    sink.metadata("run", {"scenario": "synthetic", "timing": syn.timing, "rate_hz": repr(syn.rate_hz),
                          "kb1": json.dumps(KB1), "kb2": json.dumps(KB2), "ks": json.dumps(ks),
                          "rho": json.dumps(RHO), "bus": "synthetic", "encoder_cpr": "4194304"})
    sink.metadata("dbc", {"sha256": hashlib.sha256(dbc).hexdigest()})
    sink.metadata("clocks", {"realtime_minus_monotonic_ns_start": str(OFFSET_NS)})
    frames = ml.FrameTopics(sink, ml.FrameDecoder(None, 4194304), "synthetic")
    loop = sink.channel(ml.TOPIC_LOOP, ml.LOOP_SCHEMA)
    state = sink.channel(ml.TOPIC_STATE, ml.STATE_SCHEMA)
    truth = sink.channel(ml.TOPIC_TRUTH, ml.TRUTH_SCHEMA)
    f_loop, f_state, f_truth = (ml.NumericFormatter(ml.LOOP_FIELDS), ml.NumericFormatter(ml.STATE_FIELDS),
                                ml.NumericFormatter(ml.TRUTH_TOPIC_FIELDS))
    loop_idx = [CTRL_FIELDS.index(f) for f in ml.LOOP_FIELDS[1:]]
    margins = f_margins = bounds = None
    if syn.margins:
        from tools.recording.record_writer import margin_row

        margins = sink.channel(ml.TOPIC_MARGINS, ml.MARGIN_SCHEMA)
        f_margins = ml.NumericFormatter(ml.MARGIN_FIELDS)
        bounds = tuple((KB1[j], KB2[j], ks[j], TORQUE_LIMIT) for j in (0, 1))
    rad = 2 * math.pi / 4194304
    tq_counter, status_counter = first & 0xFF, (first // 10) & 0xFF
    ctrl_seq = emu_seq = first
    frames.seq = (2 * first + 2 * (first // 10) - sum(1 for d in syn.drop_encoder if d < first)
                  + sum(1 for d in syn.dup_torque if d < first))
    tau_prev = _tau((first - 1) / syn.rate_hz) if first else (0.0, 0.0)
    applied_prev = (-1, 0)
    if first and syn.applied_delay_ns is not None:
        applied_prev = (first - 1, BASE_MONO_NS + (first - 1) * period + DEADLINE_NS + syn.lateness(first - 1)
                        + START_NS + WORK_NS + TORQUE_BUS_NS + syn.applied_delay_ns)
    for m in range(first, syn.cycles):
        t = m / syn.rate_hz
        sampled = BASE_MONO_NS + m * period
        # truth of sample m (the torque it carries is the previous cycle's)
        q1, q2 = 0.01 * math.sin(5 * t), -0.01 * math.cos(3 * t)
        c1, c2 = round(q1 / rad), round(q2 / rad)
        emu_seq += 1
        tr = (m, t, q1, q2, 0.05 * math.cos(5 * t), 0.03 * math.sin(3 * t), tau_prev[0], tau_prev[1], 0.0, 0.0,
              c1, c2, sampled, *applied_prev)
        sink.write(truth, sampled + 1_000 + OFFSET_NS, f_truth((emu_seq, *tr)), None, emu_seq)
        if m not in syn.drop_encoder:
            t_ns = sampled + ENC_BUS_NS + OFFSET_NS
            frames.write(_msg(codec.ENCODER_ID, codec.encode_encoder(c1, c2, m & 0xFF)), t_ns, t_ns - OFFSET_NS)
        lat = syn.lateness(m)
        wake = sampled + DEADLINE_NS + lat
        start = wake + START_NS
        done = start + WORK_NS
        ctrl_rx = sampled + CTRL_RX_NS
        tau = _tau(t)
        qd1, qd2 = 0.01 * math.sin(5 * t) + 0.002, -0.01 * math.cos(3 * t) - 0.001
        dqd1, dqd2 = 0.05 * math.cos(5 * t), 0.03 * math.sin(3 * t)
        dq1_hat, dq2_hat = dqd1 + 0.02, dqd2 - 0.01
        s1 = RHO[0] * (q1 - qd1) + (dq1_hat - dqd1)
        s2 = RHO[1] * (q2 - qd2) + (dq2_hat - dqd2)
        vals = (m, t, sampled + DEADLINE_NS, lat, WORK_NS, 0, codec.STATE_ENABLED, m, c1 * rad, c2 * rad, q1, q2,
                dq1_hat, dq2_hat, qd1, qd2, dqd1, dqd2, s1, s2, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0, 400.0, 400.0,
                tau[0], tau[1], tau[0], tau[1], 0.1, -0.05, (start - ctrl_rx) / 1e9, done)
        ctrl_seq += 1
        t_ctrl = done + 2_000 + OFFSET_NS
        sink.write(loop, t_ctrl, f_loop((ctrl_seq, *[vals[i] for i in loop_idx])), None, ctrl_seq)
        sink.write(state, t_ctrl, f_state((ctrl_seq, *vals)), None, ctrl_seq)
        if margins is not None:
            sink.write(margins, t_ctrl, f_margins(margin_row(ctrl_seq, vals, bounds)), None, ctrl_seq)
        data = codec.encode_torque(tau[0], tau[1], tq_counter, m & 0xFF, codec.FLAG_ENABLED)
        tq_counter = (tq_counter + 1) & 0xFF
        if m in syn.bad_crc_torque:
            data = data[:7] + bytes(((data[7] + 1) & 0xFF,))
        t_ns = done + TORQUE_BUS_NS + OFFSET_NS
        frames.write(_msg(codec.TORQUE_ID, data), t_ns, t_ns - OFFSET_NS)
        if m in syn.dup_torque:
            frames.write(_msg(codec.TORQUE_ID, data), t_ns + 1_000, t_ns + 1_000 - OFFSET_NS)
        if m % 10 == 9:
            t_ns = done + TORQUE_BUS_NS + 200_000 + OFFSET_NS
            frames.write(_msg(codec.CTRL_STATUS_ID, codec.encode_ctrl_status(codec.STATE_ENABLED, 0, 0, 0,
                                                                             status_counter)), t_ns, 0)
            frames.write(_msg(codec.EMU_STATUS_ID, codec.encode_emu_status(codec.WATCHDOG_OK, 0,
                                                                           (tq_counter - 1) & 0xFF, status_counter)),
                         t_ns + 1_000, 0)
            status_counter = (status_counter + 1) & 0xFF
        tau_prev = tau
        if syn.applied_delay_ns is not None:
            applied_prev = (m, done + TORQUE_BUS_NS + syn.applied_delay_ns)
    sink.finish()
    syn.messages = sink.messages
    return syn
