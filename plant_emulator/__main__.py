"""`python -m plant_emulator`: the plant emulator process (started by `bsm-hil run`)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from can_dbc.transport import bus_report, fast_receiver, filter_bus
from hil_contracts.injection_spec import InjectionError
from hil_contracts.injection_spec import parse as parse_injection
from hil_contracts.process import (
    LogRows,
    load,
    main_guard,
    on_stop_signals,
    open_process_bus,
    process_parser,
    write_outputs,
)
from hil_contracts.rt import cpu_seconds, setup_realtime
from hil_contracts.telemetry import TelemetrySender
from plant_emulator.process import TRUTH_COLUMNS, make_emulator


def run() -> int:
    p = process_parser("plant_emulator", __doc__)
    p.add_argument("--watchdog-ms", type=float, default=20.0)
    p.add_argument("--cpu", type=int, help="pin to this CPU (the launcher puts the controller on the same one)")
    p.add_argument("--clock", choices=("world", "wall"), default="wall",
                   help="realtime: world = a stall of the emulator pauses the emulated world (nothing skipped); "
                        "wall = the world runs on through it (samples skipped; default)")
    p.add_argument("--inject", action="append", default=[], help="fault injection spec (plant_emulator/injection.py)")
    args = p.parse_args()
    sc = load(args)
    bus = open_process_bus(args.bus)
    capacity = int((sc.run.duration_s + 10.0) * sc.controller.rate_hz)  # one row per sample, plus margin
    emu = make_emulator(sc, bus, watchdog_s=args.watchdog_ms / 1000.0, max_rows=capacity,
                        telemetry=TelemetrySender(args.telemetry), world_clock=args.clock == "world")
    try:
        specs = [parse_injection(x) for x in args.inject]
        emu.set_injections(specs)
    except InjectionError as e:
        print(f"plant_emulator: {e}", file=sys.stderr)
        return 2
    print(f"emulator: rx filter: {filter_bus(bus, emu.profile.OWN_IDS, emu.profile.RX_IDS)}", flush=True)
    if hasattr(emu.profile, "refilter"):  # ODrive axes re-addressed by an Address frame: their new ids
        emu.profile.refilter = lambda: print(
            f"emulator: rx filter: {filter_bus(bus, emu.profile.OWN_IDS, emu.profile.RX_IDS)}", flush=True)
    emu.recv = fast_receiver(bus)
    on_stop_signals(emu)
    if args.timing == "realtime":
        for line in setup_realtime(priority=70, cpu=args.cpu):
            print(f"emulator: rt: {line}", flush=True)
    print(f"emulator: bus {args.bus}, profile {sc.bus.profile}, {args.timing}, plant {sc.plant.rate_hz:g} Hz, "
          f"seed {sc.run.seed}" + (f", {args.clock} clock" if args.timing == "realtime" else ""), flush=True)
    print("READY", flush=True)
    completed = True
    try:
        if args.timing == "lockstep":
            n_ticks = int(round(sc.run.duration_s * sc.controller.rate_hz)) + 1
            completed = emu.run_lockstep(n_ticks)
        else:
            profile_to = os.environ.get("BSM_HIL_EMU_PROFILE")  # a CPU profile of the loop (docs/benchmarks.md)
            if profile_to:
                import cProfile
                import time

                prof = cProfile.Profile(time.thread_time)  # CPU time: a preempted emulator costs nothing
                prof.runcall(emu.run_realtime, args.duration)
                prof.dump_stats(profile_to)
            else:
                emu.run_realtime(args.duration)  # (a duration given: it ends by itself, unless a launcher runs it)
    finally:
        bus.shutdown()
        # the truth log as it is kept (LogRows: no numpy in this process; emu.truth_rows() is the same as an array)
        write_outputs(Path(args.out), "emulator", LogRows(emu.truth, emu.rows, len(TRUTH_COLUMNS)), TRUTH_COLUMNS, {
            "counters": emu.c.as_dict(), "events": emu.events, "completed": completed,
            "profile": sc.bus.profile, **emu.report(), "injected": emu.injected, "cpu_s": cpu_seconds(),
            "bus_rx": bus_report(bus), "telemetry": {"sent": emu.telemetry.sent, "dropped": emu.telemetry.dropped}})
    return 0 if completed else 1


if __name__ == "__main__":
    sys.exit(main_guard(run))
