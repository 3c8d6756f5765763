"""`bsm-hil run`: the controller and the emulator as two processes that meet only on a CAN bus.

The launcher picks the bus (auto: SocketCAN vcan0 if this kernel has it, else python-can's
udp_multicast inside a private network namespace it makes itself), starts the recorder first
(tools/recording/recorder.py: it hears every frame and binds the telemetry socket before anyone sends;
`--no-record` skips it), then the controller (so it sees the emulator's first encoder frame),
then the emulator, enables the controller with an Enable frame, supervises both, and stops
them cleanly: Disable (zero torque) first, then SIGTERM, and an E-stop frame if one of them
died; the recorder is stopped last and finishes OUT/run.mcap. It then joins the
controller's per-tick log with the emulator's ground truth into the same outputs as
`bsm-hil sim` plus `hil.json` (timing, frames lost, counters) and prints a summary.

(Over 400 lines on purpose: start order, supervision and the one stop path of every child are read together;
the report is tools/hil/report.py.)
"""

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
from can_dbc.transport import BusSpec, BusSpecError, in_private_netns, open_bus, parse_bus_spec, send_only
from hil_contracts.rt import cpu_seconds
from hil_contracts.scenario import Scenario
from tools.hil.report import (  # noqa: F401 - join_logs, measured_series: re-exported for callers
    LAUNCHER_CPU,
    LAUNCHER_SENT,
    T_START,
    join_logs,
    measured_series,
    report,
)
from tools.progress import bar, say


@dataclass
class Child:
    """A supervised child process; a reader thread collects its output and spots READY."""

    name: str
    proc: subprocess.Popen
    quiet: bool = False
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)
    world_done: threading.Event = field(default_factory=threading.Event)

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


def _child_args(args: Any, spec: BusSpec, out: Path, clock: str | None = None) -> list[str]:
    a = ["--config", str(args.config), "--bus", str(spec), "--timing", args.timing, "--out", str(out)]
    if clock is not None and args.timing == "realtime":
        a += ["--clock", clock]
    for flag, val in (("--law", args.law), ("--ctrl-hz", args.ctrl_hz), ("--seed", args.seed),
                      ("--duration", args.duration)):
        if val is not None:
            a += [flag, str(val)]
    return a


def _start(name: str, module: str, argv: list[str], quiet: bool) -> Child:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", module, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)
    return Child(name, proc, quiet)




def resolve_clock(args: Any, sc: Scenario, external: bool) -> tuple[str, str]:
    """(clock, why): world when the drive is the emulator and its samples carry a counter (or, cia402, the
    controller's SYNC is the cycle), else wall."""
    asked = getattr(args, "clock", None) or "auto"
    if external:
        if asked == "world":
            return "", "--clock world: a real drive cannot pause; --drive external runs on the wall clock"
        return "wall", "a real drive keeps its own time"
    if sc.bus.profile == "cia402":
        # the controller's SYNC is the cycle: the world advances one period per SYNC the drives receive, so a stall
        # of the whole host pauses it; the watches count only the silence observed awake (docs/hil.md)
        if asked == "auto":
            return "world", "the emulator is the world and the controller's SYNC its clock"
        return asked, "asked for"
    if sc.bus.profile == "odrive-cansimple":
        if asked == "world":
            return "", (f"--clock world: the {sc.bus.profile} profile has no sample counter, so a paused world "
                        "cannot be told from lost samples; use --clock wall")
        return "wall", f"{sc.bus.profile} has no sample counter"
    if asked == "auto":
        return "world", "the emulator is the clock"
    return asked, "asked for"


def loop_cpu_for(args: Any, clock: str) -> int | None:
    """The CPU of the closed loop. On the world clock the controller and the emulator share one CPU (--cpu, else
    the last one this process may use): a host stall (a vCPU descheduled by the hypervisor, measured here at
    2-16 ms) then stops both at once and the world pauses with the controller, instead of running on without it;
    the controller (SCHED_FIFO 80) preempts the emulator (70) when its sample arrives. The wall clock pins only
    the controller, and only if asked."""
    if args.timing != "realtime":
        return None
    if args.cpu is not None or clock != "world":
        return args.cpu
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _keep_off(child: Child, cpu: int | None) -> None:
    """The recorder (and the writer it starts, which inherits this) runs on the other CPUs than the loop's."""
    if cpu is None:
        return
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(child.proc.pid, others)
    except (AttributeError, OSError):
        pass


