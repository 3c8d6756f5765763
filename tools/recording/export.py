"""`bsm-hil export RUN.mcap --format log|asc|blf [-o FILE]`: the raw frames for other CAN tools.

Written through python-can's own writers (can.CanutilsLogWriter, can.ASCWriter, can.BLFWriter), so
candump/canplayer, Vector tools and anything else that reads those formats can replay or inspect a
recorded run. Only `/can/rx` is exported; telemetry has no place in these formats. Timestamps keep
what each format holds: candump .log 1 us absolute; .asc 1 us relative to a start time written
with 1 ms resolution, so the start written is the first frame's time rounded down to the millisecond and the
relative times carry the rest (the absolute times read back to 1 us; python-can's writer alone would date the
file at the export's wall clock, lose the sub-millisecond part of the start, and write 12 ms as ".12", which
its own reader takes for 120 ms); .blf 1 ns relative to a start
kept exactly. The channel: candump .log names an interface canplayer can take (at most 15 characters, no ':'):
`--interface NAME`, else the recorded bus (`socketcan:can0` -> `can0`; another spec when it is a valid interface
name, else `can0`), never python-can's default `vcan0`; .asc and .blf number it 1.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import can

from tools import recording as ml


class AscWriter(can.ASCWriter):
    """python-can's ASCWriter, dated at the recording's first frame rounded down to the millisecond (the header's
    resolution), not at the export's wall clock: header date + relative time = the absolute time to 1 us."""

    def __init__(self, file: str, start_s: float, **kwargs: object) -> None:
        self._start_s = math.floor(start_s * 1000.0) / 1000.0
        super().__init__(file, **kwargs)  # writes the "date" line through _format_header_datetime
        # the "Begin Triggerblock" header python-can writes at the first event, at our start instead of at it
        self.started = self.last_timestamp = self._start_s
        self.file.write(f"Begin Triggerblock {self._format_header_datetime(None)}\n")
        self.header_written = True
        self.log_event("Start of measurement")

    def _format_header_datetime(self, dt: datetime.datetime | None) -> str:  # noqa: ARG002 - always our start
        # the milliseconds zero-padded: python-can 4.6 writes 12 ms as ".12", which its reader parses as 120 ms
        start = datetime.datetime.fromtimestamp(self._start_s)
        return start.strftime(self.FORMAT_DATE.format(f"{start.microsecond // 1000:03d}"))


FORMATS: dict[str, type[can.io.generic.MessageWriter]] = {
    "log": can.CanutilsLogWriter, "asc": AscWriter, "blf": can.BLFWriter}


IFNAMSIZ = 16  # the kernel's interface name buffer, NUL included: canplayer refuses a longer name in a .log


def interface_problem(name: str) -> str | None:
    """Why `name` is not a Linux interface name (what canplayer needs in a .log line and can bind to), or None:
    1..15 characters, not . or .., no '/', ':' or blank (the kernel's dev_valid_name)."""
    if not name or len(name.encode()) >= IFNAMSIZ:
        return f"{name[:40]!r}: an interface name has 1 to {IFNAMSIZ - 1} characters (the kernel's limit)"
    if name in (".", "..") or any(c in "/:" or c.isspace() or not c.isprintable() for c in name):
        return f"{name!r}: an interface name has no '/', ':', blank or control character"
    return None


def log_channel(recorded: str) -> str:
    """The recorded bus as a candump interface name: `socketcan:can0` -> `can0`; another spec when it is a valid
    interface name, else `can0` (`udp-netns:239.74.163.2` is no interface: canplayer refuses it)."""
    kind, _, ch = recorded.partition(":")
    name = ch if kind == "socketcan" and ch else recorded
    return name if interface_problem(name) is None else "can0"


