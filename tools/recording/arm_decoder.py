"""Decoding of the N-joint arm profile's frames (can_dbc.arm_frames) for the /can/<Message> topics, behind the
narrow interface of the two-link FrameDecoder (names, signals, topics(), decode(fid, data, seq), foreign).

Why its own module: the two-link decoder is the contract's fixed frames with a compiled codec; an arm recording
has ceil(N/2) groups each way (or one CAN FD frame), whose signals depend on the joints. The schema of each
message is derived here from the layout (which joints a group carries, arm_frames' decode functions), once per
message, never a hand-written copy; the operator and status frames (Enable, EStop, ...) are still the contract
decoder's.

The run's arm description (joint names, layout, torque LSB, encoder CPR, bounds, reference) travels in the
recording's "arm" metadata record (ARM_META), written by the recorder from the scenario; the analysis reads it
back from the file (tools.analysis.arm), so a recording is read without its scenario or URDF.
"""

from __future__ import annotations

import json
import math
from typing import Any

import orjson

from can_dbc import arm_frames
from tools.recording.decoder import FrameDecoder
from tools.recording.format import DECODED_PREFIX, decoded_schema

ARM_META = "arm"  # the metadata record's name
BSM_HIL = "bsm-hil"  # the arm profile these groups are (an arm over ODrive / CiA 402 nodes records raw frames)


def arm_profile(meta: dict[str, dict[str, str]]) -> str | None:
    """The bus profile of an N-joint arm recording (None: not an arm recording; before the key: bsm-hil)."""
    return meta[ARM_META].get("bus_profile", BSM_HIL) if ARM_META in meta else None


def arm_metadata(sc: Any, fd: bool) -> dict[str, str]:
    """The "arm" metadata record of an ArmScenario (strings, as MCAP metadata holds): what decoding and the
    analysis need, per joint."""
    js = sc.joints
    return {"joints": json.dumps([j.name for j in js]), "layout": arm_frames.FD if fd else arm_frames.GROUPS,
            "torque_lsb": repr(sc.controller.torque_lsb), "encoder_cpr": str(sc.sensors.encoder_cpr),
            "rate_hz": repr(sc.controller.rate_hz), "kb1": json.dumps([j.kb1 for j in js]),
            "kb2": json.dumps([j.kb2 for j in js]), "ks": json.dumps([j.ks for j in js]),
            "torque_limit": json.dumps([j.torque_limit for j in js]),
            "reference": json.dumps([[j.ref_amp, j.ref_omega, j.ref_phase, j.ref_offset] for j in js]),
            "delay_up_s": repr(sc.sensors.delay_up_s), "delay_down_s": repr(sc.sensors.delay_down_s),
            "rho": json.dumps([j.rho for j in js]), **_drive_bus(getattr(sc, "bus", None))}


def _drive_bus(b: Any) -> dict[str, str]:
    """The drive bus' profile and what turns its frames into joint units (node per joint, gear, sense, the
    CiA 402 increments and rated torque), so an analysis decodes them without the scenario."""
    if b is None or not b.profile:
        return {"bus_profile": BSM_HIL}
    return {"bus_profile": str(b.profile), "bus": json.dumps({
        "node_ids": list(b.node_ids), "gear_ratio": list(b.gear_ratio), "direction": list(b.direction),
        "encoder_increments": b.encoder_increments, "rated_torque_nm": b.rated_torque_nm,
        "bitrate_bps": b.bitrate_bps})}


