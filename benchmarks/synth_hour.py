"""Synthesize a long recording with README command 1's topic mix and rates, for benchmarks/bench_analyze.py.

`bsm-hil run --config config/digital-1k.yaml` records per 1 kHz cycle an Encoder and a Torque frame (raw
/can/rx and decoded), /ctrl/loop, /ctrl/state, /ctrl/margins and /plant/truth, and CtrlStatus/EmuStatus at
100 Hz: 8.4 messages per cycle, 168 000 per 20 s (a 5 s run measured on 2026-12-22: 42 741 messages). One
hour is 3.6 M cycles, 30.2 M messages, ~1.9 GB.

Why segments: tools.recording.synth formats every message in Python (~0.5 ms per cycle, ~30 min for an hour
on one core). Segments of cycles are written by a pool of processes (write_synthetic_run(first=...) starts
every counter where the whole run has it) and their data sections are concatenated: the first segment's
header, metadata and channels, then every segment's chunks and message indexes, then DataEnd and a footer
with no summary section (optional in MCAP; the reader walks the top-level records).

Usage: python benchmarks/synth_hour.py [--minutes 60] [--out /tmp/bsm-hour.mcap] [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools.recording.format import MAGIC, OP_CHUNK, OP_DATA_END, OP_FOOTER, OPLEN, U32, pack_record  # noqa: E402
from tools.recording.synth import Synthetic, write_synthetic_run  # noqa: E402

SEGMENT_CYCLES = 100_000


def injected(cycles: int) -> Synthetic:
    """The run bench_analyze checks the analysis against: 2 lost Encoder frames, 1 duplicate, 1 late tick."""
    return Synthetic(cycles, margins=True, drop_encoder={10, 1000}, dup_torque={20}, late={5: 200_000})


def _segment(args: tuple[int, int, str]) -> str:
    first, stop, path = args
    write_synthetic_run(path, injected(stop), first=first)
    return path


def data_section(path: str, head: bool) -> tuple[int, int]:
    """(start, end) bytes of a segment to copy: from the file's start (head) or its first chunk, to DataEnd."""
    with open(path, "rb") as f:
        buf = f.read()
    pos, start = len(MAGIC), 0 if head else None
    while pos + 9 <= len(buf):
        op, ln = OPLEN.unpack_from(buf, pos)
        if op == OP_CHUNK and start is None:
            start = pos
        if op == OP_DATA_END:
            return (pos if start is None else start), pos
        pos += 9 + ln
    raise ValueError(f"{path}: no DataEnd record")


def synthesize(out: Path, cycles: int, workers: int) -> float:
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="bsm-synth-", dir=out.parent))
    jobs = [(a, min(a + SEGMENT_CYCLES, cycles), str(tmp / f"seg{i:04d}.mcap"))
            for i, a in enumerate(range(0, cycles, SEGMENT_CYCLES))]
    with mp.get_context("fork").Pool(workers) as pool, open(out, "wb") as f:
        for i, seg in enumerate(pool.imap(_segment, jobs)):
            a, b = data_section(seg, head=i == 0)
            with open(seg, "rb") as s:
                s.seek(a)
                f.write(s.read(b - a))
            os.unlink(seg)
            print(f"\r  segment {i + 1}/{len(jobs)} ({time.perf_counter() - t0:.0f} s)", end="", file=sys.stderr)
        f.write(pack_record(OP_DATA_END, U32.pack(0)))
        f.write(OPLEN.pack(OP_FOOTER, 20) + struct.pack("<QQ", 0, 0) + U32.pack(0) + MAGIC)
    print(file=sys.stderr)
    tmp.rmdir()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "bsm-hour.mcap"))
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    cycles = int(args.minutes * 60_000)
    out = Path(args.out)
    s = synthesize(out, cycles, args.workers)
    print(f"wrote {out}: {cycles} cycles ({args.minutes:g} min at 1 kHz, ~{cycles * 8.4 / 1e6:.1f} M messages), "
          f"{out.stat().st_size / 1e6:.0f} MB in {s:.0f} s on {args.workers} processes")


if __name__ == "__main__":
    main()