def messages_from_table(t: ml.Table, channel: str | int | None = None) -> Iterator[can.Message]:
    """/can/rx columns -> python-can Messages in file order (timestamp = kernel receive time; channel: `channel`,
    or each frame's recorded one as a candump name, log_channel)."""
    cols = t.columns
    if len(t) == 0:
        return
    names: dict[str, str] = {}
    recorded = cols["channel"].tolist() if channel is None and "channel" in cols else [channel] * len(t)
    if channel is None and "channel" not in cols:
        recorded = ["can0"] * len(t)
    for c in dict.fromkeys(r for r in recorded if isinstance(r, str)):  # distinct buses keep distinct names
        name, k = log_channel(c), 0
        while name in names.values():
            k += 1
            name = f"can{k}"
        names[c] = name
    chans = [names[c] if isinstance(c, str) else c for c in recorded]
    data = cols["bytes"]
    n = cols["len"].tolist()
    fields = [cols[k].tolist() for k in ("t_rx_ns", "id", "is_extended", "is_rtr", "is_error", "is_fd", "brs", "esi",
                                         "dlc")]
    for i, (t_ns, fid, ext, rtr, err, fd, brs, esi, dlc) in enumerate(zip(*fields, strict=True)):
        payload = bytes(data[i, :n[i]]) if data.ndim == 2 else b""
        yield can.Message(timestamp=t_ns / 1e9, arbitration_id=fid, is_extended_id=ext, is_remote_frame=rtr,
                          is_error_frame=err, is_fd=fd, bitrate_switch=brs, error_state_indicator=esi,
                          dlc=ml.dlc_to_len(dlc) if fd else (dlc if rtr else len(payload)), data=payload,
                          channel=chans[i], check=False)


def mcap_messages(path: str | Path, channel: str | int | None = None) -> Iterator[can.Message]:
    """Every raw frame of an MCAP run (truncated files: up to the last complete chunk)."""
    yield from messages_from_table(ml.read_run(path, {ml.TOPIC_RAW}).table(ml.TOPIC_RAW), channel)


def export_run(src: str | Path, fmt: str, dst: str | Path, interface: str | None = None) -> tuple[int, ml.RunLog]:
    """Write the raw frames of `src` to `dst` in `fmt`: (frames, the RunLog read). The whole input is read
    before `dst` is touched, and `dst` is written through a temporary file in its directory (os.replace at
    the end): an output that is the input (same path or inode) is refused, and a failure leaves `dst` as it was."""
    from tools.commands.common import atomic_output, same_file

    if same_file(src, dst):
        raise ValueError(f"{dst}: is the input {src} (refusing to write over it)")
    log = ml.read_run(src, {ml.TOPIC_RAW})
    writer_cls = FORMATS[fmt]
    n = 0
    with atomic_output(dst) as tmp:
        # python-can picks the format from the file name's suffix: the temporary file keeps dst's
        tmp_named = tmp.with_name(tmp.name + Path(dst).suffix)
        tmp.rename(tmp_named)
        table = log.table(ml.TOPIC_RAW)
        try:
            if fmt == "asc":
                t0 = int(table.columns["t_rx_ns"].min()) if len(table) else 0  # no relative time below 0
                writer = AscWriter(str(tmp_named), start_s=t0 / 1e9)
            else:
                writer = writer_cls(str(tmp_named))
            try:
                for msg in messages_from_table(table, (interface if fmt == "log" else 0)):
                    writer.on_message_received(msg)
                    n += 1
            finally:
                writer.stop()
            tmp_named.rename(tmp)
        finally:
            tmp_named.unlink(missing_ok=True)
    return n, log


def export(src: str | Path, fmt: str, dst: str | Path, interface: str | None = None) -> int:
    """Write the raw frames of `src` to `dst` in `fmt`; returns the number of frames."""
    return export_run(src, fmt, dst, interface)[0]


def cmd_export(args: argparse.Namespace) -> int:
    from tools.commands.common import input_problem, out_problem, refuse

    src = Path(args.file)
    if (rc := refuse("export", input_problem(src))) is not None:
        return rc
    interface = getattr(args, "interface", None)
    if interface is not None:
        if args.format != "log":
            return refuse("export", f"--interface: names the interface of a candump .log (not --format {args.format}, "
                                    "which numbers its channel)")
        if (rc := refuse("export", (p := interface_problem(interface)) and f"--interface {p}")) is not None:
            return rc
    out = args.out if args.out is not None else str(src.with_suffix("." + args.format))
    if (rc := refuse("export", out_problem(out, "file", (src,)))) is not None:
        return rc
    dst = Path(out)
    try:
        n, log = export_run(src, args.format, dst, interface)
    except ValueError as e:
        print(f"bsm-hil export: {e}", file=sys.stderr)
        return 2
    if log.truncated and log.records == 0:
        dst.unlink(missing_ok=True)
        print(f"bsm-hil export: {src}: truncated, nothing readable ({log.stop_reason or 'no complete record'})",
              file=sys.stderr)
        return 2
    if log.truncated:
        print(f"bsm-hil export: warning: {src}: truncated ({log.stop_reason}): exported the {n} frames read before "
              f"it ({log.records} messages kept)", file=sys.stderr)
    print(f"wrote {n} frames to {dst}")
    return 0