def _send_raw(bus: can.BusABC, fid: int, data: bytes) -> None:
    try:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.01)
    except can.CanError:
        pass


def _send(bus: can.BusABC, fid: int, data: bytes) -> None:
    try:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False), timeout=0.01)
        LAUNCHER_SENT["enable" if fid == codec.ENABLE_ID else "estop"] += 1  # (a drive's own stop frames too)
    except can.CanError:
        pass


def _stop(children: list[Child], bus: can.BusABC | None, estop: bool, odrive_nodes: tuple[int, ...] = (),
          cia402_nodes: tuple[int, ...] = ()) -> None:
    if bus is not None:
        if estop:
            _send(bus, codec.ESTOP_ID, codec.encode_estop(codec.SOURCE_LAUNCHER, 1, 0))
            # an ODrive does not know our E-stop frame, and the controller that would forward it may be the one
            # that died: send each axis its own Estop (CAN Simple cmd 0x002) from here too
            from can_dbc import odrive as od

            for n in odrive_nodes:
                _send(bus, od.arb_id(n, od.ESTOP), od.encode_estop())
            if cia402_nodes:  # a CiA 402 drive does not know our E-stop frame either
                from tools.hil.cia402_frames import estop

                estop(bus, cia402_nodes, _send)
        _send(bus, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1))
        time.sleep(0.05)  # a few ticks of zero torque before the processes go
    _terminate(children)


def _terminate(children: list[Child], timeout: float = 10) -> None:
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    for c in children:
        try:
            c.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def _telemetry_path(out: Path) -> Path:
    """out/telemetry.sock, or a short private directory when that path is too long for AF_UNIX (108 bytes)."""
    p = out.resolve() / "telemetry.sock"
    if len(str(p).encode()) < 100:
        return p
    import tempfile

    return Path(tempfile.mkdtemp(prefix="bsm-hil-")) / "telemetry.sock"


def _start_recorder(args: Any, sc: Scenario, spec: BusSpec, out: Path, sock: Path, quiet: bool,
                    clock: str = "wall") -> Child:
    """The recorder first, so it hears every frame and has bound the telemetry socket before anyone sends. The
    run's clock goes into the recording's metadata (the report shows what measures the loop on each clock)."""
    argv = ["--bus", str(spec), "--out", str(out / "run.mcap"), "--telemetry", str(sock), "--config", str(args.config),
            "--stats", str(out / "recorder.json"), "--meta", f"timing={args.timing}", "--meta", "launcher=bsm-hil run",
            "--meta", f"clock={clock}"]
    profile = getattr(getattr(sc, "bus", None), "profile", "bsm-hil")
    if profile == "odrive-cansimple":  # decode that profile's frames (every frame is recorded raw either way)
        nodes = ",".join(str(n) for n in sc.bus.node_ids)
        argv += ["--dbc", str(codec.DBC_PATH.with_name("odrive_cansimple.dbc")), "--dbc-nodes", nodes,
                 "--meta", f"bus_profile={profile}"]
    for flag, val in (("--law", args.law), ("--ctrl-hz", args.ctrl_hz), ("--seed", args.seed),
                      ("--run-duration", args.duration)):
        if val is not None:
            argv += [flag, str(val)]
    # --- live view + status line (tools/recording/live.py): options handed to the recorder's writer process ---
    if getattr(args, "live", False):
        argv += ["--live", "--host", args.host, "--port", str(args.port)]
    if not quiet and sys.stdout.isatty():
        argv += ["--status-tty", os.ttyname(sys.stdout.fileno())]
    # --- end live view ---
    return _start("recorder", "tools.recording.recorder", argv, quiet)


