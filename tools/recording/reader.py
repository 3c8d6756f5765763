"""The fast columnar reader. Why one of our own beside the `mcap` library: `analyze` must get through millions of
records in seconds. `read_run` walks the chunks itself, slices only the topics it was asked for
and parses each chunk's messages of one topic with ONE `json.loads` call, then turns them into
numpy columns. It stops cleanly at the first truncated record (a file cut by kill -9).

(Over 400 lines on purpose: the chunk walker, its bounds on hostile files and the per-topic column builders
share one state.)
"""

from __future__ import annotations

import json
import mmap
import operator
import os
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

try:  # 2.5-5x faster than json.loads on our messages; the analysis of an hour-long run depends on it
    from orjson import loads as _loads
except ImportError:  # pragma: no cover - orjson is a dependency; json gives the same result, slower
    _loads = json.loads

from tools.recording.fastcols import columns as fast_columns
from tools.recording.fastcols import u64_at as fast_u64_at
from tools.recording.fastcols import walk_chunk as fast_walk_chunk
from tools.recording.format import (
    CHUNK_HEAD,
    EVENT_SCHEMA_NAME,
    MAGIC,
    MAX_CHUNK_BYTES,
    OP_ATTACHMENT,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    U16,
    U32,
    U64,
)


def _string(buf: Any, pos: int) -> tuple[str, int]:
    (n,) = U32.unpack_from(buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _string_map(buf: Any, pos: int) -> tuple[dict[str, str], int]:
    (n,) = U32.unpack_from(buf, pos)
    end = pos + 4 + n
    pos += 4
    out = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out, end


@dataclass
class ChannelInfo:
    id: int
    topic: str
    schema_name: str
    message_encoding: str
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class Table:
    """One topic as columns: `log_time` (ns) plus one numpy array per JSON field."""

    topic: str
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.columns.get("log_time", ()))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def get(self, name: str, default: Any = None) -> Any:
        return self.columns.get(name, default)

    def __contains__(self, name: str) -> bool:
        return name in self.columns


@dataclass
class Attachment:
    name: str
    media_type: str
    data: bytes
    log_time: int = 0


@dataclass
class RunLog:
    """What `read_run` found: header, metadata records, channels, the requested topics as tables."""

    path: str
    library: str = ""
    profile: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    tables: dict[str, Table] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)   # messages per topic (all topics)
    truncated: bool = False    # no footer, or stopped at a truncated/corrupt record
    finished: bool = False     # the footer was reached
    records: int = 0           # message records seen
    stop_reason: str = ""      # why reading stopped early (truncated): "" when the file was read to its end
    attachments: dict[str, Attachment] = field(default_factory=dict)  # by name (the DBC: bsm_hil.dbc)

    def table(self, topic: str) -> Table:
        return self.tables.get(topic) or Table(topic, {"log_time": np.zeros(0, dtype=np.int64)})


DECOMPRESSED_FLOOR = 64 * 1024 * 1024  # the default total cap of a small file: one chunk of the largest size
DECOMPRESSED_RATIO = 64                # ... or this many times the file's size (our recordings: 4-5.3x)


class DecompressionLimit(ValueError):
    """The chunks decompress to more than the reader's total cap: a decompression bomb, refused (not a cut)."""


def decompressed_cap(file_size: int, limit: int | None = None) -> int:
    """The total a file's chunks may decompress to: `limit` when given (analyze --max-decompressed), else the
    larger of DECOMPRESSED_FLOOR and DECOMPRESSED_RATIO x the file's size. Each chunk is also capped alone
    (MAX_CHUNK_BYTES); this bounds their sum, so that 50 chunks of 60 MiB in a 300 kB file are not 3 GB."""
    return limit if limit is not None else max(DECOMPRESSED_FLOOR, DECOMPRESSED_RATIO * file_size)