class ArmInfo:
    """The "arm" metadata record parsed: joint names, the frame layout, the units. ValueError names the key."""

    def __init__(self, meta: dict[str, str]) -> None:
        try:
            self.joints: list[str] = [str(x) for x in json.loads(meta["joints"])]
            self.fd = meta.get("layout", arm_frames.GROUPS) == arm_frames.FD
            self.torque_lsb = float(meta["torque_lsb"])
            self.encoder_cpr = int(meta["encoder_cpr"])
            self.rate_hz = float(meta["rate_hz"])
            self.kb1, self.kb2, self.ks, self.torque_limit = (
                [float(x) for x in json.loads(meta[k])] for k in ("kb1", "kb2", "ks", "torque_limit"))
            self.reference = [[float(x) for x in r] for r in json.loads(meta["reference"])]
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f"metadata {ARM_META}: not an N-joint arm description ({type(e).__name__}: {e})") from None
        n = len(self.joints)
        if not 1 <= n <= 2 * arm_frames.MAX_GROUPS or self.torque_lsb <= 0 or self.encoder_cpr <= 0 or any(
                len(v) != n for v in (self.kb1, self.kb2, self.ks, self.torque_limit, self.reference)):
            raise ValueError(f"metadata {ARM_META}: joints, bounds and reference do not agree ({n} joints)")
        self.n = n
        self.layout = arm_frames.layout(n, arm_frames.FD if self.fd else arm_frames.GROUPS)
        self.rad_per_count = 2.0 * math.pi / self.encoder_cpr
        self.rho = ([float(x) for x in json.loads(meta["rho"])] if "rho" in meta else
                    [(ks - kb2) / kb1 for ks, kb2, kb1 in zip(self.ks, self.kb2, self.kb1, strict=True)])
        self.profile = meta.get("bus_profile", BSM_HIL)
        self.bus: dict[str, Any] | None = None  # a drive bus: node_ids, gear_ratio, direction, CiA 402 units
        if self.profile != BSM_HIL:
            try:
                self.bus = json.loads(meta["bus"])
                ok = all(len(self.bus[k]) == n for k in ("node_ids", "gear_ratio", "direction"))
            except (KeyError, ValueError, TypeError):
                ok = False
            if not ok:
                raise ValueError(f"metadata {ARM_META}: an arm over {self.profile} nodes without its nodes' units "
                                 "(node ids, gears; recorded before they were kept): re-record it, or "
                                 "`bsm-hil export` its frames")

    def part_joints(self, part: int) -> list[str]:
        """The joints one encoder / torque part carries, in its field order (a last group of one: one)."""
        if self.fd:
            return list(self.joints)
        return self.joints[2 * part: 2 * part + 2]


def message_names(info: ArmInfo) -> dict[int, tuple[str, str, int]]:
    """frame id -> (message name, "encoder" | "torque", part) of every arm frame of this layout."""
    out: dict[int, tuple[str, str, int]] = {}
    for kind, ids in (("encoder", info.layout.encoder_ids()), ("torque", info.layout.torque_ids())):
        for part, fid in enumerate(ids):
            stem = "Encoder" if kind == "encoder" else "Torque"
            out[fid] = ((f"{stem}FD" if info.fd else f"{stem}Group{part}"), kind, part)
    return out


def _signals(info: ArmInfo, kind: str, part: int) -> tuple[str, ...]:
    js = info.part_joints(part)
    if kind == "encoder":
        return (*(f"Counts_{j}" for j in js), "SampleCounter", "CRC", *(f"q_{j}" for j in js))
    return (*(f"Torque_{j}" for j in js), "Counter", "EncoderEcho", "Flags", "CRC", "Enabled")


def schema_for(name: str, signals: tuple[str, ...]) -> dict[str, Any]:
    """The decoded schema of one arm message, its per-joint fields with their units."""
    s = decoded_schema(name, signals)
    for k, p in s["properties"].items():
        unit = ("count" if k.startswith("Counts_") else "rad" if k.startswith("q_") else
                "rad/s" if k.startswith("dq_") else "N.m" if k.startswith("Torque_") else None)
        if unit:
            p["description"] = unit
    return s