class ProcessInjector:
    """Launcher-side injections (kill-*, pause-controller) on timers from the Enable frame; each is an event
    (injections.json, and the /events topic through the telemetry socket when recording)."""

    def __init__(self, specs: list, children: dict[str, Child], telemetry: str | None,
                 bus: can.BusABC | None = None, node_ids: tuple[int, ...] = ()) -> None:
        from hil_contracts.telemetry import TelemetrySender

        self.specs, self.children = specs, children
        self.bus, self.node_ids = bus, node_ids
        self.tele = TelemetrySender(telemetry)
        self.events: list[tuple[float, str]] = []
        self.killed: set[str] = set()
        self.timers: list[threading.Timer] = []

    def event(self, text: str, t: float | None = None) -> None:
        self.events.append((time.time() if t is None else t, text))
        self.tele.event("launcher", text)

    def arm(self) -> None:
        for s in self.specs:
            t = threading.Timer(s.at, self._fire, (s,))
            t.daemon = True
            t.start()
            self.timers.append(t)

    def disarm(self) -> None:
        for t in self.timers:
            t.cancel()
        for t in self.timers:
            if t.is_alive() and t is not threading.current_thread():
                t.join(2.0)
        self.tele.close()

    def _fire(self, s) -> None:  # noqa: ANN001
        if s.kind == "second-master":
            return self._second_master(s)
        what, _, name = s.kind.partition("-")
        if name == "all":
            return self._pause([self.children.get("controller"), self.children.get("emulator")], s)
        c = self.children.get(name)
        if c is None or c.proc.poll() is not None:
            self.event(f"inject {s.kind}: {name} not running, skipped")
            return None
        if what == "kill":
            self.killed.add(name)
            t = time.time()  # taken before the signal: this thread may be scheduled late after it
            c.proc.send_signal(signal.SIGKILL)
            self.event(f"inject {s.kind}: SIGKILL to {name} pid {c.proc.pid}", t)
        else:
            self._pause([c], s)
        return None

    def _second_master(self, s) -> None:  # noqa: ANN001
        from tools.hil.cia402_frames import second_master

        if self.bus is None or not self.node_ids:
            self.event(f"inject {s.kind}: needs the cia402 profile's bus, skipped")
            return
        t, n = time.time(), int(s.get("n", 4))
        self.event(second_master(self.bus, self.node_ids, n, _send_raw), t)

    def _pause(self, procs: list, s) -> None:  # noqa: ANN001
        """SIGSTOP to each (back to back: microseconds apart), D ms, SIGCONT to each."""
        procs = [c for c in procs if c is not None and c.proc.poll() is None]
        ms = s.get("ms", 50.0)
        t = time.time()
        with _briefly_fifo(len(procs) > 1):  # both at once: no other job's task between the two signals
            sent = []
            for c in procs:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGSTOP)
                sent.append(time.monotonic())
        names = " and ".join(f"{c.name} pid {c.proc.pid}" for c in procs)
        apart = f" (sent {1e3 * (sent[-1] - sent[0]):.3f} ms apart)" if len(sent) > 1 else ""
        self.event(f"inject {s.kind}: SIGSTOP to {names} for {ms:g} ms{apart}", t)
        time.sleep(ms / 1e3)
        with _briefly_fifo(len(procs) > 1):
            for c in procs:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGCONT)
        self.event(f"inject {s.kind}: SIGCONT to {' and '.join(c.name for c in procs)}")


@contextlib.contextmanager
def _briefly_fifo(on: bool):  # noqa: ANN202 - a context manager
    """This thread at SCHED_FIFO 90 for a few system calls (pause-all: the two SIGSTOPs back to back, not a
    time slice of another job apart; on a loaded host they landed 2.7 ms apart and the drives, awake, saw the
    SYNC stop). Where not permitted, as before."""
    old = None
    if on and hasattr(os, "sched_setscheduler"):
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
        except OSError:
            old = None
    try:
        yield
    finally:
        if old is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old[0], old[1])


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_stopped_by: list[int] = []   # the signal that stopped this run, if one did


def _stop_on_signals() -> None:
    """SIGTERM and SIGHUP stop a run exactly as Ctrl-C does: the same finally-path sends Disable (zero torque),
    the E-stop (and each ODrive axis' E-stop), stops every child, finishes the MCAP and writes the report."""
    def handler(signum, frame):  # noqa: ANN001, ARG001
        _stopped_by.append(signum)
        raise KeyboardInterrupt
    for s in STOP_SIGNALS:
        signal.signal(s, handler)


