"""The crash-tolerant MCAP writer of a run (McapSink) and the frame topics written through it (FrameTopics)."""

from __future__ import annotations

import errno
import json
import os
import struct
import tempfile
import zlib
from pathlib import Path
from typing import Any

from tools.recording.decoder import FrameDecoder
from tools.recording.format import (
    CHUNK_SIZE,
    MAGIC,
    MESSAGE_ENCODING,
    MSG_HEAD,
    OP_ATTACHMENT,
    OP_ATTACHMENT_INDEX,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    OPLEN,
    PROFILE,
    RAW_SCHEMA,
    SCHEMA_ENCODING,
    TOPIC_RAW,
    U16,
    U32,
    U64,
    channel_metadata,
    json_safe,
    len_to_dlc,
    pack_record,
    pack_str,
    pack_str_map,
    raw_frame_json,
)

ZSTD_LEVEL = 1


class UnbufferedFile:
    """A write-only file with no user-space buffer: a chunk is on disk (page cache) once written, so
    a process killed with SIGKILL leaves a file readable up to its last complete chunk."""

    def __init__(self, path: str | Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.pos += n
        return len(data)

    def tell(self) -> int:
        return self.pos

    def truncate(self, pos: int) -> None:
        """Cut the file back to `pos` (a record that did not fit leaves no partial bytes)."""
        os.ftruncate(self.fd, pos)
        os.lseek(self.fd, pos, os.SEEK_SET)
        self.pos = pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1



class McapSink:
    """An MCAP writer with the run conventions, written for speed on the recorder's hot path.

    Why not mcap.Writer: its add_message is pure Python with ~10 calls per message (~4 us); a run at
    10 kHz writes ~75k messages/s. Here a message is one struct.pack and two list appends; a chunk
    (zstd, CHUNK_SIZE uncompressed) is built with one join and followed by its MessageIndex records,
    and finish() writes the summary (schemas, channels, statistics, chunk and metadata indexes,
    summary offsets, footer CRC) as the MCAP spec has it. Files are checked with the mcap library's
    readers (tests). Schema and channel records go to the top level as they are registered, so a
    cut file still declares its channels. `log_time` never decreases (clamped to the last written,
    counted in `clamped`); the header's `library` is set."""

    def __init__(self, path: str | Path, library: str, chunk_size: int = CHUNK_SIZE,
                 compression: str = "zstd", reserve_bytes: int = 0) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"unknown compression {compression!r}")
        self.path = Path(path)
        self._file = UnbufferedFile(self.path)
        self._compression = "" if compression == "none" else compression
        self._chunk_size = chunk_size
        self._topics: dict[str, int] = {}
        self._schemas: list[bytes] = []      # records, for the summary
        self._channels: list[bytes] = []
        self._chunk: list[bytes] = []
        self._chunk_bytes = 0
        self._index: dict[int, list[int]] = {}   # channel -> flat [log_time, offset, ...] in the open chunk
        self._chunk_start = self._chunk_end = 0
        # ChunkIndex records wait for the summary in an anonymous temporary file, not in memory: one per chunk
        # (~170 B) would grow the recorder by ~0.8 MB per 10 min at 1 kHz (measured); unlinked, so even a kill
        # leaves nothing behind
        self._chunk_indexes = tempfile.TemporaryFile(prefix="bsm-hil-chunk-index-")
        self._metadata_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._first_time: int | None = None
        self.last_log_time = 0
        self.clamped = 0
        self.messages = 0
        self.chunks = 0
        self.finished = False
        self.summary_written = False
        self._zstd = None
        # a failed write (disk full: ENOSPC, EDQUOT; a file-size limit: EFBIG) ends the writing, not the
        # process: the file is cut back to its last complete record (readable, `bsm-hil recover` finishes it),
        # every later message is counted in `lost` and dropped
        self.error: OSError | None = None
        self.lost = 0
        # `reserve_bytes`: the space this file leaves free on its file system (bsm-hil run: the controller's and the
        # emulator's logs and the report, written after the recording). Checked before each chunk is written (one
        # statvfs per chunk); a chunk that would eat into it ends the writing as a full disk does (ENOSPC), so the
        # summary and the other logs still fit
        self.reserve_bytes = reserve_bytes
        self.reserve_hit = False
        self._kept_end = 0   # log time of the last message in a written chunk (the statistics' end time)
        self._file.write(MAGIC)
        self._file.write(pack_record(OP_HEADER, pack_str(PROFILE) + pack_str(library)))

    def _emit(self, *parts: bytes, after_error: bool = False) -> bool:
        """Write whole records, or nothing: on an OSError the file is cut back and `error` set. Once the writing has
        ended on an error only the closing records are still tried (`after_error`: metadata, summary, footer)."""
        if self.error is not None and not after_error:
            return False
        start = self._file.tell()
        try:
            for part in parts:
                self._file.write(part)
        except OSError as e:
            self.error = self.error or e
            try:
                self._file.truncate(start)
            except OSError:
                pass
            return False
        return True

    @property
    def kept(self) -> int:
        """Messages in the file (in complete chunks once finished)."""
        return self.messages - self.lost

    def channel(self, topic: str, schema: dict[str, Any], metadata: dict[str, str] | None = None) -> int:
        """The channel id of `topic`, registering it (and its schema) the first time."""
        cid = self._topics.get(topic)
        if cid is None:
            sid = len(self._schemas) + 1
            data = json.dumps(schema, separators=(",", ":")).encode()
            rec = pack_record(OP_SCHEMA, U16.pack(sid) + pack_str(schema.get("title", topic))
                              + pack_str(SCHEMA_ENCODING) + U32.pack(len(data)) + data)
            self._schemas.append(rec)
            self._emit(rec)
            cid = len(self._channels) + 1
            rec = pack_record(OP_CHANNEL, struct.pack("<HH", cid, sid) + pack_str(topic) + pack_str(MESSAGE_ENCODING)
                          + pack_str_map(metadata or {}))
            self._channels.append(rec)
            self._emit(rec)
            self._topics[topic] = cid
            self._counts[cid] = 0
        return cid

    def write(self, channel_id: int, log_time: int, data: bytes, publish_time: int | None = None,
              sequence: int = 0) -> None:
        """One message: a struct.pack and three list operations (the hot path: ~8k-12k calls a second in a run;
        the per-channel counts are added when the chunk is written)."""
        if self.error is not None:
            self.messages += 1
            self.lost += 1
            return
        if log_time < self.last_log_time:
            log_time = self.last_log_time
            self.clamped += 1
        else:
            self.last_log_time = log_time
        chunk = self._chunk
        if not chunk:
            self._chunk_start = log_time
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        size = self._chunk_bytes
        idx += (log_time, size)
        chunk += (MSG_HEAD.pack(OP_MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF, log_time,
                                log_time if publish_time is None else publish_time), data)
        size += 31 + len(data)
        self._chunk_bytes = size
        self._chunk_end = log_time
        self.messages += 1
        if size >= self._chunk_size:
            self._close_chunk()

    def write_same(self, log_time: int, publish_time: int, messages: tuple[tuple[int, bytes, int], ...]) -> None:
        """Messages (channel id, data, sequence) that share one log and publish time, as consecutive write() calls
        would write them (the same records, index entries and chunk boundaries), with one call: a controller
        tick is three messages, a decoded frame two, and a message's own write() was a third of its price."""
        if self.error is not None:
            self.messages += len(messages)
            self.lost += len(messages)
            return
        if log_time < self.last_log_time:
            log_time = self.last_log_time
            self.clamped += len(messages)
        else:
            self.last_log_time = log_time
        chunk = self._chunk
        index = self._index
        pack = MSG_HEAD.pack
        for i, (channel_id, data, sequence) in enumerate(messages):
            if self.error is not None:  # the chunk just closed met a full disk: the rest is lost, as write() counts
                self.messages += len(messages) - i
                self.lost += len(messages) - i
                return
            if not chunk:
                self._chunk_start = log_time
            idx = index.get(channel_id)
            if idx is None:
                idx = index[channel_id] = []
            size = self._chunk_bytes
            idx += (log_time, size)
            chunk += (pack(OP_MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time),
                      data)
            self._chunk_bytes = size + 31 + len(data)
            self._chunk_end = log_time
            self.messages += 1
            if self._chunk_bytes >= self._chunk_size:
                self._close_chunk()  # (a new list and index: picked up again below)
                chunk = self._chunk
                index = self._index

    def _close_chunk(self) -> None:
        if not self._chunk:
            return
        data = b"".join(self._chunk)
        if self._compression == "zstd":
            if self._zstd is None:
                import zstandard

                # level 1, one compressor for the file: measured on a run's 256 kB chunks 0.84 ms a chunk at a
                # ratio of 5.4, against 1.9 ms and 4.9 for a new default (level 3) compressor per chunk
                self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            packed = self._zstd.compress(data)
        elif self._compression == "lz4":
            import lz4.frame

            packed = lz4.frame.compress(data)
        else:
            packed = data
        start_offset = self._file.tell()
        body = (struct.pack("<QQQI", self._chunk_start, self._chunk_end, len(data), zlib.crc32(data))
                + pack_str(self._compression) + U64.pack(len(packed)))
        head = OPLEN.pack(OP_CHUNK, len(body) + len(packed)) + body
        chunk_length = len(head) + len(packed)
        index_start = start_offset + chunk_length
        offsets = []
        parts = []
        pos = index_start
        for cid, flat in self._index.items():
            pairs = struct.pack(f"<{len(flat)}Q", *flat)  # (not numpy: its import was ~0.2 s of the writer's start)
            rec = pack_record(OP_MESSAGE_INDEX, U16.pack(cid) + U32.pack(len(pairs)) + pairs)
            offsets.append(U16.pack(cid) + U64.pack(pos))
            parts.append(rec)
            pos += len(rec)
        if self._would_eat_reserve(chunk_length + pos - index_start) or not self._emit(head, packed, b"".join(parts)):
            for flat in self._index.values():  # the statistics count what the file holds
                self.lost += len(flat) // 2
            self._chunk = []
            self._index = {}
            self._chunk_bytes = 0
            return
        self._kept_end = self._chunk_end
        for cid, flat in self._index.items():
            self._counts[cid] += len(flat) // 2
        if self._first_time is None:
            self._first_time = self._chunk_start
        offs = b"".join(offsets)
        self._chunk_indexes.write(pack_record(0x08, struct.pack("<QQQQ", self._chunk_start, self._chunk_end,
                                                                start_offset, chunk_length)
                                           + U32.pack(len(offs)) + offs + U64.pack(pos - index_start)
                                           + pack_str(self._compression) + U64.pack(len(packed))
                                           + U64.pack(len(data))))
        self.chunks += 1
        self._chunk = []
        self._index = {}
        self._chunk_bytes = 0

    def _would_eat_reserve(self, size: int) -> bool:
        """True (and the writing ends, as on ENOSPC) when writing `size` bytes would leave less than the reserve."""
        if not self.reserve_bytes or self.error is not None:
            return False
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return False
        if st.f_bavail * st.f_frsize - size >= self.reserve_bytes:
            return False
        self.reserve_hit = True
        self.error = OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} (stopped {self.reserve_bytes / 1e6:.1f} MB "
                                           "short of full: the room kept for the run's other logs)")
        return True

    def metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._file.tell()
        rec = pack_record(OP_METADATA, pack_str(name) + pack_str_map({k: str(v) for k, v in data.items()}))
        if not self._emit(rec, after_error=True):
            return
        self._metadata_indexes.append(pack_record(0x0D, U64.pack(offset) + U64.pack(len(rec)) + pack_str(name)))

    def attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0, create_time: int = 0) -> None:
        """An Attachment record (e.g. the DBC the run was decoded with), indexed in the summary."""
        self._close_chunk()  # attachments live outside chunks
        offset = self._file.tell()
        body = (U64.pack(log_time) + U64.pack(create_time) + pack_str(name) + pack_str(media_type)
                + U64.pack(len(data)) + data)
        rec = pack_record(OP_ATTACHMENT, body + U32.pack(zlib.crc32(body)))
        if not self._emit(rec):
            return
        self._attachment_indexes.append(pack_record(OP_ATTACHMENT_INDEX, U64.pack(offset) + U64.pack(len(rec))
                                                    + U64.pack(log_time) + U64.pack(create_time)
                                                    + U64.pack(len(data)) + pack_str(name) + pack_str(media_type)))

    def flush(self) -> None:
        """Write the open chunk now (a smaller chunk; everything so far survives a crash)."""
        self._close_chunk()

    def finish(self) -> None:
        """Close the open chunk, write DataEnd, the summary and the footer; safe to call twice."""
        if self.finished:
            return
        self.finished = True
        self._close_chunk()
        # after a full disk too: the file was cut back to its last whole record, and DataEnd, the summary and the
        # footer (a few kB, written as one) often still fit (the reserve makes sure of it); if they do not, the file
        # ends after its last complete chunk (readable, `bsm-hil recover` finishes it)
        data_end = pack_record(OP_DATA_END, U32.pack(0))
        summary_start = self._file.tell() + len(data_end)
        groups: list[tuple[int, bytes]] = []
        counts = b"".join(U16.pack(c) + U64.pack(n) for c, n in self._counts.items())
        stats = (U64.pack(self.kept) + U16.pack(len(self._schemas)) + U32.pack(len(self._channels))
                 + U32.pack(len(self._attachment_indexes)) + U32.pack(len(self._metadata_indexes))
                 + U32.pack(self.chunks)
                 + U64.pack(self._first_time or 0) + U64.pack(self._kept_end if self.kept else 0)
                 + U32.pack(len(counts)) + counts)
        self._chunk_indexes.seek(0)
        chunk_indexes = [self._chunk_indexes.read()] if self.chunks else []
        self._chunk_indexes.close()
        for op, recs in ((OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels),
                         (0x0B, [pack_record(0x0B, stats)]), (0x08, chunk_indexes),
                         (OP_ATTACHMENT_INDEX, self._attachment_indexes), (0x0D, self._metadata_indexes)):
            if recs:
                groups.append((op, b"".join(recs)))
        summary = bytearray()
        offsets = bytearray()
        for op, blob in groups:
            offsets += pack_record(0x0E, struct.pack("<BQQ", op, summary_start + len(summary), len(blob)))
            summary += blob
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = OPLEN.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self.summary_written = self._emit(data_end + bytes(summary) + footer_head + U32.pack(crc) + MAGIC,
                                          after_error=True)
        self._file.close()