def parse_size(text: str) -> int:
    """'4G', '512M', '100000000' -> bytes (binary units); ValueError with the reason."""
    t = str(text).strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(t[-1:], 1)
    num = t[:-1] if mult > 1 else t
    try:
        n = int(float(num) * mult)
    except ValueError:
        raise ValueError(f"{text!r}: expected a size in bytes, e.g. 4G, 512M or 100000000") from None
    if n < 1:
        raise ValueError(f"{text!r}: must be at least 1 byte")
    return n


_ZSTD: list[Any] = []


def _zstd() -> Any:
    """One zstd decompression context per process, reused: a new one per chunk cost ~40 % of decompressing it."""
    if not _ZSTD:
        import zstandard

        _ZSTD.append(zstandard.ZstdDecompressor())
    return _ZSTD[0]


def _decompress(compression: str, data: Any, size: int) -> bytes:
    """At most `size` bytes out (the chunk's declared size, already checked against MAX_CHUNK_BYTES)."""
    if compression == "zstd":
        # streamed, never decompress(): that allocates what the frame header declares, whatever max_output_size
        reader = _zstd().stream_reader(bytes(data), read_across_frames=True)
        parts, n = [], 0
        while n <= size:
            part = reader.read(size + 1 - n)
            if not part:
                break
            parts.append(part)
            n += len(part)
        if n > size:
            raise zlib.error(f"a chunk decompresses to more than its declared {size} bytes")
        return b"".join(parts)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=size)
    if compression == "":
        return bytes(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


class _Collector:
    """Per topic: batches of raw JSON bodies, parsed one batch at a time into column arrays."""

    def __init__(self, topic: str, sequence: bool = False) -> None:
        self.topic = topic
        self.sequence: list[np.ndarray] | None = [] if sequence else None  # the MCAP messages' sequence field
        self.log_time: list[np.ndarray] = []
        self.cols: dict[str, list[np.ndarray]] = {}
        self.n = 0

    def add(self, log_time: np.ndarray, buf: bytes, starts: np.ndarray, ends: np.ndarray,
            sequence: np.ndarray | None = None) -> None:
        """The messages buf[starts[i]:ends[i]]: read by the compiled walker when they are in our writer's exact
        form (fastcols: the same columns), else parsed the generic way."""
        columns = fast_columns(buf, starts, ends)
        if columns is None:
            rows = _loads(b"[" + b",".join([buf[a:b] for a, b in zip(starts.tolist(), ends.tolist(), strict=True)])
                          + b"]")
            columns = _generic_columns(rows) if rows else {}
            n = len(rows)
        else:
            n = len(starts)
        self.log_time.append(log_time)
        if self.sequence is not None and sequence is not None:
            self.sequence.append(sequence)
        nprev = self.n
        self.n += n
        if not n:
            return
        for k, col_values in columns.items():
            col = self.cols.get(k)
            if col is None:
                col = self.cols[k] = [_missing(nprev)] if nprev else []
            col.append(col_values)
        for k, col in self.cols.items():
            if k not in columns:
                col.append(_missing(n))

    def table(self) -> Table:
        cols = {"log_time": np.concatenate(self.log_time) if self.log_time else np.zeros(0, np.int64)}
        for k, parts in self.cols.items():
            cols[k] = _concat(parts)
        if self.sequence is not None:
            cols["sequence"] = np.concatenate(self.sequence) if self.sequence else np.zeros(0, np.int64)
            return events_table(Table(self.topic, cols))
        return Table(self.topic, cols)


def _generic_columns(rows: list[Any]) -> dict[str, np.ndarray]:
    """Columns of parsed messages (orjson rows), whatever their writer."""
    keys = tuple(rows[0])
    if tuple(rows[-1]) == keys and len(set(map(len, rows))) == 1:  # one layout (our writers)
        values = [tuple(r.values()) for r in rows]
        if _all_numbers(values[0]):
            try:
                block = np.array(values, dtype=float)  # null -> NaN
                columns = {k: block[:, i] for i, k in enumerate(keys)}
            except (TypeError, ValueError):
                columns = dict(zip(keys, map(_array, zip(*values, strict=True)), strict=True))
        else:
            columns = dict(zip(keys, map(_array, zip(*values, strict=True)), strict=True))
    else:  # heterogeneous rows (a foreign writer): field by field
        names = dict.fromkeys(k for r in rows for k in r)
        columns = {k: _array(tuple(r.get(k) for r in rows)) for k in names}
    return columns


def events_table(t: Table) -> Table:
    """/events written as foxglove.Log (timestamp, level, message, name "SOURCE/KIND"; the sender's sequence
    number in the MCAP sequence field) as the columns the analysis reads: seq, t, source, kind, text (+ level)."""
    n = len(t)
    if "message" not in t:
        return t
    names = [str(x) if isinstance(x, str) else "" for x in t["name"]] if "name" in t else [""] * n
    source, kind = zip(*[(a.partition("/")[0], a.partition("/")[2]) for a in names], strict=True) if n else ((), ())
    stamps = t.get("timestamp")
    tt = np.array([(ts.get("sec", 0) or 0) + (ts.get("nsec", 0) or 0) / 1e9 if isinstance(ts, dict) else np.nan
                   for ts in (stamps if stamps is not None else [None] * n)], dtype=float)
    obj = lambda v: np.array(list(v), dtype=object)  # noqa: E731
    cols = {"log_time": t["log_time"], "seq": t["sequence"].astype(np.int64), "t": tt, "source": obj(source),
            "kind": obj(kind), "text": obj(str(x) for x in t["message"])}
    if "level" in t:
        cols["level"] = t["level"]
    return Table(t.topic, cols)


def _all_numbers(row: tuple) -> bool:
    return all(type(v) in (int, float) or v is None for v in row)


def _missing(n: int) -> np.ndarray:
    return np.full(n, np.nan)


def _array(values: tuple) -> np.ndarray:
    """A column: float/int/bool as numbers (None -> NaN), lists as a padded 2-D uint array, else objects."""
    v0 = values[0]
    if isinstance(v0, bool):
        return np.array(values, dtype=bool)
    if isinstance(v0, int):
        try:
            return np.array(values, dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            return np.array([np.nan if v is None else v for v in values], dtype=float)
    if isinstance(v0, float) or v0 is None:
        try:
            return np.array(values, dtype=float)
        except (TypeError, ValueError):
            return np.array([np.nan if v is None else v for v in values], dtype=float)
    if isinstance(v0, list):
        width = max(map(len, values))
        if all(len(v) == width for v in values):
            return np.array(values, dtype=np.uint8).reshape(len(values), width)
        out = np.zeros((len(values), width), dtype=np.uint8)
        for i, v in enumerate(values):
            out[i, :len(v)] = v
        return out
    return np.array(values, dtype=object)


_NDIM, _DTYPE = operator.attrgetter("ndim"), operator.attrgetter("dtype")


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    if len(parts) == 1:
        return parts[0]
    if 2 in set(map(_NDIM, parts)):
        width = max(p.shape[1] if p.ndim == 2 else 0 for p in parts)
        parts = [p if p.ndim == 2 and p.shape[1] == width else _pad2(p, width) for p in parts]
        return np.concatenate(parts)
    kinds = {d.kind for d in set(map(_DTYPE, parts))}
    if len(kinds) > 1 and "O" not in kinds:
        return np.concatenate([p.astype(float) for p in parts])
    return np.concatenate(parts)


def _pad2(p: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((len(p), width), dtype=np.uint8)
    if p.ndim == 2:
        out[:, :p.shape[1]] = p
    return out


def _gather_u64(arr: np.ndarray, offs: np.ndarray) -> np.ndarray:
    got = fast_u64_at(arr, offs)  # compiled: ~10x cheaper; None without it or with an offset out of arr
    if got is not None:
        return got
    return np.ascontiguousarray(arr[offs[:, None] + np.arange(8)]).view("<u8").ravel()


class _Walker:
    """Top-level records of an MCAP file (chunks opened), stopping at the first truncated record.

    A chunk is followed by one MessageIndex record per channel (offsets of its messages inside the
    chunk): with them the messages are located with numpy and only the gaps between them (schema and
    channel records) are walked in Python; without them (a cut file) the chunk is walked record by record."""

    def __init__(self, path: str | Path, log: RunLog, wanted: set[str] | None, cap: int | None = None,
                 span: tuple[int, int | None] = (0, None), chunks_before: int = 0,
                 decompressed_before: int = 0) -> None:
        self.log = log
        self.cap_arg = cap              # total decompressed bytes allowed (None: decompressed_cap's default)
        self.cap = 0
        self.decompressed = decompressed_before  # declared uncompressed sizes of the chunks so far
        self.chunks = chunks_before
        self.wanted = wanted
        self.collectors: dict[int, _Collector] = {}
        self.schemas: dict[int, str] = {}
        self.channel_counts: dict[int, int] = {}
        self.path = path
        # the top-level records from span[0] (a record's start; 0: the file's) up to span[1] (a chunk's start;
        # None: the file's end), for tools.recording.parallel: the whole file is read when span is (0, None)
        self.span = span
        self.defined_in_chunk = 0       # schema/channel records inside chunks (foreign writers)
        self._in_chunk = False
        # a chunk, and its MessageIndex records as read: (channel id, its (log time, offset) u64 pairs' bytes)
        self._pending: tuple[bytes, list[tuple[int, bytes]]] | None = None

    def run(self, tables: bool = True) -> None:
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < len(MAGIC):
                self.log.truncated = True
                self.log.stop_reason = f"{size} bytes, shorter than the MCAP magic"
                return
            self.cap = decompressed_cap(size, self.cap_arg)
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                self._top(mm, size)
                self._flush()
            finally:
                mm.close()
        for cid, n in self.channel_counts.items():
            ch = self.log.channels.get(cid)
            topic = ch.topic if ch else f"<channel {cid}>"
            self.log.counts[topic] = self.log.counts.get(topic, 0) + n
        if tables:
            for c in self.collectors.values():
                self.log.tables[c.topic] = c.table()

    def _damaged(self, pos: int, e: Exception) -> None:
        if isinstance(e, DecompressionLimit) or (isinstance(e, ValueError) and "unsupported" in str(e)):
            raise e
        self._pending = None
        self.log.truncated = True  # a corrupt record: keep what came before
        self.log.stop_reason = f"a damaged record at byte {pos} ({' '.join(str(e).split())[:120]})"

    def _top(self, mm: mmap.mmap, size: int) -> None:
        pos, stop = self.span
        if pos == 0:
            if mm[:8] != MAGIC:
                raise ValueError(f"{self.path}: not an MCAP file (bad magic)")
            pos = 8
        while True:
            if stop is not None and pos >= stop:  # the next span's first chunk: as the whole file's walk meets it
                try:
                    self._flush()
                except (ValueError, struct.error, zlib.error) as e:
                    self._damaged(pos, e)
                return
            if pos + 9 > size:
                self.log.truncated = True
                self.log.stop_reason = f"cut at byte {pos} (no footer)"
                return
            op = mm[pos]
            (ln,) = U64.unpack_from(mm, pos + 1)
            body, end = pos + 9, pos + 9 + ln
            if end > size:
                self.log.truncated = True
                self.log.stop_reason = f"the record at byte {pos} is cut ({ln} bytes declared, {size - body} left)"
                return
            try:
                if op == OP_MESSAGE_INDEX:
                    if self._pending is not None:
                        (cid,) = U16.unpack_from(mm, body)
                        (nbytes,) = U32.unpack_from(mm, body + 2)
                        # a copy (bytes slice), never a view: no buffer export may outlive mm.close()
                        raw = mm[body + 6:body + 6 + (nbytes // 16) * 16]
                        if len(raw) % 16:  # cut by the file's end: numpy's error, here, names this record
                            np.frombuffer(raw, dtype="<u8").reshape(-1, 2)
                        self._pending[1].append((cid, raw))
                    pos = end
                    continue
                self._flush()
                if op == OP_CHUNK:
                    self._pending = (self._chunk(mm, body), [])
                elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                    self._records(bytes(mm[pos:end]))
                elif op == OP_HEADER:
                    self.log.profile, p = _string(mm, body)
                    self.log.library, _ = _string(mm, p)
                elif op == OP_METADATA:
                    name, p = _string(mm, body)
                    self.log.metadata[name], _ = _string_map(mm, p)
                elif op == OP_ATTACHMENT:
                    (log_time,) = U64.unpack_from(mm, body)
                    name, p = _string(mm, body + 16)
                    media, p = _string(mm, p)
                    (n,) = U64.unpack_from(mm, p)
                    if p + 8 + n > end:
                        raise ValueError("an attachment longer than its record")
                    self.log.attachments[name] = Attachment(name, media, bytes(mm[p + 8:p + 8 + n]), log_time)
                elif op in (OP_DATA_END, OP_FOOTER):
                    self.log.finished = True  # the summary section follows: nothing new in it
                    return
            except (ValueError, struct.error, zlib.error) as e:
                self._damaged(pos, e)
                return
            pos = end

    def _chunk(self, mm: mmap.mmap, body: int) -> bytes:
        _, _, usize, crc = CHUNK_HEAD.unpack_from(mm, body)
        if usize > MAX_CHUNK_BYTES:  # before anything is decompressed: a declared size is a hostile allocation
            raise zlib.error(f"a chunk declares {usize} bytes uncompressed, over the reader's limit of "
                             f"{MAX_CHUNK_BYTES} (tools.recording.format.MAX_CHUNK_BYTES)")
        self.chunks += 1
        self.decompressed += usize
        if self.decompressed > self.cap:  # the sum, before this chunk is decompressed
            why = ("--max-decompressed" if self.cap_arg is not None else
                   f"{DECOMPRESSED_RATIO}x the file's size, at least {DECOMPRESSED_FLOOR >> 20} MiB")
            raise DecompressionLimit(
                f"chunk {self.chunks} (at byte {body - 9}) would bring what the chunks decompress to "
                f"{self.decompressed} bytes, over the cap of {self.cap} ({why}): a decompression bomb? Raise the cap "
                "with --max-decompressed SIZE if the file is genuine")
        compression, p = _string(mm, body + CHUNK_HEAD.size)
        (n,) = U64.unpack_from(mm, p)
        try:  # a copy of the compressed bytes (no view of mm survives an exception)
            data = _decompress(compression, mm[p + 8:p + 8 + n], usize)
        except ValueError:
            raise
        except Exception as e:  # noqa: BLE001 - zstandard.ZstdError, lz4's RuntimeError: a damaged chunk
            raise zlib.error(f"chunk does not decompress ({type(e).__name__}: {e})") from None
        if crc and zlib.crc32(data) != crc:
            raise zlib.error("chunk CRC mismatch")
        return data

    def _flush(self) -> None:
        if self._pending is not None:
            data, index = self._pending
            self._pending = None
            self._in_chunk = True
            try:
                self._records(data, index)
            finally:
                self._in_chunk = False

    def _walk(self, buf: bytes, pos: int, stop: int, offs: list[int] | None) -> None:
        """Records in buf[pos:stop]: schemas and channels are registered, message offsets collected."""
        unpack = U64.unpack_from
        while pos + 9 <= stop:
            op = buf[pos]
            (ln,) = unpack(buf, pos + 1)
            if op == OP_MESSAGE:
                if offs is not None:
                    offs.append(pos)
            elif op == OP_SCHEMA:
                (sid,) = U16.unpack_from(buf, pos + 9)
                self.schemas[sid], _ = _string(buf, pos + 11)
                self.defined_in_chunk += self._in_chunk
            elif op == OP_CHANNEL:
                self._channel(buf, pos + 9)
                self.defined_in_chunk += self._in_chunk
            pos += 9 + ln

    def _records(self, buf: bytes, index: list[tuple[int, bytes]] | None = None) -> None:
        if self._walked(buf, index):
            return
        arr = np.frombuffer(buf, dtype=np.uint8)
        o = None
        if index:
            o = np.sort(np.concatenate([np.frombuffer(raw, dtype="<u8").reshape(-1, 2)[:, 1].astype(np.int64)
                                        for _, raw in index]))
            if len(o) and (o[-1] + 31 > len(buf) or np.any(arr[o] != OP_MESSAGE)):
                o = None  # an index that does not fit this chunk: walk it instead
        if o is not None:
            ends = o + 9 + _gather_u64(arr, o + 1).astype(np.int64)
            starts = np.concatenate([[0], ends])
            stops = np.concatenate([o, [len(buf)]])
            for a, b in zip(starts[stops > starts].tolist(), stops[stops > starts].tolist(), strict=True):
                self._walk(buf, a, b, None)
        else:
            offs: list[int] = []
            self._walk(buf, 0, len(buf), offs)
            o = np.array(offs, dtype=np.int64)
        if len(o) == 0:
            return
        chan = arr[o + 9].astype(np.int64) | (arr[o + 10].astype(np.int64) << 8)
        self.log.records += len(o)
        ids, counts = np.unique(chan, return_counts=True)
        for cid, cnt in zip(ids.tolist(), counts.tolist(), strict=True):
            col = self._collector(cid, cnt)
            if col is None:
                continue
            sel = o[chan == cid] if len(ids) > 1 else o
            lengths = _gather_u64(arr, sel + 1).astype(np.int64)
            seq = None
            if col.sequence is not None:
                seq = np.ascontiguousarray(arr[(sel + 11)[:, None] + np.arange(4)]).view("<u4").ravel().astype(np.int64)
            col.add(_gather_u64(arr, sel + 15).astype(np.int64), buf, sel + 31, sel + 9 + lengths, seq)

    def _collector(self, cid: int, count: int) -> _Collector | None:
        """Counts a chunk's `count` messages of channel `cid`; its collector, or None when it is not wanted."""
        self.channel_counts[cid] = self.channel_counts.get(cid, 0) + count
        col = self.collectors.get(cid)
        if col is None:
            ch = self.log.channels.get(cid)
            if ch is None or (self.wanted is not None and ch.topic not in self.wanted):
                return None
            col = self.collectors[cid] = _Collector(ch.topic, ch.schema_name == EVENT_SCHEMA_NAME)
        return col

    def _walked(self, buf: bytes, index: list[tuple[int, bytes]] | None) -> bool:
        """The chunk's messages found by the compiled walker (fastcols.walk_chunk: what the numpy path below finds,
        ~20 numpy calls a chunk fewer); False when it declines the chunk (then the path below reads it)."""
        pairs = b"".join([raw for _, raw in index]) if index else b""
        got = fast_walk_chunk(buf, pairs) if not index or pairs else None
        if got is None:
            return False
        ids, counts, off, end, log_time, seq = got
        self.log.records += len(off)
        hi = 0
        for cid, cnt in zip(ids, counts, strict=True):
            lo, hi = hi, hi + cnt
            col = self._collector(cid, cnt)
            if col is None:
                continue
            col.add(log_time[lo:hi], buf, off[lo:hi] + 31, end[lo:hi], None if col.sequence is None else seq[lo:hi])
        return True

    def _channel(self, buf: Any, pos: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, pos)
        topic, p = _string(buf, pos + 4)
        enc, p = _string(buf, p)
        meta, _ = _string_map(buf, p)
        self.log.channels[cid] = ChannelInfo(cid, topic, self.schemas.get(sid, ""), enc, meta)


def read_run(path: str | Path, topics: Iterable[str] | None = None, max_decompressed: int | None = None) -> RunLog:
    """Read an MCAP file into columns, only `topics` (all when None). Never raises for a truncated file:
    `truncated` is set and everything up to the last complete record is returned. Raises DecompressionLimit when
    the chunks would decompress to more than decompressed_cap(file size, max_decompressed) in all."""
    log = RunLog(str(path))
    _Walker(path, log, None if topics is None else set(topics), max_decompressed).run()
    return log

