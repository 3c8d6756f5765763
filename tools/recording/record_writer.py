"""The recorder's writer process: the pipe's records in time order, formatted as the run's topics
and written with McapSink (started by tools.recording.recorder.Recorder as
`python -m tools.recording.record_writer --writer`; `python -m tools.recording.recorder --writer` still works)."""

from __future__ import annotations

import argparse
import binascii
import collections
import contextlib
import json
import math
import os
import resource
import signal
import struct
import sys
import time
from operator import itemgetter
from pathlib import Path
from typing import Any

import orjson

from can_dbc import codec
from hil_contracts.telemetry import CTRL_FIELDS, CTRL_STRUCT, TRUTH_STRUCT
from tools import recording as ml
from tools.recording.format import RAW_FRAME_BYTES, raw_frame_middle
from tools.recording.host import realtime_minus_monotonic_ns, versions
from tools.recording.pipe import (
    F_BRS,
    F_ERR,
    F_ESI,
    F_EXT,
    F_FD,
    F_RTR,
    K_DGRAM,
    K_END,
    K_FRAME,
    K_META,
    K_NOTE,
    PIPE_FRAME,
    PIPE_REC,
    STATS_LINE,
    parse_nodes,
)

HOLD_BACK_NS = 3_000_000     # the writer sorts items this far back before writing them
_LOOP_INDEX = tuple(CTRL_FIELDS.index(f) for f in ml.LOOP_FIELDS[1:])
_unpack_frame = PIPE_FRAME.unpack_from
_FRAME_HEAD = PIPE_FRAME.size
_RAW_FRAME = RAW_FRAME_BYTES
_b64 = binascii.b2a_base64
_dumps = orjson.dumps


def _event_kind(text: str) -> str:
    t = text.lower()
    for word, kind in (("inject", "injection"), ("watchdog", "watchdog"), ("e-stop", "estop"), ("estop", "estop"),
                       ("fault", "fault"), ("->", "state"), ("enable", "enable")):
        if word in t:
            return kind
    return "note"



_M = tuple(CTRL_FIELDS.index(f) for f in ("t", "state", "lateness_ns", "work_ns", "q1", "qd1", "dq1_hat", "dqd1",
                                           "s1", "tau1", "q2", "qd2", "dq2_hat", "dqd2", "s2", "tau2"))


def _run_bounds(run: dict[str, str] | None) -> tuple[tuple[float, float, float, float], ...] | None:
    """(kb1, kb2, ks, torque_limit) per joint from the run metadata, or None (no --config: no bounds known)."""
    try:
        cols = [json.loads(run[k]) for k in ("kb1", "kb2", "ks", "torque_limit")] if run else None
        return tuple(tuple(float(c[j]) for c in cols) for j in (0, 1)) if cols else None
    except (KeyError, ValueError, TypeError, IndexError):
        return None


def margin_row(seq: int, vals: tuple, bounds: tuple) -> tuple:
    """One /ctrl/margins row (MARGIN_FIELDS order) from a /ctrl/state row."""
    t, st, late, work, q1, qd1, dq1, dqd1, s1, tau1, q2, qd2, dq2, dqd2, s2, tau2 = (vals[i] for i in _M)
    out = [seq, t, int(st), late / 1e3, work / 1e3]
    for (kb1, kb2, ks, tmax), q, qd, dq, dqd, s, tau in ((bounds[0], q1, qd1, dq1, dqd1, s1, tau1),
                                                          (bounds[1], q2, qd2, dq2, dqd2, s2, tau2)):
        d1, d2 = q - qd, dq - dqd
        out += (q, qd, d1, kb1, -kb1, d2, kb2, -kb2, s, ks, -ks, tau, tmax, -tmax,
                max(abs(d1) / kb1, abs(d2) / kb2, abs(s) / ks))
    return tuple(out)


_INF = math.inf
_MS = tuple(ml.STATE_FIELDS.index(f) for f in ("t", "state", "q1", "qd1", "s1", "tau1", "q2", "qd2", "s2", "tau2"))


