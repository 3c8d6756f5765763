"""The disk a run writes to: what its logs need, checked before anything starts, kept free while it records, and
the one line at the end when the disk filled up anyway (docs/safety.md, "disk full").

The recording grows during the run; the controller's and the emulator's logs (from which the verdict is made) and
the report are written after it. So the recorder is told to leave their room free (`--reserve-bytes`: it stops
recording, as on a full disk, before eating into it, and finishes its file with the summary), and a run whose logs
alone would not fit is refused before it starts. If something else fills the disk during the run, every writer
still fails one file at a time, whole or not at all, and the launcher reports what was kept.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from firmware_py.runtime import TICK_COLUMNS
from hil_contracts.scenario import Scenario
from plant_emulator.process import TRUTH_COLUMNS

JSON_BYTES = 64 * 1024        # controller.json / emulator.json without their per-event lists
REPORT_BYTES = 128 * 1024     # hil.json, metrics.json, injections.json, recorder.json, the MCAP's summary
CSV_BYTES_PER_ROW = 170       # timeseries.csv: 13 columns at %.10g (measured ~155 B a row)


def log_rows(sc: Scenario, timing: str) -> int:
    """Rows of the controller's log (one per tick) and the emulator's (one per sample): the run, its start and stop."""
    extra_s = 0.0 if timing == "lockstep" else 0.5
    return int((sc.run.duration_s + extra_s) * sc.controller.rate_hz) + 200


def needed_bytes(sc: Scenario, timing: str, external: bool) -> dict[str, int]:
    """Estimated bytes of what the run writes after its recording: `logs` (the processes' .npy and .json, from which
    the verdict comes, and the report's JSON files) and `extras` (timeseries.csv); the figures are not counted."""
    rows = log_rows(sc, timing)
    logs = rows * (8 * len(TICK_COLUMNS) + 8) + JSON_BYTES + REPORT_BYTES
    if not external:  # the emulator's world-clock pause list grows with the run (~24 B a pause in its JSON)
        logs += rows * (8 * len(TRUTH_COLUMNS) + 24) + JSON_BYTES
    return {"logs": logs, "extras": rows * CSV_BYTES_PER_ROW}


def free_bytes(path: Path) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def refusal(out: Path, sc: Scenario, timing: str, external: bool) -> str | None:
    """Why this run cannot start for lack of space in OUT (its logs alone would not fit), or None."""
    free = free_bytes(out)
    need = needed_bytes(sc, timing, external)["logs"]
    if free is None or free >= need:
        return None
    return (f"--out {out}: {_mb(free)} free on its file system; this run's logs alone need about {_mb(need)} "
            f"({sc.run.duration_s:g} s at {sc.controller.rate_hz:g} Hz), the recording more: free some space, or "
            "use a shorter --duration or another --out")


def reserve_for_recorder(sc: Scenario, timing: str, external: bool) -> int:
    """The bytes the recorder leaves free: the logs and the report's JSON. timeseries.csv and the figures come after
    the recording in priority (run.mcap holds everything they show) and get what is left."""
    return needed_bytes(sc, timing, external)["logs"]


def disk_full_line(out: Path, recorder: dict[str, Any] | None, missing: dict[str, str]) -> str | None:
    """The one line when the disk filled up (or an output could not be written): what run.mcap kept and which
    outputs were not written (name -> why); None when everything was written."""
    rec_full = bool(recorder and "write_error" in recorder)
    if not rec_full and not missing:
        return None
    parts = []
    if rec_full:
        from tools.recording.recorder import disk_full_line as recording_line

        parts.append(f"run.mcap: {recording_line(recorder)}")
    if missing:
        parts.append("not written: " + ", ".join(f"{k} ({v})" for k, v in missing.items()))
    return f"bsm-hil: {out}: " + "; ".join(parts)
