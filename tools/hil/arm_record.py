"""The recorder of an N-joint arm run (`bsm-hil run` of a `joints:` scenario): the two-link run's recorder process
(tools/recording/recorder.py) on the same bus, started before the nodes and stopped after them, writing
OUT/run.mcap and OUT/recorder.json.

Why a module of its own beside tools/hil/arm_run.py: the arm launcher only calls start() and stop() (a hook of a
few lines), so its other changes merge apart from this one. What is recorded: every frame raw on /can/rx, the arm
profile's groups (or CAN FD frames) decoded per joint on /can/<Message> (tools/recording/arm_decoder.py), the
operator's Enable/E-stop, /events. The arm nodes have no telemetry side channel (no /ctrl/state, /plant/truth):
their per-tick logs are controller.npy and emulator.npy beside the recording.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tools.hil.children import Child, start, terminate
from tools.hil.report import recorder_stats

READY_TIMEOUT_S = 30.0  # the recorder loads the scenario (and its URDF through Pinocchio) before READY


def start_recorder(args: Any, sc: Any, spec: Any, out: Path, quiet: bool) -> Child | None:
    """The recorder, READY before the nodes start (so it hears the first frame); None with --no-record.
    RuntimeError (one line) when it did not start."""
    for stale in ("run.mcap", "recorder.json"):  # an earlier run's recording is never read as this run's
        (out / stale).unlink(missing_ok=True)
    if not getattr(args, "record", True):
        return None
    argv = ["--bus", str(spec), "--out", str(out / "run.mcap"), "--config", str(sc.source),
            "--stats", str(out / "recorder.json"), "--meta", f"timing={args.timing}",
            "--meta", "launcher=bsm-hil run (N-joint arm)",
            "--meta", "arm_layout=" + ("fd" if getattr(args, "can_fd", False) else "groups"),
            "--law", sc.controller.law, "--ctrl-hz", repr(sc.controller.rate_hz), "--seed", str(sc.run.seed),
            "--run-duration", repr(sc.run.duration_s)]
    if getattr(args, "live", False):  # the live view: the writer process streams what it writes (per joint)
        argv += ["--live", "--host", args.host, "--port", str(args.port)]
    if quiet:
        argv.append("--quiet")
    rec = start("recorder", "tools.recording.recorder", argv, quiet)
    if not rec.wait_ready(READY_TIMEOUT_S):
        terminate([rec])
        said = "; ".join(rec.lines[-3:]) or f"exit {rec.proc.returncode}"
        raise RuntimeError(f"the recorder did not start ({said})")
    return rec


def stop_recorder(rec: Child | None, out: Path) -> dict[str, Any] | None:
    """Stop it last (it drains the sockets and finishes run.mcap on SIGTERM); its statistics, or None."""
    if rec is None:
        return None
    terminate([rec], timeout=600)  # it may still be writing a backlog
    return recorder_stats(out, rec.stats)