class TickFormatter:
    """A controller tick's three messages at once: /ctrl/state, /ctrl/loop (a subset of its fields) and
    /ctrl/margins, the same bytes as NumericFormatter(STATE_FIELDS), (LOOP_FIELDS) and (MARGIN_FIELDS) of
    margin_row() give (tests/test_record_fast.py compares them).

    Why: three formatters wrote the same numbers three times (~60 % of the writer's CPU at a tick). Here the
    tick's numbers are written once by orjson and split; the loop message takes its pieces, the margins message
    the pieces of q, q*, s, torque, t and state, the run's bounds are constant text in its template, and only its
    eight derived numbers (lateness and work in µs, delta1, delta2 and margin per joint) are written anew."""

    __slots__ = ("_ints", "_state_tpl", "_loop_tpl", "_loop_pick", "_margins_tpl", "_bounds")

    def __init__(self, bounds: tuple | None) -> None:
        state = ml.NumericFormatter(ml.STATE_FIELDS)
        self._ints = state._ints
        self._state_tpl = state._tpl
        self._loop_tpl = ml.NumericFormatter(ml.LOOP_FIELDS)._tpl
        self._loop_pick = itemgetter(*(ml.STATE_FIELDS.index(f) for f in ml.LOOP_FIELDS))
        self._bounds = bounds
        self._margins_tpl = None
        if bounds is not None:
            def const(v: float) -> str:  # a bound as NumericFormatter writes it (orjson; non-finite: null)
                return orjson.dumps(v).decode() if math.isfinite(v) else "null"

            parts = []
            for f in ml.MARGIN_FIELDS:
                name, _, joint = f.rpartition("_")
                j = int(joint) - 1 if joint in ("1", "2") else -1
                kb1, kb2, ks, tmax = bounds[j] if j >= 0 else (0.0,) * 4
                text = {"kb1": const(kb1), "neg_kb1": const(-kb1), "kb2": const(kb2), "neg_kb2": const(-kb2),
                        "ks": const(ks), "neg_ks": const(-ks), "tau_max": const(tmax),
                        "neg_tau_max": const(-tmax)}.get(name, "%s") if j >= 0 else "%s"
                parts.append(f'"{f}":{text.replace("%", "%%") if text != "%s" else text}')
            self._margins_tpl = ("{" + ",".join(parts) + "}").encode()

    def __call__(self, seq: int, vals: tuple) -> tuple[bytes, bytes, bytes | Exception | None]:
        """(loop, state, margins) of one tick, `vals` being CTRL_FIELDS in order. margins is None without
        bounds, and the exception margin_row() raises for this tick (a non-finite state, a zero bound) when it
        raises one: the writer then writes loop and state and counts the exception as it did."""
        row = [seq, *vals]
        for i in self._ints:
            x = row[i]
            row[i] = int(x) if -_INF < x < _INF else None
        try:
            pieces = orjson.dumps(row)[1:-1].split(b",")
        except TypeError:  # a number orjson refuses (an integer field past 64 bits): the formatters' own path
            return self._slow(seq, vals)
        state = self._state_tpl % tuple(pieces)
        loop = self._loop_tpl % self._loop_pick(pieces)
        if self._margins_tpl is None:
            return loop, state, None
        try:
            return loop, state, self._margins(pieces, vals)
        except (ValueError, OverflowError, ZeroDivisionError) as e:
            return loop, state, e

    def _margins(self, pieces: list[bytes], v: tuple) -> bytes:
        t, st, q1, qd1, s1, tau1, q2, qd2, s2, tau2 = (pieces[i] for i in _MS)
        int(v[_MS[1] - 1])  # a non-finite state raises here as margin_row's int() does (ValueError, OverflowError)
        (kb1_1, kb2_1, ks_1, _), (kb1_2, kb2_2, ks_2, _) = self._bounds
        d1a, d2a = v[_Q1] - v[_QD1], v[_DQ1] - v[_DQD1]
        d1b, d2b = v[_Q2] - v[_QD2], v[_DQ2] - v[_DQD2]
        new = orjson.dumps([v[_LATE] / 1e3, v[_WORK] / 1e3, d1a, d2a,
                            max(abs(d1a) / kb1_1, abs(d2a) / kb2_1, abs(v[_S1]) / ks_1), d1b, d2b,
                            max(abs(d1b) / kb1_2, abs(d2b) / kb2_2, abs(v[_S2]) / ks_2)])[1:-1].split(b",")
        late, work, n1a, n2a, m1, n1b, n2b, m2 = new
        return self._margins_tpl % (pieces[0], t, st, late, work, q1, qd1, n1a, n2a, s1, tau1, m1,
                                    q2, qd2, n1b, n2b, s2, tau2, m2)

    def _slow(self, seq: int, vals: tuple) -> tuple[bytes, bytes, bytes | Exception | None]:
        state = ml.NumericFormatter(ml.STATE_FIELDS)((seq, *vals))
        loop = ml.NumericFormatter(ml.LOOP_FIELDS)((seq, *(vals[i] for i in _LOOP_INDEX)))
        if self._bounds is None:
            return loop, state, None
        try:
            return loop, state, ml.NumericFormatter(ml.MARGIN_FIELDS)(margin_row(seq, vals, self._bounds))
        except (ValueError, OverflowError, ZeroDivisionError) as e:
            return loop, state, e


