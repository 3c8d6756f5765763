"""The recorder writer's batched paths (one plan per kind of frame, a tick's three messages formatted at once,
McapSink.write_same) write what its previous per-message implementation wrote: a deterministic stream of pipe
records, fed to both, reads back to the same messages on every topic (the mcap library's reader and the
project's read_run), with the same statistics. The reference below is the previous RecordWriter's frame and
datagram code, kept here as the specification."""

from __future__ import annotations

import json
import math
import random
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from can_dbc import codec
from hil_contracts.telemetry import CTRL_FIELDS, CTRL_STRUCT, TRUTH_STRUCT
from tools import recording as ml
from tools.recording.pipe import F_BRS, F_ERR, F_ESI, F_EXT, F_FD, F_RTR, K_DGRAM, K_FRAME, K_NOTE, PIPE_FRAME
from tools.recording.record_writer import RecordWriter, margin_row

_LOOP_INDEX = tuple(CTRL_FIELDS.index(f) for f in ml.LOOP_FIELDS[1:])


class PreviousWriter(RecordWriter):
    """The per-message implementation before the batched one (its _frame and the ctrl branch of _dgram)."""

    def _frame(self, payload: bytes, t_ns: int) -> None:
        mono, fid, flags, dlc = PIPE_FRAME.unpack_from(payload)
        data = payload[PIPE_FRAME.size:]
        name = self.frames.write_fields(fid, bool(flags & F_EXT), bool(flags & F_RTR), bool(flags & F_ERR),
                                        bool(flags & F_FD), bool(flags & F_BRS), bool(flags & F_ESI), dlc, data,
                                        t_ns, mono)
        self.stats["frames_by_id"][fid] += 1
        if name and not self.decoder.foreign and fid in ml.CONTRACT_NAMES:
            self._bus_events(fid, data, t_ns)
        elif name and getattr(self.decoder, "rejected", False):
            self._crc_event(fid, t_ns, "bad CRC or length", name)

    def _dgram(self, data: bytes, t_ns: int) -> None:
        if not (data[:1] == b"C" and len(data) == CTRL_STRUCT.size):
            return super()._dgram(data, t_ns)
        fmt_loop, fmt_state = ml.NumericFormatter(ml.LOOP_FIELDS), ml.NumericFormatter(ml.STATE_FIELDS)
        try:
            v = CTRL_STRUCT.unpack(data)
            seq, vals = v[1], v[2:]
            self.sink.write(self._loop, t_ns, fmt_loop((seq, *(vals[i] for i in _LOOP_INDEX))), t_ns, seq)
            self.sink.write(self._state, t_ns, fmt_state((seq, *vals)), t_ns, seq)
            self.stats["telemetry"]["ctrl"] += 1
            if self._margins is not None:
                self.sink.write(self._margins, t_ns,
                                ml.NumericFormatter(ml.MARGIN_FIELDS)(margin_row(seq, vals, self._bounds)), t_ns, seq)
        except (ValueError, UnicodeDecodeError, struct.error, TypeError):
            self.stats["telemetry_malformed"] += 1


def _ctrl(rng: random.Random, k: int, odd: str = "") -> bytes:
    vals = [rng.uniform(-2, 2) for _ in CTRL_FIELDS]
    ix = {f: i for i, f in enumerate(CTRL_FIELDS)}
    vals[ix["k"]], vals[ix["state"]], vals[ix["sample_index"]] = float(k), 3.0, float(k - 1)
    vals[ix["deadline_ns"]], vals[ix["mono_ns"]] = 1.7e18 + k * 1e6, 5e12 + k * 1e6
    vals[ix["lateness_ns"]], vals[ix["work_ns"]] = rng.uniform(0, 9e4), rng.uniform(1e3, 5e4)
    if odd == "nan":  # non-finite numbers: null in the JSON
        vals[ix["q1"]], vals[ix["s2"]], vals[ix["work_ns"]] = math.nan, math.inf, -math.inf
    elif odd == "nan-state":  # a state that is not a number: /ctrl/margins cannot be written (counted)
        vals[ix["state"]] = math.nan
    elif odd == "big":  # an integer field past 64 bits: the formatter's json.dumps path
        vals[ix["overruns"]] = 1e30
    elif odd == "inf-state":
        vals[ix["state"]] = math.inf
    return CTRL_STRUCT.pack(b"C", k, *vals)


