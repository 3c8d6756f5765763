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

Split along its jobs: the checks before anything starts and the supervision are here; starting and stopping
a child in tools/hil/children.py, the CPU and clock of the loop in placement.py, the launcher's injections in
injector.py, the report in report.py.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from can_dbc import codec
from can_dbc.transport import BusSpecError, in_private_netns, open_bus, parse_bus_spec, send_only
from hil_contracts.rt import cpu_seconds
from hil_contracts.scenario import Scenario
from tools.hil.children import (  # noqa: F401 - stop: re-exported for callers
    Child,
    child_args,
    ignore_stop_signals,
    send,
    start,
    start_recorder,
    stop,
    stop_on_signals,
    stopped_by,
    telemetry_path,
    terminate,
)
from tools.hil.injector import ProcessInjector
from tools.hil.placement import keep_off, place_loop, resolve_clock, sched_snapshot, scheduling
from tools.hil.report import (  # noqa: F401 - join_logs, measured_series: re-exported for callers
    LAUNCHER_CPU,
    LAUNCHER_SENT,
    T_START,
    join_logs,
    measured_series,
    recorder_stats,
    report,
    write_whole,
)
from tools.progress import bar

_stop = stop  # the name tests/test_odrive.py imports
# every output of a run in OUT, removed at its start: a log this run fails to write is then missing, never an
# earlier run's read as this one's
PREVIOUS_OUTPUTS = ("injections.json", "recorder.json", "run.mcap", "hil.json", "metrics.json", "timeseries.csv",
                    "controller/controller.json", "controller/controller.npy", "emulator/emulator.json",
                    "emulator/emulator.npy")


def run_hil(args: Any, sc: Scenario) -> int:
    """Run the two processes; returns the CLI exit code (128 + the signal when one stopped it)."""
    rc = _run_hil(args, sc)
    if rc == 130 and stopped_by and stopped_by[0] != signal.SIGINT:
        return 128 + stopped_by[0]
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
        from hil_contracts.scenario import bus_load_refusal
        from tools.hil.capacity import realtime_refusal

        # the cycle must fit a real bus of bus.bitrate_bps (the drive profiles are checked at load already)
        why = bus_load_refusal(sc.bus, getattr(sc, "n", 2), sc.controller.rate_hz) or realtime_refusal(sc)
        if why is not None:
            print(f"bsm-hil: {why}", file=sys.stderr)
            return 2
    if spec.kind == "udp-netns" and not in_private_netns():
        from tools.hil.netns import NetnsError, enter_private_netns, reexec_in_private_netns

        try:  # in place where it can be (root), else re-executed inside one (tools/hil/netns.py)
            if not enter_private_netns():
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
    from tools.hil.diskspace import refusal, reserve_for_recorder
    from tools.hil.locks import lock_out

    if (why := lock_out(out)) is not None:  # one run per --out: before anything in it is touched
        print(f"bsm-hil: {why}", file=sys.stderr)
        return 2
    for stale in PREVIOUS_OUTPUTS:  # this run's outputs replace the earlier run's (never read as this run's)
        (out / stale).unlink(missing_ok=True)
    if (why := refusal(out, sc, args.timing, external)) is not None:
        print(f"bsm-hil: {why}", file=sys.stderr)
        return 2
    placement = place_loop(args, clock)  # before any child starts: the loop's CPU, claimed for this run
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
    stop_on_signals()
    sched: dict[str, Any] = {}  # the scheduler's view of the loop's processes, at the Enable and at the stop
    missing: dict[str, str] = {}  # outputs not written (a full disk), named in the run's last line
    recorder: Child | None = None
    injector: ProcessInjector | None = None
    tele: list[str] = []
    pb = None  # the progress bar over the run's duration (stderr, a TTY only, unless --progress)
    try:
        if getattr(args, "record", True):
            sock = telemetry_path(out)
            recorder = start_recorder(args, sc, spec, out, sock, quiet, clock=clock,
                                      reserve_bytes=reserve_for_recorder(sc, args.timing, external))
            keep_off(recorder, placement.cpu)
            tele = ["--telemetry", str(sock)]
            if not recorder.wait_ready(20):
                died = "recorder"
        ctrl_args = child_args(args, spec, out / "controller", clock) + tele
        loop_cpu = placement.cpu
        if loop_cpu is not None:
            ctrl_args += ["--cpu", str(loop_cpu)]
        if died is None:
            children.append(start("controller", "firmware_py", ctrl_args, quiet))
            if not children[0].wait_ready(20):
                died = "controller"
        if died is None and not external:
            emu_inject = [a for i in injections if i.emulator for a in ("--inject", i.text)]
            emu_inject += ["--cpu", str(loop_cpu)] if loop_cpu is not None else []
            children.append(start("emulator", "plant_emulator",
                                   child_args(args, spec, out / "emulator", clock) + tele + emu_inject, quiet))
            if not children[1].wait_ready(20):
                died = "emulator"
        if died is None:
            time.sleep(0.05)
            send(bus, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
            injector = ProcessInjector([i for i in injections if not i.emulator],
                                       {c.name: c for c in [*children, *([recorder] if recorder else [])]},
                                       tele[1] if tele else None, bus,
                                       tuple(sc.bus.node_ids) if sc.bus.profile == "cia402" else ())
            injector.arm()
            t_run = time.monotonic()
            LAUNCHER_CPU["at_enable_s"], LAUNCHER_CPU["t_enable"] = cpu_seconds(), t_run
            sched["start"] = sched_snapshot(children, loop_cpu)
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
        ignore_stop_signals()
        if "start" in sched:
            sched["end"] = sched_snapshot(children, loop_cpu)
        if pb is not None:
            pb.close()
        LAUNCHER_CPU["supervise_s"] = cpu_seconds()
        LAUNCHER_CPU["wall_s"] = time.monotonic() - T_START
        LAUNCHER_CPU["t_stop"] = time.monotonic()
        if injector is not None:
            injector.disarm()
            write_whole(out / "injections.json", json.dumps({"injections": [i.text for i in injections],
                                                              "events": injector.events}, indent=1) + "\n", missing)
        stop(children, bus, estop=died is not None or interrupted,
              odrive_nodes=tuple(sc.bus.node_ids) if sc.bus.profile == "odrive-cansimple" else (),
              cia402_nodes=tuple(sc.bus.node_ids) if sc.bus.profile == "cia402" else ())
        bus.shutdown()
        if recorder is not None:  # last: it must hear everything, then finish() the MCAP on SIGTERM
            terminate([recorder], timeout=600)  # it may still be writing a backlog
            children.append(recorder)
        LAUNCHER_CPU["tree_wall_s"] = time.monotonic() - T_START
        LAUNCHER_CPU["tree_s"] = cpu_seconds() + cpu_seconds(children=True)
    for c in children:
        if c.proc.returncode not in (0, None) and not quiet:
            print(f"  {c.name} exited with {c.proc.returncode}")  # (its lines, the reason among them, are above)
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
    return report(out, sc, args, spec, interrupted, external,
                  recorder_stats(out, recorder.stats) if recorder is not None else None,
                  {**placement.as_dict(), **scheduling(sched, LAUNCHER_CPU.get("t_stop", 0) - t_run)}
                  if "end" in sched else placement.as_dict(), missing)
