"""Decoding of frames for the /can/<Message> topics: the contract's fast codec, or cantools for a foreign DBC."""

from __future__ import annotations

import json
import math
import random
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson

from can_dbc import codec
from tools.recording.format import (
    CONTRACT_NAMES,
    DECODED_EXTRA,
    DECODED_PREFIX,
    decoded_schema,
    finite_or_none,
    json_bool,
)

Decoder = Callable[[int, bytes], "bytes | None"]
NODE_CMD_MASK = 0x1F  # a DBC that describes node 0 of a node-addressed protocol (ODrive CANSimple)


class FrameDecoder:
    """Decodes contract frames with the fast codec (cantools for a foreign DBC) into /can/<Message> JSON.

    `node_ids`, with a DBC that describes node 0 of ODrive CANSimple (id = node << 5 | cmd), decodes
    those nodes' frames as /can/<Message>_node<N>.

    A frame with a bad CRC is still decoded (values as if its CRC were right) with valid/crc_ok false,
    so a corrupted frame can be seen in the plots; a frame of the wrong length only appears raw."""

    def __init__(self, dbc: str | Path | None = None, encoder_cpr: int | None = None,
                 node_ids: tuple[int, ...] = ()) -> None:
        self.rad_per_count = 2.0 * math.pi / encoder_cpr if encoder_cpr else None
        self.names: dict[int, str] = {}
        self.signals: dict[int, tuple[str, ...]] = {}
        self._dbc_id: dict[int, int] = {}  # frame id on the bus -> message id in the DBC
        self._db = None
        # DBC message id -> its compiled decoder (when that agrees with cantools)
        self._fast: dict[int, Callable[[bytes], dict[str, Any] | None]] = {}
        if dbc is None or Path(dbc).resolve() == codec.DBC_PATH.resolve():
            for fid, name in CONTRACT_NAMES.items():
                self.names[fid] = name
                extra = DECODED_EXTRA.get(fid, ())
                if fid == codec.ENCODER_ID and self.rad_per_count is None:
                    extra = ()
                self.signals[fid] = (*codec.FIELDS[fid], "CRC", *extra)
        else:
            import cantools

            self._db = cantools.database.load_file(str(dbc))
            for m in self._db.messages:
                sigs = tuple(s.name for s in m.signals)
                if node_ids and m.frame_id <= NODE_CMD_MASK:  # ODrive CANSimple: id = node << 5 | cmd
                    for n in node_ids:
                        fid = (n << 5) | m.frame_id
                        self.names[fid], self.signals[fid], self._dbc_id[fid] = f"{m.name}_node{n}", sigs, m.frame_id
                else:
                    self.names[m.frame_id], self.signals[m.frame_id] = m.name, sigs
                    self._dbc_id[m.frame_id] = m.frame_id
            for m in self._db.messages:
                fast = _compile_little_endian(m)
                if fast is not None and _agrees(fast, m):
                    self._fast[m.frame_id] = fast
        self._templates = {fid: ("," + ",".join(f'"{k}":%r' for k in sigs) + "}")
                           for fid, sigs in self.signals.items()}

    @property
    def foreign(self) -> bool:
        """True when decoding with a foreign DBC through cantools (no contract CRC semantics)."""
        return self._db is not None

    def topics(self) -> dict[int, tuple[str, dict[str, Any]]]:
        """frame id -> (topic, schema) of every message this decoder can decode."""
        return {fid: (DECODED_PREFIX + name, decoded_schema(name, self.signals[fid]))
                for fid, name in self.names.items()}

    def decode(self, fid: int, data: bytes, seq: int) -> bytes | None:
        """The /can/<Message> JSON of one frame, or None (unknown id or wrong length)."""
        if self._db is not None:
            return self._decode_cantools(fid, data, seq)
        dec = codec.DECODERS_CHECKED.get(fid)
        if dec is None:
            return None
        status, value = dec(data)
        crc_ok = status == codec.FrameError.OK
        if status == codec.FrameError.BAD_LENGTH:
            return None
        if not crc_ok:  # decode as if the CRC were right, to show the values
            fixed = bytes(data[:7]) + bytes((codec.crc8(data, fid),))
            value = dec(fixed)[1]
        vals = [*value, data[7]]
        if fid == codec.ENCODER_ID and self.rad_per_count is not None:
            vals += [value[0] * self.rad_per_count, value[1] * self.rad_per_count]
        elif fid == codec.TORQUE_ID:
            vals.append(value[4] & codec.FLAG_ENABLED)
        ok = json_bool(crc_ok)
        return (f'{{"seq":{seq},"valid":{ok},"crc_ok":{ok}' + self._templates[fid] % tuple(vals)).encode()

    def _decode_cantools(self, fid: int, data: bytes, seq: int) -> bytes | None:
        if fid not in self.names:
            return None
        mid = self._dbc_id[fid]
        fast = self._fast.get(mid)
        if fast is not None:  # the same values as cantools, ~10x cheaper (the ODrive profile: 2 frames a tick)
            values = fast(data)
            if values is None:
                return orjson.dumps({"seq": seq, "valid": False, "crc_ok": False})
            return orjson.dumps({"seq": seq, "valid": True, "crc_ok": True, **values})
        try:
            values = self._db.decode_message(mid, bytes(data), decode_choices=False)
        except Exception:  # noqa: BLE001 - cantools raises many kinds; the raw frame is kept anyway
            return json.dumps({"seq": seq, "valid": False, "crc_ok": False}).encode()
        doc = {"seq": seq, "valid": True, "crc_ok": True}
        doc.update({k: (finite_or_none(float(v)) if isinstance(v, float) else v) for k, v in values.items()})
        return json.dumps(doc, separators=(",", ":")).encode()



