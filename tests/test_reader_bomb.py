"""Issue 23 item 6: an MCAP decompression bomb across many chunks. Each chunk was capped alone (MAX_CHUNK_BYTES);
the sum of what the chunks decompress to is capped too (64x the file's size, at least 64 MiB, or
`analyze --max-decompressed`), so 50 chunks of 60 MiB in a file of a few hundred kB are refused in one line
naming the chunk, before the chunk that crosses the cap is decompressed."""

from __future__ import annotations

import struct
import zlib

import pytest

from tests.helpers import run_cli
from tools.recording import reader
from tools.recording.format import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_HEADER,
    OP_MESSAGE,
    OP_SCHEMA,
    pack_record,
    pack_str,
    pack_str_map,
)

MIB = 1 << 20


def _bomb_file(path, chunks: int = 50, chunk_bytes: int = 60 * MIB) -> int:
    """`chunks` zstd chunks, each of which really inflates to `chunk_bytes` of valid records (a schema, a channel
    and messages of 64 KiB of zeros on a topic analyze does not read); returns the file's size."""
    import zstandard

    schema = pack_record(OP_SCHEMA, struct.pack("<H", 1) + pack_str("bomb") + pack_str("jsonschema") + pack_str("{}"))
    channel = pack_record(OP_CHANNEL, struct.pack("<HH", 1, 1) + pack_str("/bomb") + pack_str("json")
                          + pack_str_map({}))
    body = b'{"pad": "' + b"a" * (64 * 1024 - 11) + b'"}'  # valid JSON, 64 KiB
    msg = pack_record(OP_MESSAGE, struct.pack("<HIQQ", 1, 0, 0, 0) + body)
    head = schema + channel
    n = (chunk_bytes - len(head)) // len(msg)
    records = head + msg * n
    frame = zstandard.ZstdCompressor(level=3).compress(records)
    chunk = pack_record(OP_CHUNK, struct.pack("<QQQI", 0, 0, len(records), zlib.crc32(records)) + pack_str("zstd")
                        + struct.pack("<Q", len(frame)) + frame)
    data = MAGIC + pack_record(OP_HEADER, pack_str("") + pack_str("bomb")) + chunk * chunks \
        + pack_record(OP_DATA_END, struct.pack("<I", 0))
    path.write_bytes(data)
    return len(data)


def test_fifty_chunks_of_60_mib_are_refused_in_one_line_naming_the_chunk(tmp_path):
    bomb = tmp_path / "bomb.mcap"
    size = _bomb_file(bomb)
    assert size < 1 * MIB  # a small file that claims 3 GB
    rc, _, err = run_cli("analyze", str(bomb), "--out", str(tmp_path / "an"), "--no-plots", "--quiet")
    assert rc == 2 and err.count("\n") <= 1 and "Traceback" not in err, err
    assert "chunk 2 " in err and "decompression bomb" in err and "--max-decompressed" in err, err
    assert not (tmp_path / "an" / "report.json").exists()


def test_the_cap_is_the_flag_when_given_and_names_the_chunk_that_crosses_it(tmp_path):
    f = tmp_path / "three.mcap"
    _bomb_file(f, chunks=3, chunk_bytes=2 * MIB)
    log = reader.read_run(f)  # 6 MiB in all: under the default floor, read to its end
    assert log.counts == {"/bomb": 3 * ((2 * MIB - 200) // (64 * 1024 + 31))}
    with pytest.raises(reader.DecompressionLimit, match=r"chunk 3 .*--max-decompressed"):
        reader.read_run(f, max_decompressed=5 * MIB)
    rc, _, err = run_cli("analyze", str(f), "--max-decompressed", "1M", "--out", str(tmp_path / "an"), "--quiet")
    assert rc == 2 and "chunk 1 " in err, err


def test_max_decompressed_sizes_parse_or_are_refused():
    assert reader.parse_size("8G") == 8 << 30 and reader.parse_size("512MiB") == 512 << 20
    assert reader.parse_size("100000") == 100000
    assert reader.decompressed_cap(1000) == reader.DECOMPRESSED_FLOOR
    assert reader.decompressed_cap(10 * reader.DECOMPRESSED_FLOOR) == 640 * reader.DECOMPRESSED_FLOOR
    for bad in ("lots", "0", "-3M", ""):
        with pytest.raises(ValueError):
            reader.parse_size(bad)


def test_a_bad_max_decompressed_is_refused_before_anything_is_read(tmp_path):
    rc, _, err = run_cli("analyze", str(tmp_path / "none.mcap"), "--max-decompressed", "lots")
    assert rc == 2 and "--max-decompressed" in err and "lots" in err
