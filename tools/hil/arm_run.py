"""`bsm-hil run` of an N-joint scenario: firmware_py.arm_node and plant_emulator.arm_node as two processes that
meet only on the bus (the bsm-hil arm profile, can_dbc.arm_frames), then the outputs of `sim` (metrics.json,
timeseries.csv, the summary) from their logs plus hil.json (both processes' counters, the bus load, the tick
work).

The series is the sim's (tools.sim.simulator_n): row k holds the truth at tick k's sample (the emulator's log),
the controller's q*, q'-hat and s of tick k, and the torque acting after its answer, so a lockstep run's series
equals `sim`'s bit for bit (tests/test_arm_bus.py). In realtime row k is sample k, the answer to it if one came.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from can_dbc import arm_frames, codec
from can_dbc.bus_load import MAX_LOAD
from can_dbc.transport import BusSpecError, open_bus, parse_bus_spec, send_only
from tools.hil import arm_inject
from tools.hil.arm_drive_bus import drive_layout
from tools.hil.arm_record import start_recorder, stop_recorder

ROOT = Path(__file__).resolve().parent.parent.parent


def _layout(args: Any, sc: Any) -> Any:
    return drive_layout(sc) or arm_frames.layout(sc.n, arm_frames.FD if getattr(args, "can_fd", False)
                                                 else arm_frames.GROUPS)


def refusal(sc: Any, timing: str, lay: Any = None) -> str | None:
    """One line why this scenario cannot go over its bus (the bsm-hil arm profile, or its drive nodes), else None."""
    drives = drive_layout(sc)
    if drives is not None:  # one ODrive axis / CiA 402 node per joint: the load of this run's rate (--ctrl-hz)
        return drives.refusal(sc.controller.rate_hz)
    why = arm_frames.torque_range_problem([j.name for j in sc.joints], [j.torque_limit for j in sc.joints],
                                          sc.controller.torque_lsb)
    if why is None and timing == "realtime":
        lay = lay or arm_frames.layout(sc.n)
        load = lay.bus_load(sc.controller.rate_hz)
        if load > MAX_LOAD:
            why = (f"controller.rate_hz: {sc.n} joints at {sc.controller.rate_hz:g} Hz take {load:.0%} of a "
                   f"1 Mbit/s bus with the bsm-hil groups (over {MAX_LOAD:.0%}); lower the rate, or --can-fd")
    return why


def _start(module: str, args: Any, sc: Any, out: Path, bus: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", module, "--config", str(sc.source), "--bus", bus, "--timing", args.timing,
           "--out", str(out), "--seed", str(sc.run.seed), "--duration", repr(sc.run.duration_s),
           "--law", sc.controller.law, "--ctrl-hz", repr(sc.controller.rate_hz),
           *(["--cpu", str(args.cpu)] if getattr(args, "cpu", None) is not None else []),
           *(["--can-fd"] if getattr(args, "can_fd", False) else [])]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    line = p.stdout.readline() if p.stdout else ""
    if line.strip() != "ready":
        p.kill()
        raise RuntimeError(f"{module} did not start (exit {p.wait()})")
    return p


def run_arm(args: Any, sc: Any) -> int:
    try:
        spec = parse_bus_spec(args.bus)
    except BusSpecError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 2
    if getattr(args, "drive", "emulated") == "external":
        print("bsm-hil: --drive external: not available for an N-joint arm yet (the emulator only; docs/arm.md)",
              file=sys.stderr)
        return 2
    injections, why = arm_inject.check(args, sc)  # the launcher's injections; the emulator's refused by name
    if why is not None:
        print(f"bsm-hil: {why}", file=sys.stderr)
        return 2
    lay = _layout(args, sc)
    if (why := refusal(sc, args.timing, lay)) is not None:
        print(f"bsm-hil: {why}", file=sys.stderr)
        return 2
    if spec.kind == "udp-netns":
        from tools.hil.netns import ensure_private_netns

        argv = [*sys.argv[1:], *([] if "--bus" in sys.argv else ["--bus", str(spec)])]
        if (rc := ensure_private_netns("tools.cli", argv, "bsm-hil")) is not None:
            return rc
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if args.quiet else print
    duration = sc.run.duration_s
    say(f"bsm-hil run: {sc.name}, {sc.n} joints, law {sc.controller.law}, {sc.controller.rate_hz:g} Hz, "
        f"{args.timing}, bus {spec} ("
        + (lay.words(sc.controller.rate_hz) if hasattr(lay, "words") else "bsm-hil arm profile, "
           + ("one CAN FD frame" if lay.fd else f"{lay.parts()} frame groups") + " each way, "
           f"{lay.bus_load(sc.controller.rate_hz):.0%} of 1 Mbit/s") + f"), {duration:g} s")
    try:
        bus = open_bus(spec)
        send_only(bus)
    except BusSpecError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 2
    procs: list[subprocess.Popen] = []
    recorder, rec_stats, injector = None, None, None
    try:
        recorder = start_recorder(args, sc, spec, out, args.quiet)  # before the nodes: it hears every frame
        procs.append(_start("firmware_py.arm_node", args, sc, out / "controller", str(spec)))
        procs.append(_start("plant_emulator.arm_node", args, sc, out / "emulator", str(spec)))
        time.sleep(0.05)
        t0 = time.monotonic()
        bus.send(_operator(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0)))
        injector = arm_inject.start(injections, procs, recorder, bus, sc)
        span = duration + 10.0 if args.timing == "realtime" else max(60.0, 40 * duration + 30)
        if args.timing == "realtime" and hasattr(lay, "words"):  # a drive bus on the world clock may run slower
            span = 2.0 * duration + 10.0  # than the wall (its pauses: hil.json wall_s, world_paused_s)
        while procs[1].poll() is None:  # the emulator ends by itself once the world covered the duration
            if procs[0].poll() is not None:  # the controller died: E-stop first (the drives zero their torque)
                bus.send(_operator(codec.ESTOP_ID, codec.encode_estop(codec.Source.OPERATOR, 0, 0)))
                if injector is None or "controller" not in injector.killed:
                    print(f"bsm-hil: the controller exited ({procs[0].returncode}) during the run; E-stop sent",
                          file=sys.stderr)
                break
            if time.monotonic() - t0 > span:
                say(f"bsm-hil run: the emulator did not finish in {span:g} s; stopping")
                break
            time.sleep(0.02)
        wall = time.monotonic() - t0
    except KeyboardInterrupt:
        wall = float("nan")
    except RuntimeError as e:
        print(f"bsm-hil: {e}", file=sys.stderr)
        return 1
    finally:
        inj = arm_inject.finish(injector, out)
        try:
            bus.send(_operator(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1)))  # zero torque first
            time.sleep(0.05)
        except Exception:  # noqa: BLE001 - a bus that failed must not keep the children running
            pass
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        bus.shutdown()
        rec_stats = stop_recorder(recorder, out)  # last: it finishes run.mcap
    if inj is not None and set(inj["killed"]) & {"controller", "emulator"}:
        say(f"killed by injection: {', '.join(inj['killed'])}; logs in {out} (no report)")
        return 0
    return _report(args, sc, out, wall, say, str(spec), lay, rec_stats, inj)


def _operator(fid: int, data: bytes) -> Any:
    import can

    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _report(args: Any, sc: Any, out: Path, wall: float, say: Any, bus: str, lay: Any,
            rec_stats: dict[str, Any] | None = None, injections: dict[str, Any] | None = None) -> int:
    from tools.sim.report import write_sim_outputs
    from tools.sim.simulator_n import SimResultN

    try:
        ctl = np.load(out / "controller" / "controller.npy")
        emu = np.load(out / "emulator" / "emulator.npy")
        info_c = json.loads((out / "controller" / "controller.json").read_text())
        info_e = json.loads((out / "emulator" / "emulator.json").read_text())
    except (OSError, ValueError) as e:
        print(f"bsm-hil: the processes left no log ({e})", file=sys.stderr)
        return 1
    if len(emu) == 0:  # the drives never armed (a drive bus' start-up failed): nothing ran to judge
        print(f"bsm-hil: the emulator took no sample (controller fault: {info_c.get('fault')})", file=sys.stderr)
        return 1
    res = SimResultN(sc, series(sc.n, ctl, emu), tuple(0 for _ in range(sc.n)),
                     int(ctl[:, 4 * sc.n + 1].max()) if len(ctl) else 0, wall)
    summary = write_sim_outputs(out, {sc.controller.law: res}, plots=not args.no_plots)
    work = ctl[:, -1] if len(ctl) else np.zeros(1)
    hil = {"bus": bus, "profile": lay.label() if hasattr(lay, "label") else
           "bsm-hil (N-joint, " + ("CAN FD)" if lay.fd else "groups)"),
           "timing": args.timing, "joints": sc.n, "frame_groups": lay.parts(),
           "bus_load_1mbit": lay.bus_load(sc.controller.rate_hz), "wall_s": wall,
           "ticks": int(len(ctl)), "samples": int(len(emu)),
           "tick_work_us": {"median": float(np.median(work)), "p99": float(np.percentile(work, 99)),
                            "max": float(work.max())},
           "controller": info_c, "emulator": info_e, "recorder": rec_stats, "injections": injections}
    metrics = json.loads((out / "metrics.json").read_text())
    fault = info_c.get("fault")
    covered = len(emu) / sc.controller.rate_hz
    held = metrics["all_constraints_held"] and fault is None and covered >= sc.run.duration_s
    hil.update(verdict="HELD" if held else "NOT HELD", duration_covered_s=covered)
    (out / "hil.json").write_text(json.dumps(hil, indent=1) + "\n")
    say(summary)
    say(f"controller: {len(ctl)} ticks, {info_c['lost']} lost, {info_c['stale']} stale, fault {fault}; emulator: "
        f"{info_e['samples_sent']} samples, {info_e['stale']} stale answers, {info_e['watchdog_trips']} watchdog "
        f"trips; tick work median {hil['tick_work_us']['median']:.0f} us, max {hil['tick_work_us']['max']:.0f} us")
    say(f"{'HELD' if held else 'NOT HELD'}: wrote metrics.json, timeseries.csv, hil.json"
        + (", run.mcap" if rec_stats else "") + f" to {out}")
    if getattr(args, "no_fail", False):
        return 0
    return 0 if held else 1


def series(n: int, ctl: np.ndarray, emu: np.ndarray) -> np.ndarray:
    """The sim's series (t, q, dq, q*, q'-hat, s, tau per joint) from the two logs, row k = tick k."""
    rows = []
    by_k = {int(r[0]): r for r in ctl}
    last = np.zeros(3 * n)
    for k, e in enumerate(emu):
        c = by_k.get(k)
        if c is not None:
            last = c[1: 1 + 3 * n]
        rows.append(np.concatenate((e[: 1 + 2 * n], last, e[1 + 2 * n: 1 + 3 * n])))
    return np.array(rows).reshape(-1, 1 + 6 * n)


os.environ.setdefault("PYTHONUNBUFFERED", "1")
