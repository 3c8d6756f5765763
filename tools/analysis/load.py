"""A run's data for the analysis: the frames as columns, the recorder's topics, metadata and clocks, from
an MCAP file (tools.recording.read_run) or a candump .log/.asc/.blf through python-can; and an analysed run."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tools import recording as ml

FRAME_FORMATS = (".log", ".asc", ".blf")
# the timestamp resolution each format holds [ns]: python-can gives float seconds (steps of 0.24 us at today's
# epoch), which are rounded back to it, so that a stream written at exact 1 ms reads back at exact 1 ms
RESOLUTION_NS = {".log": 1_000, ".asc": 1_000, ".blf": 1}


FRAME_FIELDS = ("t_ns", "id", "is_extended", "is_rtr", "is_error", "is_fd", "length", "dlc", "data")


class Frames:
    """Frame columns: kernel receive time [ns, CLOCK_REALTIME], id, flags, length, data (N x width).

    A selection (`select`) is lazy: it keeps the selected rows' indices into the columns it came from and gathers a
    column when it is first read, once. Why: the sections select the frames of one ID two or three times over (by
    ID, then the good CRCs, then in time order) and read two to five of the nine columns; gathering all nine at
    every step was ~40 % of the analysis' CPU on an hour (7 M frames). A column read is exactly `column[mask]` of
    an eager selection (the same values, dtype and shape)."""

    __slots__ = ("_base", "_cols", "_n", "_rows")

    def __init__(self, t_ns: np.ndarray, id: np.ndarray, is_extended: np.ndarray, is_rtr: np.ndarray,  # noqa: A002
                 is_error: np.ndarray, is_fd: np.ndarray, length: np.ndarray, dlc: np.ndarray,
                 data: np.ndarray) -> None:
        self._cols: dict[str, np.ndarray] = {"t_ns": t_ns, "id": id, "is_extended": is_extended, "is_rtr": is_rtr,
                                             "is_error": is_error, "is_fd": is_fd, "length": length, "dlc": dlc,
                                             "data": data}
        self._base = self._cols  # the columns the rows index (here: these very columns)
        self._rows: np.ndarray | None = None
        self._n = len(t_ns)

    def __len__(self) -> int:
        return self._n

    def _column(self, name: str) -> np.ndarray:
        col = self._cols.get(name)
        if col is None:
            col = self._cols[name] = self._base[name][self._rows]
        return col

    def select(self, mask: np.ndarray) -> Frames:
        """The frames of a boolean mask or an index array over these frames (what `column[mask]` takes)."""
        mask = np.asarray(mask)
        if self._rows is not None:
            rows = self._rows[mask]
        elif mask.dtype == bool and mask.shape == (self._n,):
            rows = np.flatnonzero(mask)
        else:  # an index array (or a mask numpy refuses: the same IndexError as column[mask])
            rows = np.arange(self._n)[mask]
        out = Frames.__new__(Frames)
        out._base, out._rows, out._cols, out._n = self._base, rows, {}, len(rows)
        return out

    t_ns = property(lambda self: self._column("t_ns"))
    id = property(lambda self: self._column("id"))
    is_extended = property(lambda self: self._column("is_extended"))
    is_rtr = property(lambda self: self._column("is_rtr"))
    is_error = property(lambda self: self._column("is_error"))
    is_fd = property(lambda self: self._column("is_fd"))
    length = property(lambda self: self._column("length"))
    dlc = property(lambda self: self._column("dlc"))
    data = property(lambda self: self._column("data"))


@dataclass
class RunData:
    path: str
    kind: str                      # mcap | log | asc | blf
    frames: Frames
    state: ml.Table | None = None  # /ctrl/state (or /ctrl/loop when state is absent)
    truth: ml.Table | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    truncated: bool = False
    library: str = ""
    load_s: float = 0.0
    stop_reason: str = ""          # MCAP: why reading stopped early (tools.recording.RunLog.stop_reason)
    bad_lines: int = 0             # candump .log: lines that are not a frame, skipped
    first_bad_line: str = ""       # "file:line: what" of the first
    records: int = 0               # MCAP: message records read (all topics)

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})

    @property
    def clock_offset_ns(self) -> int:
        """CLOCK_REALTIME - CLOCK_MONOTONIC as measured by the recorder (0 if unknown)."""
        c = self.metadata.get("clocks", {})
        v = c.get("realtime_minus_monotonic_ns_start")
        end = self.metadata.get("clocks_end", {}).get("realtime_minus_monotonic_ns_end")
        if v is None:
            return 0
        return (int(v) + int(end)) // 2 if end is not None else int(v)


def _empty_frames() -> Frames:
    z = np.zeros(0, dtype=np.int64)
    b = np.zeros(0, dtype=bool)
    return Frames(z, z, b, b, b, b, z, z, np.zeros((0, 8), dtype=np.uint8))


def _frames_from_table(t: ml.Table) -> Frames:
    if len(t) == 0:
        return _empty_frames()
    data = t["bytes"]
    if data.ndim != 2:
        data = np.zeros((len(t), 8), dtype=np.uint8)
    if data.shape[1] < 8:
        data = np.pad(data, ((0, 0), (0, 8 - data.shape[1])))
    return Frames(t["t_rx_ns"].astype(np.int64), t["id"].astype(np.int64), t["is_extended"].astype(bool),
                  t["is_rtr"].astype(bool), t["is_error"].astype(bool), t["is_fd"].astype(bool),
                  t["len"].astype(np.int64), t["dlc"].astype(np.int64), data)


def frames_from_messages(msgs: list[Any], resolution_ns: int = 1) -> Frames:
    """Frames from python-can Messages (a .log/.asc/.blf file), timestamps to ns, rounded to the format's
    resolution (RESOLUTION_NS: the float's own error, up to 0.12 us, is below half a microsecond)."""
    n = len(msgs)
    if n == 0:
        return _empty_frames()
    width = max(8, max(len(m.data) for m in msgs))
    data = np.zeros((n, width), dtype=np.uint8)
    for i, m in enumerate(msgs):
        data[i, :len(m.data)] = m.data
    q = 1e9 / resolution_ns
    return Frames(np.array([round(m.timestamp * q) * resolution_ns for m in msgs], dtype=np.int64),
                  np.array([m.arbitration_id for m in msgs], dtype=np.int64),
                  np.array([m.is_extended_id for m in msgs]), np.array([m.is_remote_frame for m in msgs]),
                  np.array([m.is_error_frame for m in msgs]), np.array([m.is_fd for m in msgs]),
                  np.array([len(m.data) for m in msgs], dtype=np.int64),
                  np.array([m.dlc if not m.is_fd else ml.len_to_dlc(len(m.data)) for m in msgs], dtype=np.int64),
                  data)


class _Lines:
    """A text file's lines, counted: the line number of the one python-can's reader is parsing."""

    def __init__(self, f: Any) -> None:
        self.f, self.n = f, 0

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = next(self.f)
        self.n += 1
        return line

    def close(self) -> None:
        """python-can's reader closes its file at the end of each pass: the caller closes the real one."""


def read_candump(path: Path) -> tuple[list[Any], int, str]:
    """The frames of a candump .log (python-can's CanutilsLogReader), a bad line skipped and counted:
    (messages, bad lines, "file:line: what" of the first bad one). A line python-can cannot parse (a split,
    a hex or a number that fails) is skipped; the reader resumes on the next line."""
    from can.io.canutils import CanutilsLogReader

    msgs: list[Any] = []
    bad, first = 0, ""
    with open(path, encoding="ascii", errors="replace") as f:
        lines = _Lines(f)
        last = -1
        while True:
            reader = CanutilsLogReader(lines)
            try:
                msgs.extend(reader)
                break
            except Exception as e:  # noqa: BLE001 - whatever python-can raises on a malformed line
                if lines.n == last:  # nothing consumed: never loop on a reader that fails without reading
                    raise
                last = lines.n
                bad += 1
                if not first:
                    first = f"{path}:{lines.n}: not a candump frame line ({type(e).__name__}: {e})"
    return msgs, bad, first


def read_asc(path: Path) -> tuple[list[Any], int, str]:
    """The frames of a Vector .asc (python-can's ASCReader), a bad frame line skipped and counted like read_candump's:
    (messages, bad lines, "file:line: what" of the first bad one). A header or trigger date that does not parse
    dates every frame, so it is an error naming the file and line (ValueError)."""
    from can.io.asc import ASCReader

    lines = _Lines(open(path, encoding="ascii", errors="replace"))  # noqa: SIM115 - closed below
    bad, first = [0], [""]

    class Reader(ASCReader):
        def _bad(self, e: Exception) -> None:
            bad[0] += 1
            if not first[0]:
                first[0] = f"{path}:{lines.n}: not an .asc frame line ({type(e).__name__}: {e})"

        def _process_classic_can_frame(self, line: str, msg_kwargs: dict[str, Any]) -> Any:
            try:
                return super()._process_classic_can_frame(line, msg_kwargs)
            except Exception as e:  # noqa: BLE001 - whatever python-can raises on a malformed line
                self._bad(e)
                return None

        def _process_fd_can_frame(self, line: str, msg_kwargs: dict[str, Any]) -> Any:
            try:
                return super()._process_fd_can_frame(line, msg_kwargs)
            except Exception as e:  # noqa: BLE001
                self._bad(e)
                return None

    try:
        msgs = list(Reader(lines))
    except ValueError as e:
        raise ValueError(f"{path}:{lines.n}: {' '.join(str(e).split())[:160]}") from None
    finally:
        lines.f.close()
    return msgs, bad[0], first[0]


def load(path: str | Path, max_decompressed: int | None = None) -> RunData:
    """An MCAP run (fast columnar reader) or a frame log python-can reads (.log, .asc, .blf). `max_decompressed`:
    the cap on what an MCAP's chunks decompress to in all (tools.recording.reader.decompressed_cap)."""
    t0 = time.perf_counter()
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in FRAME_FORMATS:
        import can

        bad, first_bad = 0, ""
        if suffix == ".log":
            msgs, bad, first_bad = read_candump(p)
        elif suffix == ".asc":
            msgs, bad, first_bad = read_asc(p)
        else:
            with can.LogReader(str(p)) as reader:
                msgs = list(reader)
        rd = RunData(str(p), suffix[1:], frames_from_messages(msgs, RESOLUTION_NS[suffix]),
                     counts={"frames": len(msgs)}, bad_lines=bad, first_bad_line=first_bad)
    else:
        from tools.recording.parallel import read_run_parallel  # the chunks on every CPU: the same RunLog

        log = read_run_parallel(p, {ml.TOPIC_RAW, ml.TOPIC_STATE, ml.TOPIC_TRUTH, ml.TOPIC_EVENTS}, max_decompressed)
        state = log.tables.get(ml.TOPIC_STATE)
        if state is None or len(state) == 0:  # a file with only the loop topic: read that
            state = ml.read_run(p, {ml.TOPIC_LOOP}, max_decompressed).tables.get(ml.TOPIC_LOOP)
        ev = log.table(ml.TOPIC_EVENTS)
        events = [{k: (ev[k][i].item() if hasattr(ev[k][i], "item") else ev[k][i]) for k in ev.columns}
                  for i in range(min(len(ev), 500))]
        rd = RunData(str(p), "mcap", _frames_from_table(log.table(ml.TOPIC_RAW)), state,
                     log.tables.get(ml.TOPIC_TRUTH), events, log.metadata, log.counts, log.truncated, log.library,
                     stop_reason=log.stop_reason, records=log.records)
    rd.load_s = time.perf_counter() - t0
    return rd



def _state_rows(rd: RunData) -> ml.Table | None:
    st = rd.state
    if st is None or len(st) == 0:
        return None
    return st


@dataclass
class Analysis:
    rd: RunData
    report: dict[str, Any]
    chain: dict[str, np.ndarray]
    cons: dict[str, np.ndarray]
