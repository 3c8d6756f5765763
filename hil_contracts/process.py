"""What the controller and emulator processes share: arguments, signals, output files (written whole or not at all)."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import signal
import struct
import sys
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from can_dbc.transport import BusSpecError, open_bus
from hil_contracts.args import OneLineParser
from hil_contracts.lifetime import die_with_parent  # noqa: F401 - re-exported for the children
from hil_contracts.scenario import ConfigError, Scenario, load_scenario


def process_parser(prog: str, doc: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=doc)
    p.add_argument("--config", required=True)
    p.add_argument("--bus", default="auto")
    p.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--out", required=True, help="directory for this process' log files")
    p.add_argument("--law", choices=("bsm", "smc"))
    p.add_argument("--ctrl-hz", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float)
    p.add_argument("--telemetry", help="Unix datagram socket of the recorder (side channel; optional)")
    return p


def load(args: argparse.Namespace) -> Scenario:
    sc = load_scenario(args.config)
    return sc.with_overrides(law=args.law, ctrl_hz=args.ctrl_hz, seed=args.seed, duration_s=args.duration)


def on_stop_signals(obj: Any) -> None:
    """SIGINT/SIGTERM set obj.stop; the loop finishes its tick and the logs are written."""
    def handler(signum, frame):  # noqa: ANN001, ARG001
        obj.stop = True
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    die_with_parent()


class LogWriteError(OSError):
    """A process' own log could not be written (disk full, a read-only or vanished directory): main_guard prints
    the one line and the process exits 1, after the final zero torque it has already sent."""


@dataclass(frozen=True)
class LogRows:
    """A process's row log as it keeps it (array('d'), `rows` x `cols` doubles in row order), written to its .npy
    without numpy: the controller and the emulator import numpy only to write this one file (~0.1 CPU-s of each
    process's start, and its memory), so `npy()` writes the bytes np.save would write, header and all (format
    1.0, the shape's growth room, 64-byte alignment; tests/test_process_outputs.py compares them with np.save)."""

    buf: array
    rows: int
    cols: int

    def npy(self) -> bytes:
        order = "<" if sys.byteorder == "little" else ">"
        header = f"{{'descr': '{order}f8', 'fortran_order': False, 'shape': ({self.rows}, {self.cols}), }}"
        header += " " * (21 - len(repr(self.rows)))  # numpy's GROWTH_AXIS_MAX_DIGITS: room for a longer shape
        pad = 64 - ((6 + 2 + 2 + len(header) + 1) % 64)
        head = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header) + 1 + pad) + header.encode("latin1")
        if len(self.buf) < self.rows * self.cols:  # (np.frombuffer's count would refuse it too)
            raise ValueError(f"LogRows: {self.rows} x {self.cols} rows, but the log holds {len(self.buf)} values")
        data = memoryview(self.buf)[:self.rows * self.cols]
        return head + b" " * pad + b"\n" + data.tobytes()


def _npy_bytes(rows: Any) -> bytes | memoryview:
    """The .npy file's bytes, written by one os-level write (np.save's own short write loses the errno: ENOSPC).
    `rows`: a LogRows (no numpy needed) or a numpy array."""
    if isinstance(rows, LogRows):
        return rows.npy()
    import numpy as np

    buf = io.BytesIO()
    np.save(buf, rows)
    return buf.getbuffer()


def write_outputs(out: Path, name: str, rows: Any, columns: tuple[str, ...], info: dict) -> None:
    """NAME.json (small: counters, events, the verdict's inputs) first, then NAME.npy. Each is written whole or not
    at all: on a failed write (ENOSPC, EDQUOT, EFBIG, EROFS) the partial file is removed, the other one is still
    tried, and a LogWriteError names what is missing; never a traceback from a full disk."""
    failed = []
    for path, write in ((out / f"{name}.json",
                         lambda p: p.write_text(json.dumps({"columns": list(columns), **info}, indent=1) + "\n")),
                        (out / f"{name}.npy", lambda p: p.write_bytes(_npy_bytes(rows)))):
        try:
            out.mkdir(parents=True, exist_ok=True)
            write(path)
        except OSError as e:
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
            failed.append(f"cannot write {path}: {e.strerror or e}" + (f" (errno {e.errno})" if e.errno else ""))
    if failed:
        raise LogWriteError("; ".join(failed))


def main_guard(run) -> int:  # noqa: ANN001
    """One-line errors for bad config/bus, exit 2; the process' own exit code otherwise."""
    try:
        return run()
    except (ConfigError, BusSpecError) as e:
        print(f"{sys.argv[0]}: {e}", file=sys.stderr)
        return 2
    except LogWriteError as e:
        print(f"{Path(sys.argv[0]).parent.name or sys.argv[0]}: {e}", file=sys.stderr, flush=True)
        return 1


def open_process_bus(spec: str):  # noqa: ANN201
    return open_bus(spec)