def _compile_little_endian(m: Any) -> Callable[[bytes], dict[str, Any] | None] | None:
    """A decoder of one DBC message whose signals are all little-endian and not multiplexed (ODrive CANSimple's
    are): the payload as one integer, each signal a shift and a mask, float32 through struct, then the DBC's scale
    and offset, with cantools' types (int stays int for a (1,0) signal). None for any other message."""
    if m.is_multiplexed() or any(sg.byte_order != "little_endian" for sg in m.signals):
        return None
    plan = []
    for sg in m.signals:
        if sg.is_float and sg.length not in (32, 64):
            return None
        ident = sg.scale == 1 and sg.offset == 0
        plan.append((sg.name, sg.start, (1 << sg.length) - 1, sg.length, sg.is_signed, sg.is_float, ident,
                     sg.scale, sg.offset))
    length = m.length
    f32, f64 = struct.Struct("<f"), struct.Struct("<d")

    def decode(data: bytes) -> dict[str, Any] | None:
        if len(data) < length:  # cantools refuses a short frame: the raw frame is kept, the decoded one marked
            return None
        word = int.from_bytes(data[:length], "little")
        out = {}
        for name, start, mask, bits, signed, is_float, ident, scale, offset in plan:
            raw = (word >> start) & mask
            if is_float:
                raw = (f32 if bits == 32 else f64).unpack(raw.to_bytes(bits // 8, "little"))[0]
            elif signed and raw >> (bits - 1):
                raw -= 1 << bits
            out[name] = raw if ident else raw * scale + offset
        return out

    return decode


def _agrees(fast: Callable[[bytes], dict[str, Any] | None], m: Any) -> bool:
    """The compiled decoder gives cantools' values (NaN as NaN) on a few random payloads, else cantools is used."""
    rng = random.Random(m.frame_id)
    for _ in range(16):
        data = rng.randbytes(m.length)
        try:
            want = m.decode(data, decode_choices=False)
        except Exception:  # noqa: BLE001 - cantools refuses the payload: keep it on cantools
            return False
        got = fast(data)
        if got is None or list(got) != list(want) or any(
                type(got[k]) is not type(v) or (got[k] != v and not (v != v and got[k] != got[k]))
                for k, v in want.items()):
            return False
    return True