class FrameTopics:
    """Writes python-can Messages as /can/rx plus /can/<Message> (shared by the recorder and the python-can
    MCAP writer plugin), numbering them with a per-channel sequence."""

    def __init__(self, sink: McapSink, decoder: FrameDecoder | None = None, channel: str = "can0") -> None:
        self.sink = sink
        self.decoder = decoder or FrameDecoder()
        self.channel = json_safe(channel)
        self.names = {fid: json_safe(n) for fid, n in self.decoder.names.items()}
        self.raw = sink.channel(TOPIC_RAW, RAW_SCHEMA, channel_metadata(TOPIC_RAW, RAW_SCHEMA))
        self.decoded = {fid: sink.channel(topic, schema, channel_metadata(topic, schema))
                        for fid, (topic, schema) in self.decoder.topics().items()}
        self.seq = 0
        self.frames = 0
        self.decoded_count = 0

    def write(self, msg: Any, t_ns: int, mono_ns: int) -> str:
        """Write one python-can Message; returns its DBC name ('' when unknown or not a standard data frame)."""
        data = bytes(msg.data)
        return self.write_fields(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                                 msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
                                 len_to_dlc(len(data)) if msg.is_fd else msg.dlc, data, t_ns, mono_ns)

    def write_fields(self, fid: int, ext: bool, rtr: bool, err: bool, fd: bool, brs: bool, esi: bool, dlc: int,
                     data: bytes, t_ns: int, mono_ns: int) -> str:
        """Write one frame given as fields (the recorder's writer process has no can.Message)."""
        self.seq += 1
        seq = self.seq
        name = "" if (ext or err or rtr) else self.names.get(fid, "")
        raw = raw_frame_json(seq, t_ns, mono_ns, self.channel, fid, name, ext, rtr, err, fd, brs, esi, dlc, data)
        self.sink.write(self.raw, t_ns, raw, t_ns, seq)
        self.frames += 1
        if name:
            dec = self.decoder.decode(fid, data, seq)
            if dec is not None:
                self.sink.write(self.decoded[fid], t_ns, dec, t_ns, seq)
                self.decoded_count += 1
        return name

