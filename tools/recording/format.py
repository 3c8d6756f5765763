"""The run's MCAP format: topics, their fields and JSON schemas, the fast JSON formatting of messages and the
MCAP record primitives (https://mcap.dev/spec) that the writer and the reader share.

One file holds everything (conventions in docs/recording.md): every CAN frame raw on `/can/rx`,
its decoded signals on `/can/<Message>`, the controller's per-tick internals on `/ctrl/loop` and
`/ctrl/state`, the emulator's ground truth on `/plant/truth`, and `/events`. Messages are JSON
with a `jsonschema` schema each, so Foxglove opens and plots them without a plugin.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from collections.abc import Iterable
from typing import Any

import orjson

from can_dbc import codec
from hil_contracts.records import CTRL_LOOP, CTRL_TICK, TRUTH

# --- topics ----------------------------------------------------------------------------------------
TOPIC_RAW = "/can/rx"
TOPIC_LOOP = "/ctrl/loop"
TOPIC_STATE = "/ctrl/state"
TOPIC_TRUTH = "/plant/truth"
TOPIC_EVENTS = "/events"
DECODED_PREFIX = "/can/"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
CHUNK_SIZE = 256 * 1024
# The readers' bound on one chunk's declared (uncompressed) size and on one top-level record, checked before
# anything is decompressed or read: our writers make 256 KiB chunks; a hostile 98 kB file whose zstd chunk
# declares 3 GiB would otherwise make the reader allocate that much (docs/safety.md, hostile input).
MAX_CHUNK_BYTES = 64 * 1024 * 1024
PROFILE = ""  # no ROS profile: plain JSON channels

RAW_FIELDS = ("seq", "t_rx_ns", "mono_ns", "channel", "id", "name", "is_extended", "is_rtr", "is_error", "is_fd",
              "brs", "esi", "dlc", "len", "data", "bytes")
LOOP_FIELDS = ("seq", *CTRL_LOOP.names)
STATE_FIELDS = ("seq", *CTRL_TICK.names)
TRUTH_TOPIC_FIELDS = ("seq", *TRUTH.names)
EVENT_FIELDS = ("seq", "t", "source", "kind", "text")
_INT_FIELDS = frozenset({"seq"} | {c.name for r in (CTRL_TICK, TRUTH) for c in r.columns if c.integer})

# units of the raw frame's fields (the telemetry records carry their own: hil_contracts.records)
_UNITS = {"t_rx_ns": "ns CLOCK_REALTIME (kernel receive time at the recorder)"}


# --- JSON schemas --------------------------------------------------------------------------------
def _prop(name: str, kind: str) -> dict[str, Any]:
    p: dict[str, Any] = {"type": kind}
    if name in _UNITS:
        p["description"] = _UNITS[name]
    return p


def _object_schema(title: str, props: dict[str, dict[str, Any]], required: Iterable[str]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props, "required": list(required)}


RAW_SCHEMA = _object_schema("bsm_hil.CanFrame", {
    "seq": {"type": "integer", "description": "per-channel sequence number at the recorder"},
    "t_rx_ns": _prop("t_rx_ns", "integer"),
    "mono_ns": {"type": "integer", "description": "ns CLOCK_MONOTONIC when the recorder's receive loop got it"},
    "channel": {"type": "string"},
    "id": {"type": "integer"},
    "name": {"type": "string", "description": "DBC message name, '' if unknown"},
    "is_extended": {"type": "boolean"}, "is_rtr": {"type": "boolean"}, "is_error": {"type": "boolean"},
    "is_fd": {"type": "boolean"}, "brs": {"type": "boolean"}, "esi": {"type": "boolean"},
    "dlc": {"type": "integer", "description": "DLC code (0..15)"},
    "len": {"type": "integer", "description": "data length in bytes"},
    "data": {"type": "string", "contentEncoding": "base64"},
    "bytes": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
}, RAW_FIELDS)
LOOP_SCHEMA = CTRL_LOOP.json_schema()
STATE_SCHEMA = CTRL_TICK.json_schema()
TRUTH_SCHEMA = TRUTH.json_schema()
# /events is Foxglove's well-known foxglove.Log (its Log panel shows it as is): our `source` and `kind` are its
# `name` ("controller/fault"), our text its `message`, the sender's clock its `timestamp`, the sender's sequence
# number the MCAP message's `sequence`. Files written before this (schema bsm_hil.Event, fields EVENT_FIELDS)
# are still read: the reader turns both into the columns of EVENT_FIELDS (reader.events_table).
EVENT_SCHEMA_NAME = "foxglove.Log"
LEGACY_EVENT_SCHEMA = _object_schema("bsm_hil.Event", {
    "seq": {"type": "integer"}, "t": {"type": "number", "description": "s since the epoch (sender's clock)"},
    "source": {"type": "string", "description": "controller | emulator | bus | recorder"},
    "kind": {"type": "string", "description": "state | fault | watchdog | estop | enable | injection | note"},
    "text": {"type": "string"},
}, EVENT_FIELDS)
LOG_LEVELS = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
EVENT_LEVEL = {"fault": 4, "estop": 4, "watchdog": 3, "injection": 3}  # every other kind is INFO (2)
EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": EVENT_SCHEMA_NAME,
    "description": "A log message", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time", "description": "Timestamp of log message",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": k, "const": v} for k, v in LOG_LEVELS.items()]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name (bsm-hil: SOURCE/KIND, e.g. controller/fault)"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}


def event_log_json(t: float, source: str, kind: str, text: str) -> bytes:
    """One /events message (foxglove.Log); `t` is the sender's clock in s since the epoch."""
    t_ns = int(round(t * 1e9)) if math.isfinite(t) and t >= 0 else 0
    return json.dumps({"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                       "level": EVENT_LEVEL.get(kind, 2), "message": text, "name": f"{source}/{kind}",
                       "file": "", "line": 0}, separators=(",", ":")).encode()

