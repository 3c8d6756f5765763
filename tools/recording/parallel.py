"""An MCAP run's chunks read by several processes at once: `analyze` of an hour (~30 M records, ~2 GB) on the
two cores.

Why this way: decompressing a chunk and parsing its messages is independent of every other chunk, and it is
nearly all of the reading time. A walk over the top-level record headers (no chunk opened; ~0.3 s for an hour)
finds the chunks and cuts the file into one contiguous span of whole chunks per process, at about equal bytes.
Each span is read by tools.recording.reader's own walker, given what a walk of the whole file would know when
it reached the span's first chunk (the schemas and channels declared before it, the chunks and decompressed
bytes before it, for the decompression cap's count), so it does exactly what the serial walk does there. The
first span is read in this process, the others in forked children (tools.sim.forked) that send their columns
back as numpy arrays; the spans are then merged in file order: a damaged record in a span ends the read there,
as it does serially, and later spans are dropped. The result equals read_run's (tests/test_reader_parallel.py).

Falls back to one process (read_run itself): a small file (below PARALLEL_MIN_BYTES, where fork and transfer
cost more than they save), one CPU, no fork, a file that does not start with the MCAP magic, or a writer that
declares schemas or channels inside chunks (a span could not know them): that file is then read again serially.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tools.recording.format import CHUNK_HEAD, MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_SCHEMA, U64
from tools.recording.reader import (
    ChannelInfo,
    RunLog,
    _Collector,
    _missing,
    _Walker,
    read_run,
)

PARALLEL_MIN_BYTES = 64 << 20  # ~2 min of README command 1's recording
MAX_SPANS = 8


@dataclass
class Span:
    """What the whole file's walk knows when it reaches `start` (a chunk's first byte; 0: the file's start)."""

    start: int
    stop: int | None = None  # the next span's start; None: to the end of the file
    chunks_before: int = 0
    decompressed_before: int = 0
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)


def plan(path: str | Path, parts: int) -> list[Span] | None:
    """Up to `parts` spans of whole chunks at about equal bytes, or None: read the file in one process."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if parts < 2 or size < PARALLEL_MIN_BYTES:
            return None
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            return _plan(path, mm, size, parts)
        except (ValueError, struct.error, UnicodeDecodeError):
            return None  # a damaged declaration: the serial walk says where
        finally:
            mm.close()


def _plan(path: str | Path, mm: mmap.mmap, size: int, parts: int) -> list[Span] | None:
    if mm[:8] != MAGIC:
        return None
    decl = _Walker(path, RunLog(str(path)), None)  # parses the schema and channel records it is given
    spans = [Span(0)]
    targets = [size * i // parts for i in range(1, parts)]
    pos, chunks, decompressed = 8, 0, 0
    while pos + 9 <= size:
        op = mm[pos]
        (ln,) = U64.unpack_from(mm, pos + 1)
        end = pos + 9 + ln
        if end > size:
            break
        if op == OP_CHUNK:
            if targets and pos >= targets[0]:
                spans[-1].stop = pos
                spans.append(Span(pos, None, chunks, decompressed, dict(decl.schemas), dict(decl.log.channels)))
                while targets and pos >= targets[0]:
                    targets.pop(0)
            chunks += 1
            decompressed += CHUNK_HEAD.unpack_from(mm, pos + 9)[2]
        elif op in (OP_SCHEMA, OP_CHANNEL):
            decl._records(bytes(mm[pos:end]))
        elif op in (OP_DATA_END, OP_FOOTER):
            break
        pos = end
    return spans if len(spans) > 1 else None


@dataclass
class _Part:
    """One span's read: the walker's findings and, per channel id, its collector's batches."""

    log: RunLog
    channel_counts: dict[int, int]
    defined_in_chunk: int
    collectors: dict[int, tuple[str, bool, int, list, list | None, dict[str, list]]]
    error: ValueError | None = None  # DecompressionLimit, an unsupported compression: raised if the read gets there


def _compact(parts: list[np.ndarray]) -> list[np.ndarray]:
    """Runs of batches with one dtype and width joined (what np.concatenate would make of them anyway): a few
    arrays per column to send back instead of one per chunk."""
    out: list[np.ndarray] = []
    run: list[np.ndarray] = []
    for p in parts:
        if run and (p.dtype != run[0].dtype or p.shape[1:] != run[0].shape[1:]):
            out.append(run[0] if len(run) == 1 else np.concatenate(run))
            run = []
        run.append(p)
    if run:
        out.append(run[0] if len(run) == 1 else np.concatenate(run))
    return out


@dataclass(frozen=True)
class _Slot:
    """Where one array lies in the shared file."""

    offset: int
    dtype: str
    shape: tuple[int, ...]


def _arrays(part: _Part, fn: Any) -> None:
    """Every column batch of the part replaced in place by fn(batch)."""
    for cid, (topic, seq, n, log_time, sequence, cols) in part.collectors.items():
        part.collectors[cid] = (topic, seq, n, [fn(a) for a in log_time],
                                None if sequence is None else [fn(a) for a in sequence],
                                {k: [fn(a) for a in v] for k, v in cols.items()})


def _to_shared(part: _Part, fd: int) -> _Part:
    """In the child: the numeric batches written into the shared file, each replaced by its _Slot."""
    pos = [0]

    def put(a: np.ndarray) -> Any:
        if a.dtype.hasobject:
            return a  # pickled with the rest (strings: the few event texts)
        a = np.ascontiguousarray(a)
        off = (pos[0] + 63) & ~63
        view = memoryview(a.reshape(-1).view(np.uint8))
        done = 0
        while done < a.nbytes:  # pwrite may write less than asked
            done += os.pwrite(fd, view[done:], off + done)
        pos[0] = off + a.nbytes
        return _Slot(off, a.dtype.str, a.shape)

    _arrays(part, put)
    return part