_Q1, _QD1, _DQ1, _DQD1, _S1, _Q2, _QD2, _DQ2, _DQD2, _S2, _LATE, _WORK = (
    CTRL_FIELDS.index(f) for f in ("q1", "qd1", "dq1_hat", "dqd1", "s1", "q2", "qd2", "dq2_hat", "dqd2", "s2",
                                   "lateness_ns", "work_ns"))


class RecordWriter:
    """The writer process: records from the pipe, put in time order with a short hold-back (frames and
    datagrams come from different sockets), formatted as the run's topics and written with McapSink."""

    def __init__(self, out: Path, decoder: ml.FrameDecoder, channel: str, chunk_size: int,
                 meta: dict[str, dict[str, str]], dbc: Path | None = None, live: Any = None,
                 status_tty: str | None = None, reserve_bytes: int = 0) -> None:
        # the version the receive process recorded in the metadata (versions() again here: ~0.05 CPU-s of imports)
        version = meta.get("versions", {}).get("bsm-hil") or versions()["bsm-hil"]
        library = f"bsm-hil recorder {version}; MCAP writer {ml.McapSink.__module__}.McapSink"
        if live is not None:  # the live view: the same messages, also to the Foxglove server (tools/recording/live.py)
            from tools.recording.live import LiveSink

            self.sink: ml.McapSink = LiveSink(out, library, live, chunk_size=chunk_size, reserve_bytes=reserve_bytes)
        else:
            self.sink = ml.McapSink(out, library=library, chunk_size=chunk_size, reserve_bytes=reserve_bytes)
        self.status = None
        if status_tty:
            from tools.recording.live import StatusLine

            try:
                self.status = StatusLine(status_tty, meta.get("run"))
            except OSError:  # no such terminal (any more): no status line
                self.status = None
        self.decoder = decoder
        self.frames = ml.FrameTopics(self.sink, decoder, channel)
        self.stats: dict[str, Any] = {"frames_by_id": collections.Counter(), "telemetry": collections.Counter(),
                                      "telemetry_malformed": 0, "writer_errors": 0, "queue_max": 0, "events": 0}
        self._loop, self._state, self._truth, self._events = (
            self.sink.channel(topic, schema, ml.channel_metadata(topic, schema))
            for topic, schema in ((ml.TOPIC_LOOP, ml.LOOP_SCHEMA), (ml.TOPIC_STATE, ml.STATE_SCHEMA),
                                  (ml.TOPIC_TRUTH, ml.TRUTH_SCHEMA), (ml.TOPIC_EVENTS, ml.EVENT_SCHEMA)))
        self._fmt_truth = ml.NumericFormatter(ml.TRUTH_TOPIC_FIELDS)
        self._plans: dict[tuple[int, int, int, int], tuple] = {}  # kind of frame -> how it is written (_plan)
        self._event_seq = 0
        self._watch: dict[tuple[int, str], int] = {}
        self._crc_fail_events = 0
        self._held: list[tuple] = []
        self._margins = self._bounds = None
        self._bounds = _run_bounds(meta.get("run"))
        if self._bounds is not None:
            self._margins = self.sink.channel(ml.TOPIC_MARGINS, ml.MARGIN_SCHEMA,
                                              ml.channel_metadata(ml.TOPIC_MARGINS, ml.MARGIN_SCHEMA))
        self._fmt_tick = TickFormatter(self._bounds)
        for name, data in meta.items():
            self.sink.metadata(name, data)
        if dbc is not None:  # the DBC itself, as an attachment (the metadata keeps its file name and sha256)
            try:
                self.sink.attachment(dbc.name, "text/plain", dbc.read_bytes(), time.time_ns(),
                                     dbc.stat().st_mtime_ns)
            except OSError as e:
                print(f"recorder: cannot attach the DBC {dbc.name}: {e.strerror or e}", file=sys.stderr, flush=True)

    def feed(self, items: list[tuple], final: bool = False) -> None:
        """Write items (t_ns, kind, payload) older than the newest minus HOLD_BACK_NS, in time order."""
        if len(items) > self.stats["queue_max"]:
            self.stats["queue_max"] = len(items)
        batch = self._held + items
        batch.sort(key=itemgetter(0))
        cut = len(batch)
        if not final and batch:
            limit = batch[-1][0] - HOLD_BACK_NS
            while cut and batch[cut - 1][0] > limit:
                cut -= 1
        self._held = batch[cut:]
        for i in range(cut):
            t_ns, kind, payload = batch[i]
            try:
                if kind == K_FRAME:
                    self._frame(payload, t_ns)
                elif kind == K_DGRAM:
                    self._dgram(payload, t_ns)
                elif kind == K_NOTE:
                    self._event(payload.decode(), "recorder", "note", t_ns)
            except Exception as e:  # noqa: BLE001 - one odd item must never stop the recording
                self.stats["writer_errors"] += 1
                if self.stats["writer_errors"] == 1:
                    print(f"recorder: cannot write an item ({type(e).__name__}: {e}); counting and going on",
                          file=sys.stderr, flush=True)
        if self.status is not None:
            self.status.maybe_show()

    def _plan(self, fid: int, flags: int, dlc: int, n: int) -> tuple:
        """How one kind of frame (id, flags, DLC, length) is written, worked out once: the constant middle of its
        /can/rx text, its DBC name, the decoded topic's channel and whether a bus analyser's events follow."""
        ext, rtr, err = bool(flags & F_EXT), bool(flags & F_RTR), bool(flags & F_ERR)
        topics = self.frames
        name = "" if (ext or err or rtr) else topics.names.get(fid, "")
        middle = raw_frame_middle(topics.channel, fid, name, ext, rtr, err, bool(flags & F_FD),
                                            bool(flags & F_BRS), bool(flags & F_ESI), dlc, n).encode()
        plan = (middle, name, topics.decoded.get(fid) if name else None,
                bool(name) and not self.decoder.foreign and fid in ml.CONTRACT_NAMES)
        if len(self._plans) >= 4096:  # a flood of random ids only clears it
            self._plans.clear()
        self._plans[(fid, flags, dlc, n)] = plan
        return plan

    def _frame(self, payload: bytes, t_ns: int) -> None:
        """/can/rx and the decoded topic of one frame: FrameTopics.write_fields's messages (the same bytes,
        sequence numbers and counts), written through a plan per kind of frame and one write_same()."""
        mono, fid, flags, dlc = _unpack_frame(payload)
        data = payload[_FRAME_HEAD:]
        plan = self._plans.get((fid, flags, dlc, len(data)))
        if plan is None:
            plan = self._plan(fid, flags, dlc, len(data))
        middle, name, decoded_cid, contract = plan
        topics = self.frames
        topics.seq += 1
        seq = topics.seq
        raw = _RAW_FRAME % (seq, t_ns, mono, middle, _b64(data, newline=False), _dumps(list(data)))
        topics.frames += 1
        self.stats["frames_by_id"][fid] += 1
        if name:
            try:
                dec = self.decoder.decode(fid, data, seq)
            except Exception:  # (the raw frame is written first either way, as FrameTopics writes it)
                self.sink.write(topics.raw, t_ns, raw, t_ns, seq)
                raise
            if dec is not None:
                self.sink.write_same(t_ns, t_ns, ((topics.raw, raw, seq), (decoded_cid, dec, seq)))
                topics.decoded_count += 1
            else:
                self.sink.write(topics.raw, t_ns, raw, t_ns, seq)
            if contract:
                self._bus_events(fid, data, t_ns)
            elif getattr(self.decoder, "rejected", False):  # an N-joint arm frame its decoder refused
                self._crc_event(fid, t_ns, "bad CRC or length", name)
        else:
            self.sink.write(topics.raw, t_ns, raw, t_ns, seq)

    def _dgram(self, data: bytes, t_ns: int) -> None:
        kind = data[:1]
        sink = self.sink
        try:
            if kind == b"C" and len(data) == CTRL_STRUCT.size:
                v = CTRL_STRUCT.unpack(data)
                seq, vals = v[1], v[2:]
                loop, state, margins = self._fmt_tick(seq, vals)
                if margins is None or isinstance(margins, Exception):
                    sink.write_same(t_ns, t_ns, ((self._loop, loop, seq), (self._state, state, seq)))
                    self.stats["telemetry"]["ctrl"] += 1
                    if margins is not None:
                        raise margins  # (counted below as malformed, or as a writer error, as before)
                else:
                    sink.write_same(t_ns, t_ns, ((self._loop, loop, seq), (self._state, state, seq),
                                                 (self._margins, margins, seq)))
                    self.stats["telemetry"]["ctrl"] += 1
                if self.status is not None:
                    self.status.ctrl(vals)
            elif kind == b"T" and len(data) == TRUTH_STRUCT.size:
                v = TRUTH_STRUCT.unpack(data)
                sink.write(self._truth, t_ns, self._fmt_truth(v[1:]), t_ns, v[1])
                self.stats["telemetry"]["truth"] += 1
            elif kind == b"E" and len(data) >= 8:
                (seq,) = struct.unpack_from("<I", data, 4)
                body = json.loads(data[8:].decode())
                text = str(body.get("text", ""))
                self._event(text, str(body.get("source", "?")), body.get("kind") or _event_kind(text), t_ns,
                            float(body.get("t", t_ns / 1e9)), seq)
                self.stats["telemetry"]["event"] += 1
            else:
                self.stats["telemetry_malformed"] += 1
        except (ValueError, UnicodeDecodeError, struct.error, TypeError):
            self.stats["telemetry_malformed"] += 1

    def _event(self, text: str, source: str, kind: str, t_ns: int, t: float | None = None,
               seq: int | None = None) -> None:
        """One /events message (foxglove.Log); `seq` (the sender's, else our own count) is its MCAP sequence."""
        self._event_seq += 1
        self.sink.write(self._events, t_ns, ml.event_log_json(t_ns / 1e9 if t is None else t, source, kind, text),
                        t_ns, self._event_seq if seq is None else seq)
        self.stats["events"] += 1

    def _changed(self, key: tuple[int, str], value: int) -> bool:
        old = self._watch.get(key)
        self._watch[key] = value
        return old is not None and old != value or (old is None and key[1] in ("fault", "watchdog") and value != 0)

    def _bus_events(self, fid: int, data: bytes, t_ns: int) -> None:
        """Events a bus analyser sees: stops, enables, state/fault/watchdog changes, CRC failures."""
        if len(data) != 8:
            return self._crc_event(fid, t_ns, "wrong length")
        if fid in (codec.ENCODER_ID, codec.TORQUE_ID):
            if codec.crc8(data, fid) != data[7]:
                self._crc_event(fid, t_ns)
            return
        if fid == codec.CTRL_STATUS_ID:
            v = codec.decode_ctrl_status(data)
            if v is None:
                return self._crc_event(fid, t_ns)
            if self._changed((fid, "state"), v[0]):
                self._event(f"CtrlStatus.State -> {v[0]}", "bus", "state", t_ns)
            if self._changed((fid, "fault"), v[1]):
                self._event(f"CtrlStatus.FaultBits -> {codec.fault_names(v[1]) or 0}", "bus", "fault", t_ns)
        elif fid == codec.EMU_STATUS_ID:
            v = codec.decode_emu_status(data)
            if v is None:
                return self._crc_event(fid, t_ns)
            if self._changed((fid, "watchdog"), v[0]):
                name = {0: "OK", 1: "TRIPPED", 2: "WAITING"}.get(v[0], str(v[0]))
                self._event(f"EmuStatus.Watchdog -> {name}", "bus", "watchdog", t_ns)
        elif fid == codec.ESTOP_ID:
            v = codec.decode_estop(data)
            self._event(f"EStop frame source {v[0]} reason {v[1]}" if v else "EStop frame with bad CRC", "bus",
                        "estop", t_ns)
        elif fid == codec.ENABLE_ID:
            v = codec.decode_enable(data)
            name = {0: "DISABLE", 1: "ENABLE", 2: "CLEAR_FAULT_AND_ENABLE"}.get(v[0], str(v[0])) if v else "bad CRC"
            self._event(f"Enable request {name}", "bus", "enable", t_ns)

    def _crc_event(self, fid: int, t_ns: int, what: str = "bad CRC", name: str | None = None) -> None:
        self._crc_fail_events += 1
        if self._crc_fail_events <= 20:  # the analysis counts them all; the event log only shows the first
            name = ml.CONTRACT_NAMES.get(fid, "") if name is None else name
            self._event(f"{what} on 0x{fid:03X} {name}", "bus", "fault", t_ns)

    def close(self, receive_stats: dict[str, Any] | None) -> dict[str, Any]:
        """Write what is held, the statistics and the closing metadata; finish() the file."""
        self.feed([], final=True)
        if self.status is not None:
            self.status.close()
        s: dict[str, Any] = dict(receive_stats or {"receive_process": "vanished (pipe closed without END)"})
        s.update(self.stats)
        s["frames"], s["decoded"] = self.frames.frames, self.frames.decoded_count
        s["frames_by_id"] = {f"0x{k:03X}": v for k, v in sorted(self.stats["frames_by_id"].items())}
        s["telemetry"] = dict(self.stats["telemetry"])
        s["log_time_clamped"] = self.sink.clamped
        s["messages"] = self.sink.messages
        s["messages_lost"] = self.sink.lost
        if self.sink.error is not None:  # disk full (or a file-size limit): what was kept is readable
            e = self.sink.error
            s["write_error"] = f"{e.strerror or e} (errno {e.errno})"
            s["reserve_hit"] = self.sink.reserve_hit
        ru = resource.getrusage(resource.RUSAGE_SELF)
        s["writer_cpu_s"] = round(ru.ru_utime + ru.ru_stime, 3)
        self.sink.metadata("recorder_stats", {k: json.dumps(v) for k, v in s.items()})
        self.sink.metadata("clocks_end", {"realtime_minus_monotonic_ns_end": str(realtime_minus_monotonic_ns())})
        self.sink.finish()
        s["summary_written"] = self.sink.summary_written
        return s