# /ctrl/margins: derived by the recorder's writer from /ctrl/state and the run's bounds, one per tick, so a plot
# (Foxglove, docs/foxglove/bsm-hil-layout.json) shows each error against its bound without arithmetic:
# delta1 = q - q*, delta2 = dq_hat - dq*, s, torque, each with its +bound and -bound (constant fields)
TOPIC_MARGINS = "/ctrl/margins"
MARGIN_FIELDS = ("seq", "t", "state", "lateness_us", "work_us",
                 *(f"{f}_{j}" for j in (1, 2) for f in (
                     "q", "qd", "delta1", "kb1", "neg_kb1", "delta2", "kb2", "neg_kb2", "s", "ks", "neg_ks", "tau",
                     "tau_max", "neg_tau_max", "margin")))
_MARGIN_UNITS = {"t": "s", "lateness_us": "us", "work_us": "us", "q": "rad", "qd": "rad", "delta1": "rad",
                 "kb1": "rad", "neg_kb1": "rad", "delta2": "rad/s", "kb2": "rad/s", "neg_kb2": "rad/s", "s": "rad/s",
                 "ks": "rad/s", "neg_ks": "rad/s", "tau": "N.m", "tau_max": "N.m", "neg_tau_max": "N.m",
                 "margin": "worst of |delta1|/Kb1, |delta2|/Kb2, |s|/Ks (1 = on the bound)"}
MARGIN_SCHEMA = _object_schema("bsm_hil.CtrlMargins", {
    f: {"type": "integer" if f in ("seq", "state") else ["number", "null"],
        **({"description": _MARGIN_UNITS[f.rsplit("_", 1)[0] if f[-2:] in ("_1", "_2") else f]}
           if (f.rsplit("_", 1)[0] if f[-2:] in ("_1", "_2") else f) in _MARGIN_UNITS else {})}
    for f in MARGIN_FIELDS}, MARGIN_FIELDS)

# decoded DBC messages of the contract: field names are the DBC signal names, SI units
DECODED_EXTRA = {codec.ENCODER_ID: ("q1", "q2"), codec.TORQUE_ID: ("Enabled",)}
_SIGNAL_UNITS = {"Torque1": "N.m", "Torque2": "N.m", "Counts1": "count", "Counts2": "count", "q1": "rad", "q2": "rad"}
CONTRACT_NAMES = {codec.ESTOP_ID: "EStop", codec.ENABLE_ID: "Enable", codec.ENCODER_ID: "Encoder",
                  codec.TORQUE_ID: "Torque", codec.CTRL_STATUS_ID: "CtrlStatus", codec.EMU_STATUS_ID: "EmuStatus"}