def _from_shared(part: _Part, fd: int) -> _Part:
    """Here: the _Slots as arrays on a copy-on-write mapping of the shared file (writable, copied only where
    written; the mapping lives as long as an array on it)."""
    size = os.fstat(fd).st_size
    mm = mmap.mmap(fd, size, flags=mmap.MAP_PRIVATE, prot=mmap.PROT_READ | mmap.PROT_WRITE) if size else None

    def get(a: Any) -> Any:
        if not isinstance(a, _Slot):
            return a
        dt = np.dtype(a.dtype)
        count = int(np.prod(a.shape))
        if mm is None or not count:
            return np.zeros(a.shape, dt)
        return np.frombuffer(mm, dt, count, a.offset).reshape(a.shape)

    _arrays(part, get)
    return part


def _shared_file() -> Any:
    """An unnamed file in shared memory (None: none here; the child's columns are then pickled)."""
    import tempfile

    try:
        return tempfile.TemporaryFile(dir="/dev/shm") if os.path.isdir("/dev/shm") else None
    except OSError:
        return None


def read_span_shared(path: str | Path, wanted: set[str] | None, cap: int | None, span: Span, fd: int) -> _Part:
    """read_span in a child, its numeric columns sent through the shared file `fd`."""
    return _to_shared(read_span(path, wanted, cap, span, True), fd)


def read_span(path: str | Path, wanted: set[str] | None, cap: int | None, span: Span, compact: bool) -> _Part:
    log = RunLog(str(path))
    log.channels = dict(span.channels)
    w = _Walker(path, log, wanted, cap, (span.start, span.stop), span.chunks_before, span.decompressed_before)
    w.schemas = dict(span.schemas)
    error = None
    try:
        w.run(tables=False)
    except ValueError as e:  # DecompressionLimit or an unsupported compression (the serial read raises it too)
        error = e
    pack = _compact if compact else list
    cols = {cid: (c.topic, c.sequence is not None, c.n, pack(c.log_time),
                  None if c.sequence is None else pack(c.sequence), {k: pack(v) for k, v in c.cols.items()})
            for cid, c in w.collectors.items()}
    return _Part(log, w.channel_counts, w.defined_in_chunk, cols, error)


def _merge(path: str | Path, parts: list[_Part]) -> RunLog | None:
    """The spans' reads in file order as one RunLog, or None when a span could not know a declaration."""
    if any(p.defined_in_chunk for p in parts):
        return None
    log = RunLog(str(path))
    counts: dict[int, int] = {}
    merged: dict[int, _Collector] = {}
    for p in parts:
        if p.error is not None:
            raise p.error
        pl = p.log
        if p is parts[0]:
            log.library, log.profile = pl.library, pl.profile
        log.metadata.update(pl.metadata)
        log.channels.update(pl.channels)
        log.attachments.update(pl.attachments)
        log.records += pl.records
        for cid, n in p.channel_counts.items():
            counts[cid] = counts.get(cid, 0) + n
        for cid, (topic, seq, n, log_time, sequence, cols) in p.collectors.items():
            c = merged.get(cid)
            if c is None:
                c = merged[cid] = _Collector(topic, seq)
            for k, batches in cols.items():
                col = c.cols.get(k)
                if col is None:
                    col = c.cols[k] = [_missing(c.n)] if c.n else []
                col.extend(batches)
            for k, col in c.cols.items():
                if k not in cols:
                    col.append(_missing(n))
            c.log_time.extend(log_time)
            if c.sequence is not None and sequence is not None:
                c.sequence.extend(sequence)
            c.n += n
        log.finished = pl.finished
        if pl.truncated:  # a cut or damaged record ends the read there, as it does serially
            log.truncated, log.stop_reason = True, pl.stop_reason
            break
    for cid, n in counts.items():
        ch = log.channels.get(cid)
        topic = ch.topic if ch else f"<channel {cid}>"
        log.counts[topic] = log.counts.get(topic, 0) + n
    for c in merged.values():
        log.tables[c.topic] = c.table()
    return log


def read_run_parallel(path: str | Path, topics: Iterable[str] | None = None, max_decompressed: int | None = None,
                      processes: int | None = None) -> RunLog:
    """tools.recording.reader.read_run with the chunks read by `processes` processes (default: the CPUs this
    process may run on, at most MAX_SPANS); the same RunLog, or the same error."""
    from tools.sim.forked import Forked, parallel_ok

    wanted = None if topics is None else set(topics)
    if processes is None:
        processes = min(MAX_SPANS, len(os.sched_getaffinity(0))) if parallel_ok() else 1
    spans = plan(path, processes) if processes > 1 else None
    if spans is None:
        return read_run(path, wanted, max_decompressed)
    files = [_shared_file() for _ in spans[1:]]
    children = [Forked(read_span, path, wanted, max_decompressed, s, True) if f is None else
                Forked(read_span_shared, path, wanted, max_decompressed, s, f.fileno())
                for s, f in zip(spans[1:], files, strict=True)]
    try:
        parts = [read_span(path, wanted, max_decompressed, spans[0], False)]
        for c, f in zip(children, files, strict=True):
            parts.append(c.result() if f is None else _from_shared(c.result(), f.fileno()))
    finally:
        for c in children:
            c.stop()
        for f in files:
            if f is not None:
                f.close()  # the mappings stay valid; the memory goes with the last array on them
    log = _merge(path, parts)
    return read_run(path, wanted, max_decompressed) if log is None else log