def _ignore_stop_signals() -> None:
    """While the stop path runs, a second signal (a double Ctrl-C, a SIGTERM after SIGINT) must not cut it short
    and orphan a child: the stop path is bounded by its own timeouts."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def run_hil(args: Any, sc: Scenario) -> int:
    """Run the two processes; returns the CLI exit code (128 + the signal when one stopped it)."""
    rc = _run_hil(args, sc)
    if rc == 130 and _stopped_by and _stopped_by[0] != signal.SIGINT:
        return 128 + _stopped_by[0]
    return rc


def _run_hil(args: Any, sc: Scenario) -> int:
    try:
        spec = parse_bus_spec(args.bus)
    except BusSpecError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 2
    external = getattr(args, "drive", "emulated") == "external"
    if external:
        why = None
        if args.timing != "realtime":
            why = "--timing lockstep needs the emulator (a real drive keeps its own time)"
        elif spec.kind == "virtual":
            why = "--bus virtual is in-process only: no drive can be on it"
        elif spec.kind == "udp-netns" and not in_private_netns():
            why = ("--bus udp-netns would run in a private network namespace of its own, where no external drive "
                   "can be; use socketcan:can0, or run inside the namespace that holds the drive")
        if why is not None:
            print(f"bsm-hil: --drive external: {why}", file=sys.stderr)
            return 2
    clock, clock_why = resolve_clock(args, sc, external)
    if not clock:
        print(f"bsm-hil: {clock_why}", file=sys.stderr)
        return 2
    if args.timing == "realtime":
        from tools.hil.capacity import realtime_refusal

        why = realtime_refusal(sc)
        if why is not None:
            print(f"bsm-hil: {why}", file=sys.stderr)
            return 2
    if spec.kind == "udp-netns" and not in_private_netns():
        from tools.hil.netns import NetnsError, reexec_in_private_netns

        try:
            reexec_in_private_netns([sys.executable, "-m", "tools.cli", *sys.argv[1:],
                                     *([] if "--bus" in sys.argv else ["--bus", str(spec)])])
        except NetnsError as e:
            print(f"bsm-hil: {e}", file=sys.stderr)
            return 2
    from hil_contracts.injection_spec import InjectionError
    from hil_contracts.injection_spec import parse as parse_injection

    try:
        injections = [parse_injection(x) for x in (*sc.run.inject, *(getattr(args, "inject", None) or []))]
    except InjectionError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 2
    if external and any(i.emulator or i.kind == "kill-emulator" for i in injections):
        print("bsm-hil: --drive external: emulator-side injections need --drive emulated", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "injections.json").unlink(missing_ok=True)
    for stale in ("emulator/emulator.json", "emulator/emulator.npy"):
        (out / stale).unlink(missing_ok=True)
    quiet = args.quiet
    duration = sc.run.duration_s
    say = (lambda *a: None) if quiet else print
    say(f"bsm-hil run: {sc.name}, law {sc.controller.law}, {sc.controller.rate_hz:g} Hz, {args.timing}, "
        f"bus {spec}, {duration:g} s" + (", EXTERNAL drive (no emulator started)" if external else "")
        + (f", {clock} clock ({clock_why})" if args.timing == "realtime" else ""))
    try:
        bus = open_bus(spec)
        send_only(bus)  # the launcher only sends: the kernel drops every frame before it would reach it
    except BusSpecError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 2
    children: list[Child] = []
    died = None
    interrupted = False
    LAUNCHER_SENT.update(enable=0, estop=0)
    _stop_on_signals()
    for stale in ("recorder.json", "run.mcap"):  # this run's recording replaces any earlier one
        (out / stale).unlink(missing_ok=True)
    recorder: Child | None = None
    injector: ProcessInjector | None = None
    tele: list[str] = []
    pb = None  # the progress bar over the run's duration (stderr, a TTY only, unless --progress)
    try:
        if getattr(args, "record", True):
            sock = _telemetry_path(out)
            recorder = _start_recorder(args, sc, spec, out, sock, quiet, clock)
            _keep_off(recorder, loop_cpu_for(args, clock))
            tele = ["--telemetry", str(sock)]
            if not recorder.wait_ready(20):
                died = "recorder"
        ctrl_args = _child_args(args, spec, out / "controller", clock) + tele
        loop_cpu = loop_cpu_for(args, clock)
        if loop_cpu is not None:
            ctrl_args += ["--cpu", str(loop_cpu)]
        if died is None:
            children.append(_start("controller", "firmware_py", ctrl_args, quiet))
            if not children[0].wait_ready(20):
                died = "controller"
        if died is None and not external:
            emu_inject = [a for i in injections if i.emulator for a in ("--inject", i.text)]
            emu_inject += ["--cpu", str(loop_cpu)] if loop_cpu is not None else []
            children.append(_start("emulator", "plant_emulator",
                                   _child_args(args, spec, out / "emulator", clock) + tele + emu_inject, quiet))
            if not children[1].wait_ready(20):
                died = "emulator"
        if died is None:
            time.sleep(0.05)
            _send(bus, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
            injector = ProcessInjector([i for i in injections if not i.emulator],
                                       {c.name: c for c in [*children, *([recorder] if recorder else [])]},
                                       tele[1] if tele else None, bus,
                                       tuple(sc.bus.node_ids) if sc.bus.profile == "cia402" else ())
            injector.arm()
            t_run = time.monotonic()
            LAUNCHER_CPU["at_enable_s"], LAUNCHER_CPU["t_enable"] = cpu_seconds(), t_run
            # realtime: the run ends when the emulator's world time has covered the duration (WORLD_DONE; on the
            # world clock that is later than the wall time by the world's pauses, bounded by 1.5 x + 5 s)
            span = ((1.5 * duration + 5.0 if clock == "world" else duration + 5.0) if args.timing == "realtime"
                    else max(60.0, 20 * duration + 30))
            t_end = t_run + span
            emu = children[1] if not external else None
            pb = bar(duration, f"run {sc.name}", quiet, getattr(args, "progress", False), unit="s",
                     bar_format="{desc}: {n:.1f}/{total:g} s |{bar}| {elapsed}")
            while time.monotonic() < t_end:
                if emu is not None and emu.world_done.is_set():
                    break
                if "emulator" in injector.killed:  # no world left to cover the duration: the wall clock ends it
                    t_end = min(t_end, t_run + duration + 0.25)
                if args.timing == "lockstep" and emu.proc.poll() is not None:
                    break
                if children[0].proc.poll() is not None and "controller" not in injector.killed:
                    died = "controller"
                    break
                if emu is not None and emu.proc.poll() is not None and "emulator" not in injector.killed:
                    died = "emulator"
                    break
                time.sleep(0.02)
                pb.update(min(duration, time.monotonic() - t_run) - pb.n)  # wall time (the world's may lag)
                if emu is None and args.timing == "realtime" and time.monotonic() >= t_run + duration + 0.25:
                    break  # a real drive: wall time (plus the enabling latency, so the law covers the duration)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        _ignore_stop_signals()
        if pb is not None:
            pb.close()
        LAUNCHER_CPU["supervise_s"] = cpu_seconds()
        LAUNCHER_CPU["wall_s"] = time.monotonic() - T_START
        LAUNCHER_CPU["t_stop"] = time.monotonic()
        if injector is not None:
            injector.disarm()
            (out / "injections.json").write_text(json.dumps({"injections": [i.text for i in injections],
                                                              "events": injector.events}, indent=1) + "\n")
        _stop(children, bus, estop=died is not None or interrupted,
              odrive_nodes=tuple(sc.bus.node_ids) if sc.bus.profile == "odrive-cansimple" else (),
              cia402_nodes=tuple(sc.bus.node_ids) if sc.bus.profile == "cia402" else ())
        bus.shutdown()
        if recorder is not None:  # last: it must hear everything, then finish() the MCAP on SIGTERM
            _terminate([recorder], timeout=600)  # it may still be writing a backlog
            children.append(recorder)
        LAUNCHER_CPU["tree_wall_s"] = time.monotonic() - T_START
        LAUNCHER_CPU["tree_s"] = cpu_seconds() + cpu_seconds(children=True)
    for c in children:
        if c.proc.returncode not in (0, None) and not quiet:
            print(f"  {c.name} exited with {c.proc.returncode}: " + " | ".join(c.lines[-3:]))
    if injector is not None and injector.killed & {"controller", "emulator"}:
        if not quiet:
            print(f"killed by injection: {', '.join(sorted(injector.killed))}; logs in {out} (no report)")
        return 0 if died is None else 1
    if died is not None:
        print(f"bsm-hil: {died} stopped unexpectedly; e-stop sent, all processes stopped", file=sys.stderr)
        for c in children:
            if c.name == died:
                print("\n".join(f"  {died}: {x}" for x in c.lines[-10:]), file=sys.stderr)
        return 1
    return report(out, sc, args, spec, interrupted, external)