SENDERS = {codec.ESTOP_ID: "any", codec.ENABLE_ID: "OPERATOR", codec.ENCODER_ID: "EMU", codec.TORQUE_ID: "CTRL",
           codec.CTRL_STATUS_ID: "CTRL", codec.EMU_STATUS_ID: "EMU"}


def decoded_schema(name: str, signals: Iterable[str]) -> dict[str, Any]:
    props: dict[str, dict[str, Any]] = {"seq": {"type": "integer", "description": "seq of the raw frame"},
                                        "valid": {"type": "boolean", "description": "length and CRC ok"},
                                        "crc_ok": {"type": "boolean"}}
    for s in signals:
        props[s] = {"type": "number"}
        if s in _SIGNAL_UNITS:
            props[s]["description"] = _SIGNAL_UNITS[s]
    return _object_schema(f"bsm_hil.can.{name}", props, ("seq", "valid", "crc_ok"))


# --- channel metadata: where a topic comes from and the units of its fields ---------------------------------
_TOPIC_SOURCE = {TOPIC_RAW: "recorder (every frame on the bus, as received)", TOPIC_LOOP: "controller (firmware_py)",
                 TOPIC_STATE: "controller (firmware_py)", TOPIC_TRUTH: "emulator (plant_emulator)",
                 TOPIC_MARGINS: "recorder (derived from /ctrl/state and the run's bounds kb1, kb2, ks, torque_limit)",
                 TOPIC_EVENTS: "controller, emulator, bus (decoded by the recorder), recorder"}


def _units(schema: dict[str, Any]) -> dict[str, str]:
    def numeric(p: dict[str, Any]) -> bool:
        kinds = p.get("type")
        return bool({"number", "integer"} & set(kinds if isinstance(kinds, list) else [kinds]))

    return {k: p["description"] for k, p in schema.get("properties", {}).items()
            if isinstance(p, dict) and "description" in p and numeric(p) and k != "seq"}


def channel_metadata(topic: str, schema: dict[str, Any], source: str | None = None) -> dict[str, str]:
    """MCAP channel metadata (and the live view's): `source` (the process that produced the data) and `units`
    (JSON: field -> unit, from the schema's descriptions)."""
    src = source or _TOPIC_SOURCE.get(topic) or ("recorder (decoded with the DBC from /can/rx)"
                                                 if topic.startswith(DECODED_PREFIX) else "")
    return {"source": src, "units": json.dumps(_units(schema), separators=(",", ":"))}


# --- fast JSON formatting ------------------------------------------------------------------------
_INF = math.inf
_dumps = orjson.dumps


def finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


class NumericFormatter:
    """Formats a tuple of numbers in a fixed field order as JSON, the recorder's hot path (three per tick).

    orjson writes the numbers (shortest round-trip text, as repr; NaN and inf as null) in one C call, and one
    bytes template puts the field names between them: 4-5x faster than the %r template it replaced, which was
    ~60 % of the writer's CPU (benchmarks/bench_record_writer.py). Integer fields are written as integers. A value
    orjson refuses (an integer field beyond 64 bits) takes the json.dumps path."""

    __slots__ = ("fields", "_tpl", "_ints")

    def __init__(self, fields: tuple[str, ...]) -> None:
        self.fields = fields
        self._tpl = ("{" + ",".join(f'"{f}":%s' for f in fields) + "}").encode()
        self._ints = tuple(i for i, f in enumerate(fields) if f in _INT_FIELDS)

    def __call__(self, values: tuple[float, ...]) -> bytes:
        vals = list(values)
        for i in self._ints:
            x = vals[i]
            vals[i] = int(x) if -_INF < x < _INF else None
        try:
            return self._tpl % tuple(_dumps(vals)[1:-1].split(b","))
        except (TypeError, orjson.JSONEncodeError):
            return json.dumps({f: (finite_or_none(v) if isinstance(v, float) else v)
                               for f, v in zip(self.fields, vals, strict=True)},
                              separators=(",", ":"), allow_nan=False).encode()