def stream(seed: int, nodes: tuple[int, ...] = (), ticks: int = 1500) -> list[tuple[int, int, bytes]]:
    """Pipe records (t_ns, kind, payload) of a run with every kind of frame, telemetry and their odd cases (and
    ODrive frames of `nodes`)."""
    rng = random.Random(seed)
    t0 = 1_766_000_000_000_000_000
    out = []

    def frame(t: int, fid: int, data: bytes, flags: int = 0, dlc: int | None = None) -> None:
        out.append((t, K_FRAME, PIPE_FRAME.pack(t - 7, fid, flags, len(data) if dlc is None else dlc) + data))

    for k in range(ticks):
        t = t0 + k * 1_000_000 + rng.randrange(0, 30_000)
        frame(t, codec.ENCODER_ID, codec.encode_encoder(rng.randrange(-30000, 30000), rng.randrange(-9, 9), k & 0xFF))
        tq = codec.encode_torque(rng.uniform(-5, 5), rng.uniform(-5, 5), k & 0xFF, k & 0xFF, codec.FLAG_ENABLED)
        if k % 97 == 5:  # a bad CRC
            tq = tq[:7] + bytes(((tq[7] + 1) & 0xFF,))
        frame(t + 80_000, codec.TORQUE_ID, tq)
        if k % 10 == 0:
            frame(t + 90_000, codec.CTRL_STATUS_ID, codec.encode_ctrl_status(k // 300 % 3, (k // 500) & 1, 0, 0,
                                                                             k & 0xFF))
            frame(t + 95_000, codec.EMU_STATUS_ID, codec.encode_emu_status(k // 400 % 3, 0, k & 0xFF, k & 0xFF))
            if k % 200 == 0:
                frame(t + 96_000, codec.EMU_STATUS_ID, bytes(8))  # a bad CRC: an event
        if k % 50 == 7:  # the odd frames: short, 29-bit, remote, error, CAN FD, foreign, empty
            frame(t + 100_000, codec.ENCODER_ID, b"\x01\x02\x03")
            frame(t + 101_000, 0x1ABCDE, rng.randbytes(8), F_EXT)
            frame(t + 102_000, 0x123, b"", F_RTR, 4)
            frame(t + 103_000, 0x20000004, bytes(8), F_ERR | F_EXT)
            frame(t + 104_000, 0x321, rng.randbytes(24), F_FD | F_BRS | F_ESI, 11)
            frame(t + 105_000, 0x7FF, b"")
        odd = {3: "nan", 4: "big", 9: "nan-state"}.get(k % 400, "")
        out.append((t + 400_000, K_DGRAM, _ctrl(rng, k, odd)))
        out.append((t + 150_000, K_DGRAM, TRUTH_STRUCT.pack(b"T", k, *(rng.uniform(-1, 1)
                                                                     for _ in range(TRUTH_STRUCT.size // 8 - 1)))))
        for node in nodes if k < 600 else ():
            frame(t + 300_000 + node, (node << 5) | 0x09, struct.pack("<ff", rng.uniform(-1, 1), rng.uniform(-5, 5)))
        if k % 300 == 1:
            out.append((t + 200_000, K_NOTE, b"a note"))
            body = json.dumps({"source": "controller", "kind": "state", "text": "ARMED -> RUNNING", "t": t / 1e9})
            out.append((t + 210_000, K_DGRAM, b"E\0\0\0" + struct.pack("<I", k) + body.encode()))
    out.sort(key=lambda r: r[0])
    t = out[len(out) // 2][0]  # a datagram arriving late (its log time goes back: clamped) and a malformed one
    out[len(out) // 2:len(out) // 2] = [(t - 20_000_000, K_DGRAM, _ctrl(rng, 0)), (t + 1, K_DGRAM, b"C short")]
    return out


def write(cls: type, path: Path, records: list, decoder: ml.FrameDecoder, run: dict | None,
          chunk_size: int) -> dict:
    w = cls(path, decoder, "udp-netns:239.0.0.1", chunk_size, {"run": run} if run else {})
    i = 0
    while i < len(records):  # the 2 ms batches of the pipe
        j = min(len(records), i + 7)
        w.feed(records[i:j])
        i = j
    stats = w.close({"rx_frames": 0})
    return {k: v for k, v in stats.items() if k not in ("writer_cpu_s",)}


def messages(path: Path) -> dict[str, list[tuple]]:
    out: dict[str, list[tuple]] = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.sequence, m.data))
    return out


RUN = {"kb1": "[0.3, 0.25]", "kb2": "[1.0, 1.5]", "ks": "[2.0, 2.5]", "torque_limit": "[12.0, 10.0]"}


@pytest.mark.parametrize(("dbc", "nodes", "run", "chunk_size"), [
    (None, (), RUN, 64 * 1024),                        # the contract: bounds known (/ctrl/margins), small chunks
    (None, (), None, ml.CHUNK_SIZE),                   # no --config: no margins, no encoder resolution
    ("odrive_cansimple.dbc", (2, 3), RUN, 16 * 1024),  # a node-addressed foreign DBC
    (None, (), {**RUN, "ks": "[0.0, 2.5]"}, ml.CHUNK_SIZE),  # a zero bound: the margins' errors counted
])
def test_batched_writer_writes_what_the_previous_one_wrote(tmp_path, dbc, nodes, run, chunk_size):
    records = stream(len(tmp_path.name), nodes)  # (with ODrive frames of both nodes among the contract's)
    dbc_path = codec.DBC_PATH.with_name(dbc) if dbc else None
    got = {}
    for name, cls in (("previous", PreviousWriter), ("batched", RecordWriter)):
        path = tmp_path / f"{name}.mcap"
        stats = write(cls, path, records, ml.FrameDecoder(dbc_path, 8192 if run else None, nodes), run, chunk_size)
        got[name] = (path, stats, messages(path))
    (p_old, s_old, m_old), (p_new, s_new, m_new) = got["previous"], got["batched"]
    assert sorted(m_old) == sorted(m_new)
    for topic in m_old:
        assert m_new[topic] == m_old[topic], topic
    assert s_new == s_old
    # the run's own statistics saw the odd cases, so the comparison covered them
    assert s_new["log_time_clamped"] > 0 and s_new["telemetry_malformed"] >= 1
    if run and json.loads(run["ks"])[0] == 0:
        assert s_new["writer_errors"] > 0
    if run and json.loads(run["ks"])[0] != 0:
        assert "/ctrl/margins" in m_new and s_new["telemetry_malformed"] >= 2  # + the NaN state's margins
    # and the project's reader decodes both files to the same columns
    a, b = ml.read_run(p_old), ml.read_run(p_new)
    for topic in m_old:
        ta, tb = a.table(topic), b.table(topic)
        assert sorted(ta.columns) == sorted(tb.columns)
        for col in ta.columns:
            x, y = ta[col], tb[col]
            assert x.shape == y.shape, (topic, col)
            if x.dtype.kind == "f":
                assert np.array_equal(x, y, equal_nan=True), (topic, col)
            else:
                assert (x == y).all(), (topic, col)


class _FakeLive:
    """What LiveSink needs of the Foxglove server: channel(topic, schema, metadata).log(data, log_time=)."""

    def __init__(self) -> None:
        self.got: dict[str, list[tuple[int, bytes]]] = {}

    def channel(self, topic: str, schema: dict, metadata: dict | None = None):  # noqa: ANN201, ARG002
        got = self.got.setdefault(topic, [])

        class Channel:
            @staticmethod
            def log(data: bytes, log_time: int) -> None:
                got.append((log_time, bytes(data)))

        return Channel


def test_the_live_view_gets_every_message_the_file_gets(tmp_path):
    """The batched writes reach the live view too (LiveSink): every topic, the same bytes, in the same order."""
    live = _FakeLive()
    w = RecordWriter(tmp_path / "live.mcap", ml.FrameDecoder(None, 8192), "udp-netns", 32 * 1024, {"run": RUN},
                     live=live)
    records = stream(3, ticks=400)
    for i in range(0, len(records), 9):
        w.feed(records[i:i + 9])
    w.close(None)
    in_file = messages(tmp_path / "live.mcap")
    assert {"/ctrl/state", "/ctrl/margins", "/can/Encoder", "/can/rx"} <= set(in_file)
    for topic, msgs in in_file.items():
        assert [d for _, d in live.got.get(topic, [])] == [m[3] for m in msgs], topic


@pytest.mark.parametrize("config", ["digital-1k.yaml", "odrive-two-axis.yaml", "cia402-two-axis.yaml"])
def test_the_metadata_bsm_hil_run_hands_the_recorder_is_what_it_would_make(config):
    """`bsm-hil run` makes the recording's metadata records from its loaded scenario (--meta-json): the same
    records as the recorder's own run_metadata() from the same arguments (the start time apart)."""
    import types

    from tests.helpers import ROOT
    from tools.commands.common import scenario
    from tools.hil.children import recorder_metadata
    from tools.recording.recorder import build_parser, run_metadata

    cfg = str(ROOT / "config" / config)
    sc = scenario(types.SimpleNamespace(config=cfg, law=None, ctrl_hz=None, seed=7, duration=3.0))
    argv = ["--bus", "udp-netns:239.74.163.2", "--out", "x.mcap", "--config", cfg, "--meta", "timing=realtime",
            "--meta", "clock=world", "--seed", "7", "--run-duration", "3.0"]
    if sc.bus.profile == "odrive-cansimple":
        argv += ["--dbc", str(codec.DBC_PATH.with_name("odrive_cansimple.dbc")), "--dbc-nodes", "2,3"]
    handed = json.loads(recorder_metadata(argv, sc))
    a = build_parser().parse_args(argv)
    own = run_metadata(a.bus, a.config, {"law": a.law, "ctrl_hz": a.ctrl_hz, "seed": a.seed,
                                          "duration_s": a.run_duration},
                       dict(kv.split("=", 1) for kv in a.meta), Path(a.dbc) if a.dbc else codec.DBC_PATH)
    for m in (handed, own):
        assert m["run"].pop("started_utc")
    assert handed == json.loads(json.dumps(own))
    assert handed["run"]["seed"] == "7" and "text" in handed["config"]