class ArmDecoderBase:
    """The two-link FrameDecoder's interface for an arm's own frames (`kinds`: frame id -> what the subclass'
    fields() needs), every other contract frame through the two-link decoder. A frame its fields() refuses (a
    wrong length or CRC) is written {"valid": false} (its raw frame is on /can/rx either way): no value is made up."""

    foreign = False

    def __init__(self, info: ArmInfo, kinds: dict[int, Any], names: dict[int, tuple[str, tuple[str, ...]]]) -> None:
        self.info = info
        self.rejected = False  # the last decode() was an arm frame of a wrong length or CRC (the writer's event)
        self._contract = FrameDecoder(None, info.encoder_cpr)
        self.kinds = kinds
        self.names: dict[int, str] = dict(self._contract.names)
        self.signals: dict[int, tuple[str, ...]] = dict(self._contract.signals)
        for fid, (name, signals) in names.items():
            self.names[fid], self.signals[fid] = name, signals

    def topics(self) -> dict[int, tuple[str, dict[str, Any]]]:
        return {fid: (DECODED_PREFIX + name, schema_for(name, self.signals[fid]) if fid in self.kinds
                      else self._contract.topics()[fid][1]) for fid, name in self.names.items()}

    def decode(self, fid: int, data: bytes, seq: int) -> bytes | None:
        k = self.kinds.get(fid)
        self.rejected = False
        if k is None:
            return self._contract.decode(fid, data, seq)
        fields = self.fields(fid, k, bytes(data))
        if fields is None:
            self.rejected = True
            return orjson.dumps({"seq": seq, "valid": False, "crc_ok": False})
        return orjson.dumps({"seq": seq, "valid": True, "crc_ok": True, **fields})

    def fields(self, fid: int, kind: Any, data: bytes) -> dict[str, Any] | None:
        raise NotImplementedError


class ArmFrameDecoder(ArmDecoderBase):
    """The arm profile's frames per joint group (or CAN FD) into /can/<Message> JSON (arm_frames' decoders refuse
    a wrong length or CRC)."""

    def __init__(self, info: ArmInfo) -> None:
        kinds = message_names(info)
        super().__init__(info, kinds, {fid: (name, _signals(info, kind, part))
                                       for fid, (name, kind, part) in kinds.items()})

    def fields(self, fid: int, kind: Any, data: bytes) -> dict[str, Any] | None:
        info, (_, what, part) = self.info, kind
        js = info.part_joints(part)
        if what == "encoder":
            d = info.layout.decode_sample(fid, data)
            if d is None:
                return None
            counts = d[1][: len(js)]  # (a last group of one: its padding field is not a joint)
            return {**{f"Counts_{j}": c for j, c in zip(js, counts, strict=True)}, "SampleCounter": d[2],
                    "CRC": data[-1], **{f"q_{j}": c * info.rad_per_count for j, c in zip(js, counts, strict=True)}}
        t = info.layout.decode_torque(fid, data, info.torque_lsb)
        if t is None:
            return None
        return {**{f"Torque_{j}": v for j, v in zip(js, t[1][: len(js)], strict=True)},
                "Counter": t[2], "EncoderEcho": t[3], "Flags": t[4], "CRC": data[-1],
                "Enabled": t[4] & arm_frames.FLAG_ENABLED}


def decoder_for(meta: dict[str, dict[str, str]], default: Any) -> Any:
    """The arm decoder when the recording's metadata describes an N-joint arm: its groups on the bsm-hil arm
    profile, or its drive nodes' frames per joint (tools/recording/arm_drive_decoder.py); else `default`."""
    if arm_profile(meta) == BSM_HIL:
        return ArmFrameDecoder(ArmInfo(meta[ARM_META]))
    from tools.recording.arm_drive_decoder import CIA402, ODRIVE, DriveArmFrameDecoder

    try:
        info = ArmInfo(meta[ARM_META])
    except ValueError:  # (an arm record without its nodes' units: the frames raw only)
        return default
    return DriveArmFrameDecoder(info) if info.profile in (ODRIVE, CIA402) else default