_BYTE_STR = tuple(str(i) for i in range(256))
_B64 = base64.b64encode
_CAN_FD_DLC = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def len_to_dlc(n: int) -> int:
    """DLC code of a data length (CAN FD lengths round up to the next valid size)."""
    if n <= 8:
        return n
    for code, size in enumerate(_CAN_FD_DLC):
        if size >= n:
            return code
    return 15


def dlc_to_len(dlc: int) -> int:
    return _CAN_FD_DLC[dlc] if 0 <= dlc < 16 else 64


def json_bool(v: bool) -> str:
    return "true" if v else "false"


_RAW_MIDDLE: dict[tuple, str] = {}  # the constant part of /can/rx messages, per (channel, id, name, flags, dlc, len)


def raw_frame_json(seq: int, t_rx_ns: int, mono_ns: int, channel: str, fid: int, name: str, is_extended: bool,
                   is_rtr: bool, is_error: bool, is_fd: bool, brs: bool, esi: bool, dlc: int, data: bytes) -> bytes:
    """One /can/rx message (the field order of RAW_FIELDS; `channel` and `name` must be JSON-safe).

    `dlc` is the DLC code: python-can's `dlc` for classic frames (an RTR frame has no data but a DLC). The fields
    that repeat from frame to frame are formatted once per kind of frame (a bounded cache: a flood of random ids
    only clears it)."""
    n = len(data)
    key = (channel, fid, name, is_extended, is_rtr, is_error, is_fd, brs, esi, dlc, n)
    mid = _RAW_MIDDLE.get(key)
    if mid is None:
        if len(_RAW_MIDDLE) >= 4096:
            _RAW_MIDDLE.clear()
        mid = _RAW_MIDDLE[key] = raw_frame_middle(*key)
    return (f'{{"seq":{seq},"t_rx_ns":{t_rx_ns},"mono_ns":{mono_ns}{mid}{_B64(data).decode()}","bytes":'
            f'[{",".join([_BYTE_STR[b] for b in data])}]}}').encode()


def raw_frame_middle(channel: str, fid: int, name: str, is_extended: bool, is_rtr: bool, is_error: bool, is_fd: bool,
                     brs: bool, esi: bool, dlc: int, n: int) -> str:
    """The part of a /can/rx message between `mono_ns` and the data, the same for every frame of one kind."""
    return (f',"channel":"{channel}","id":{fid},"name":"{name}","is_extended":{json_bool(is_extended)},'
            f'"is_rtr":{json_bool(is_rtr)},"is_error":{json_bool(is_error)},"is_fd":{json_bool(is_fd)},'
            f'"brs":{json_bool(brs)},"esi":{json_bool(esi)},"dlc":{dlc},"len":{n},"data":"')


# raw_frame_json's text as one bytes % (the recorder's writer: its middle part prepared once per kind of frame,
# the data's base64 and byte list written by binascii and orjson in C): the same bytes, ~0.3 us less a frame
RAW_FRAME_BYTES = b'{"seq":%d,"t_rx_ns":%d,"mono_ns":%d%b%b","bytes":%b}'


def json_safe(s: str) -> str:
    """A string that can be pasted between quotes in a JSON template."""
    return json.dumps(s)[1:-1]


# --- MCAP records (https://mcap.dev/spec) -----------------------------------------------------------
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_METADATA, OP_DATA_END = 0x07, 0x09, 0x0A, 0x0C, 0x0F
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
CHUNK_HEAD = struct.Struct("<QQQI")


def pack_str(s: str) -> bytes:
    b = s.encode()
    return U32.pack(len(b)) + b


def pack_str_map(d: dict[str, str]) -> bytes:
    body = b"".join(pack_str(k) + pack_str(v) for k, v in d.items())
    return U32.pack(len(body)) + body


def pack_record(op: int, body: bytes) -> bytes:
    return OPLEN.pack(op, len(body)) + body


OPLEN = struct.Struct("<BQ")
MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time

