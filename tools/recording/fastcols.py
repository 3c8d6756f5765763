"""One chunk's messages of one channel parsed straight into the columns the generic path would build.

Why: the generic path (reader._Collector: one orjson.loads of the batch, a dict per message, then numpy
columns from the dicts' values) costs ~5 us a message, ~75 CPU-s of the ~15 M messages `analyze` parses in
one hour of README command 1's recording. Our writer (format.py) writes every message of a topic with one
fixed field order and no spaces, so the compiled walker (_jsoncols.c) can read them by their known `"key":`
prefixes into columns directly, ~5x cheaper.

`columns` returns exactly the generic path's columns (same names, order, dtypes and values; tests/
test_fastcols.py compares them) or None, when the extension is not built or any message of the batch is not
in that exact form (another writer's spacing or field order, escapes, a value of another type than the first
message's): the caller then parses the batch the generic way, which gives the same result or the same error.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

try:
    from tools.recording import _jsoncols
except ImportError:  # pragma: no cover - built by setup.py; without a C compiler every batch takes the generic path
    _jsoncols = None

U8_ROW = 64  # _jsoncols.c MAX_U8_ROW: the widest list of bytes it reads (CAN FD's 64)


def available() -> bool:
    return _jsoncols is not None


def _kind(v: Any, numeric: bool) -> str | None:
    """The C kind that reads a column as reader._array (or the numeric block) builds it from this first value."""
    if numeric:
        return "f"
    if isinstance(v, bool):
        return "b"
    if isinstance(v, int):
        return "i"
    if isinstance(v, float) or v is None:
        return "f"
    if isinstance(v, str):
        return "s"
    if isinstance(v, list) and all(type(x) is int for x in v):
        return "u"
    return None


def _layout(first: bytes) -> tuple[tuple[str, ...], tuple[bytes, ...], bytes] | None:
    try:
        row = orjson.loads(first)
    except orjson.JSONDecodeError:
        return None
    if type(row) is not dict or not row:
        return None
    keys = tuple(row)
    vals = tuple(row.values())
    types = tuple(map(type, vals))
    if list in types:  # a list's kind also depends on its items
        types += tuple(all(type(x) is int for x in v) for v in vals if type(v) is list)
    got = _LAYOUTS.get((keys, types))
    if got is None:
        numeric = all(type(v) in (int, float) or v is None for v in vals)  # reader._all_numbers: the float block
        kinds = [_kind(v, numeric) for v in vals]
        if None in kinds:
            return None
        if len(_LAYOUTS) > 256:  # a file of ever new layouts: keep the cache bounded
            _LAYOUTS.clear()
        got = _LAYOUTS[(keys, types)] = _build(keys, kinds)
    return got


def _build(keys: tuple[str, ...], kinds: list[str | None]) -> tuple[tuple[str, ...], tuple[bytes, ...], bytes]:
    prefixes = tuple((b"{" if i == 0 else b",") + orjson.dumps(k) + b":" for i, k in enumerate(keys))
    return keys, prefixes, ("".join(kinds) + "}").encode()  # type: ignore[arg-type]


# (keys, value types of the first message) -> its layout: the same few per file, worked out once
_LAYOUTS: dict[tuple, tuple[tuple[str, ...], tuple[bytes, ...], bytes]] = {}


def u64_at(buf: bytes, offsets: np.ndarray) -> np.ndarray | None:
    """The little-endian uint64 at each offset of buf, or None (no extension, or an offset outside buf)."""
    if _jsoncols is None:
        return None
    out = _jsoncols.u64_at(buf, np.ascontiguousarray(offsets, dtype=np.int64))
    return None if out is None else np.frombuffer(out, dtype="<u8")


def columns(buf: bytes, starts: np.ndarray, ends: np.ndarray) -> dict[str, np.ndarray] | None:
    """The columns of the messages buf[starts[i]:ends[i]], or None: parse them the generic way."""
    n = len(starts)
    if _jsoncols is None or n == 0:
        return None
    layout = _layout(buf[int(starts[0]):int(ends[0])])
    if layout is None:
        return None
    keys, prefixes, kinds = layout
    out = _jsoncols.parse(buf, np.ascontiguousarray(starts, dtype=np.int64),
                          np.ascontiguousarray(ends, dtype=np.int64), prefixes, kinds)
    if out is None:
        return None
    if isinstance(out, bytearray):  # every field a number: the float block, its columns views as the generic's
        block = np.frombuffer(out, dtype=np.float64).reshape(len(keys), n)
        return {k: block[i] for i, k in enumerate(keys)}
    cols: dict[str, np.ndarray] = {}
    for key, kind, v in zip(keys, kinds.decode(), out, strict=False):
        if kind == "f":
            cols[key] = np.frombuffer(v, dtype=np.float64)
        elif kind == "i":
            cols[key] = np.frombuffer(v, dtype=np.int64)
        elif kind == "b":
            cols[key] = np.frombuffer(v, dtype=np.bool_)
        elif kind == "s":
            cols[key] = np.array(v, dtype=object)
        else:
            data, width = v
            cols[key] = np.frombuffer(data, dtype=np.uint8).reshape(n, U8_ROW)[:, :width].copy()
    return cols


def walk_chunk(buf: bytes, index_pairs: bytes) -> tuple[list[int], list[int], np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray] | None:
    """A decompressed chunk's message records grouped by channel (_jsoncols.c walk_chunk): channel ids ascending,
    their counts, and per message (grouped so) its offset, end, log time and sequence; None when the extension is
    absent or declines the chunk (its own schemas or channels, an index that is not exactly its messages).
    `index_pairs`: the chunk's MessageIndex entries, (log time, offset) little-endian u64 pairs, b"" for none."""
    if _jsoncols is None:
        return None
    got = _jsoncols.walk_chunk(buf, index_pairs)
    if got is None:
        return None
    ids, counts, *arrays = got
    off, end, log_time, seq = (np.frombuffer(a, dtype=np.int64) for a in arrays)
    return ids, counts, off, end, log_time, seq
