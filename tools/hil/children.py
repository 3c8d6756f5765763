"""The launcher's children: start one with its output read on a thread (READY, WORLD_DONE), the one stop path
(E-stop and Disable on the bus, SIGTERM, a kill after the timeout) and the frames the launcher itself sends."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from can_dbc import codec
from can_dbc.transport import BusSpec
from hil_contracts.scenario import Scenario
from tools.hil.report import LAUNCHER_SENT
from tools.progress import say
from tools.recording.pipe import STATS_LINE


@dataclass
class Child:
    """A supervised child process; a reader thread collects its output and spots READY."""

    name: str
    proc: subprocess.Popen
    quiet: bool = False
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)
    world_done: threading.Event = field(default_factory=threading.Event)
    stats: dict[str, Any] | None = None   # the recorder's statistics, when it could not write them (a full disk)

    def __post_init__(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            if line == "READY":
                self.ready.set()
                continue
            if line == "WORLD_DONE":  # the emulator's world time reached the run's duration
                self.world_done.set()
                continue
            if line.startswith(STATS_LINE):
                with contextlib.suppress(ValueError):
                    self.stats = json.loads(line[len(STATS_LINE):])
                continue
            self.lines.append(line)
            if not self.quiet:
                say(f"  {self.name}: {line}")  # print, but below the run's progress bar when one is up

    def wait_ready(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.ready.wait(0.05):
                return True
            if self.proc.poll() is not None:
                return self.ready.is_set()
        return False


def child_args(args: Any, spec: BusSpec, out: Path, clock: str | None = None) -> list[str]:
    a = ["--config", str(args.config), "--bus", str(spec), "--timing", args.timing, "--out", str(out)]
    if clock is not None and args.timing == "realtime":
        a += ["--clock", clock]
    for flag, val in (("--law", args.law), ("--ctrl-hz", args.ctrl_hz), ("--seed", args.seed),
                      ("--duration", args.duration)):
        if val is not None:
            a += [flag, str(val)]
    return a


def start(name: str, module: str, argv: list[str], quiet: bool) -> Child:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", module, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)
    return Child(name, proc, quiet)




def send_raw(bus: can.BusABC, fid: int, data: bytes) -> None:
    try:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.01)
    except can.CanError:
        pass


def send(bus: can.BusABC, fid: int, data: bytes) -> None:
    try:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.01)
        LAUNCHER_SENT["enable" if fid == codec.ENABLE_ID else "estop"] += 1  # (a drive's own stop frames too)
    except can.CanError:
        pass


def stop(children: list[Child], bus: can.BusABC | None, estop: bool, odrive_nodes: tuple[int, ...] = (),
          cia402_nodes: tuple[int, ...] = ()) -> None:
    if bus is not None:
        if estop:
            send(bus, codec.ESTOP_ID, codec.encode_estop(codec.SOURCE_LAUNCHER, 1, 0))
            # an ODrive does not know our E-stop frame, and the controller that would forward it may be the one
            # that died: send each axis its own Estop (CAN Simple cmd 0x002) from here too
            from can_dbc import odrive as od

            for n in odrive_nodes:
                send(bus, od.arb_id(n, od.ESTOP), od.encode_estop())
            if cia402_nodes:  # a CiA 402 drive does not know our E-stop frame either
                from tools.hil.cia402_frames import estop

                estop(bus, cia402_nodes, send)
        send(bus, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1))
        time.sleep(0.05)  # a few ticks of zero torque before the processes go
    terminate(children)


def terminate(children: list[Child], timeout: float = 10) -> None:
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    for c in children:
        try:
            c.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()



def telemetry_path(out: Path) -> Path:
    """out/telemetry.sock, or a short private directory when that path is too long for AF_UNIX (108 bytes)."""
    p = out.resolve() / "telemetry.sock"
    if len(str(p).encode()) < 100:
        return p
    import tempfile

    return Path(tempfile.mkdtemp(prefix="bsm-hil-")) / "telemetry.sock"


def start_recorder(args: Any, sc: Scenario, spec: BusSpec, out: Path, sock: Path, quiet: bool, *,
                   clock: str = "wall", reserve_bytes: int = 0) -> Child:
    """The recorder first, so it hears every frame and has bound the telemetry socket before anyone sends.
    `clock` (keyword): the run's clock, in the recording's metadata (the report's measure of the loop differs).
    `reserve_bytes`: the room it leaves on the disk for the logs written after it (tools/hil/diskspace.py)."""
    argv = ["--bus", str(spec), "--out", str(out / "run.mcap"), "--telemetry", str(sock), "--config", str(args.config),
            "--stats", str(out / "recorder.json"), "--meta", f"timing={args.timing}", "--meta", "launcher=bsm-hil run",
            "--meta", f"clock={clock}", "--reserve-bytes", str(reserve_bytes)]
    profile = getattr(getattr(sc, "bus", None), "profile", "bsm-hil")
    if profile == "odrive-cansimple":  # decode that profile's frames (every frame is recorded raw either way)
        nodes = ",".join(str(n) for n in sc.bus.node_ids)
        argv += ["--dbc", str(codec.DBC_PATH.with_name("odrive_cansimple.dbc")), "--dbc-nodes", nodes,
                 "--meta", f"bus_profile={profile}"]
    for flag, val in (("--law", args.law), ("--ctrl-hz", args.ctrl_hz), ("--seed", args.seed),
                      ("--run-duration", args.duration)):
        if val is not None:
            argv += [flag, str(val)]
    meta = recorder_metadata(argv, sc)
    argv += ["--meta-json", meta] if meta is not None else []
    # --- live view + status line (tools/recording/live.py): options handed to the recorder's writer process ---
    if getattr(args, "live", False):
        argv += ["--live", "--host", args.host, "--port", str(args.port)]
    if not quiet and sys.stdout.isatty():
        argv += ["--status-tty", os.ttyname(sys.stdout.fileno())]
    # --- end live view ---
    return start("recorder", "tools.recording.recorder", argv, quiet)



def recorder_metadata(argv: list[str], sc: Scenario) -> str | None:
    """The recording's metadata records (tools.recording.recorder.run_metadata) from the scenario this launcher
    has loaded, as JSON for the recorder's --meta-json: the recorder's receive process would otherwise import
    and load the scenario again at its start (~0.3 s of CPU). None when a file cannot be read here (the config,
    the DBC): the recorder then reads them itself and says what is wrong in its one line."""
    from tools.recording.recorder import build_parser, scenario_metadata

    a = build_parser().parse_args(argv)
    extra = dict(kv.split("=", 1) for kv in a.meta if "=" in kv)
    overrides = {"law": a.law, "ctrl_hz": a.ctrl_hz, "seed": a.seed, "duration_s": a.run_duration}
    dbc = Path(a.dbc) if a.dbc else codec.DBC_PATH
    try:
        return json.dumps(scenario_metadata(a.bus, sc, a.config, overrides, extra, dbc), separators=(",", ":"))
    except (OSError, ValueError):
        return None


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
stopped_by: list[int] = []   # the signal that stopped this run, if one did


def stop_on_signals() -> None:
    """SIGTERM and SIGHUP stop a run exactly as Ctrl-C does: the same finally-path sends Disable (zero torque),
    the E-stop (and each ODrive axis' E-stop), stops every child, finishes the MCAP and writes the report."""
    def handler(signum, frame):  # noqa: ANN001, ARG001
        stopped_by.append(signum)
        raise KeyboardInterrupt
    for s in STOP_SIGNALS:
        signal.signal(s, handler)


def ignore_stop_signals() -> None:
    """While the stop path runs, a second signal (a double Ctrl-C, a SIGTERM after SIGINT) must not cut it short
    and orphan a child: the stop path is bounded by its own timeouts."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)