def writer_main(argv: list[str]) -> int:
    """`python -m tools.recording.record_writer --writer FD ...`: the writer process (started by Recorder)."""
    p = argparse.ArgumentParser(prog="tools.recording.record_writer --writer")
    p.add_argument("--writer", type=int, required=True, help="read end of the pipe")
    p.add_argument("--out", required=True)
    p.add_argument("--chunk-size", type=int, default=ml.CHUNK_SIZE)
    p.add_argument("--channel", default="can0")
    p.add_argument("--dbc")
    p.add_argument("--encoder-cpr", type=int)
    p.add_argument("--dbc-nodes", default="")
    p.add_argument("--stats-out", required=True)
    p.add_argument("--live", action="store_true", help="also stream every message to a Foxglove WebSocket server")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--status-tty", help="write the status line to this terminal device")
    p.add_argument("--reserve-bytes", type=int, default=0, help="leave this much free on the file system")
    args = p.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the receive process decides when to stop (END record);
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the whole process group
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # never the receiver's FIFO priority
    except (OSError, AttributeError):
        pass
    live = None
    if args.live:  # after the scheduling class is normal: the server's threads inherit it
        try:
            from tools.recording.live import LiveServer

            live = LiveServer(args.host, args.port)
        except Exception as e:  # noqa: BLE001 - ImportError, a port taken since the command checked it: one line
            print(f"live view: cannot listen on {args.host}:{args.port} ({type(e).__name__}: {e})", flush=True)
            return 2
        print(f"live view: ws://{args.host}:{live.port} (Foxglove: Open connection, Foxglove WebSocket; "
              f"layout docs/foxglove/bsm-hil-layout.json)", file=sys.stderr, flush=True)
    dbc = Path(args.dbc) if args.dbc else codec.DBC_PATH
    kw = {"dbc": dbc, "live": live, "status_tty": args.status_tty, "reserve_bytes": args.reserve_bytes}
    fd = args.writer
    decoder = ml.FrameDecoder(args.dbc, args.encoder_cpr, parse_nodes(args.dbc_nodes))
    buf = b""  # what the last read left of an incomplete record (bytes: a slice of it is one copy)
    writer: RecordWriter | None = None
    end_stats: dict[str, Any] | None = None
    done = False
    while not done:
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            break
        buf = buf + chunk if buf else chunk
        items, pos = [], 0
        n = len(buf)
        head = PIPE_REC.size
        unpack = PIPE_REC.unpack_from
        while pos + head <= n:
            kind, length, t_ns = unpack(buf, pos)
            end = pos + head + length
            if end > n:
                break
            payload = buf[pos + head:end]
            pos = end
            if kind == K_META:
                meta = json.loads(payload)
                if "arm" in meta:  # an N-joint arm run: its frames per joint group (tools/recording/arm_decoder.py)
                    from tools.recording.arm_decoder import decoder_for

                    decoder = decoder_for(meta, decoder)
                try:
                    writer = RecordWriter(Path(args.out), decoder, args.channel, args.chunk_size, meta, **kw)
                except OSError as e:  # the file cannot even be started (disk full, read-only): one line
                    print(f"cannot write {args.out}: {e.strerror or e}", flush=True)
                    return 2
                print("READY", flush=True)
            elif kind == K_END:
                end_stats = json.loads(payload)
                done = True
                break
            else:
                items.append((t_ns, kind, payload))
        buf = buf[pos:]
        if writer is None:
            writer = RecordWriter(Path(args.out), decoder, args.channel, args.chunk_size, {}, **kw)
        if items:
            writer.feed(items)
    if writer is None:
        return 1
    stats = writer.close(end_stats)
    if live is not None:
        live.stop()
    try:
        Path(args.stats_out).write_text(json.dumps(stats, indent=1) + "\n")
    except OSError:  # a full disk: the statistics go to the receive process on stdout instead (Recorder.stop)
        with contextlib.suppress(OSError):
            Path(args.stats_out).unlink(missing_ok=True)
        print(STATS_LINE + json.dumps(stats, separators=(",", ":")), flush=True)
    return 0



if __name__ == "__main__":  # the recorder starts its writer as `python -m tools.recording.record_writer`: only
    sys.exit(writer_main(sys.argv[1:]))  # what writing needs is imported (not the receive side's modules)
