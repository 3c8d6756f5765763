"""`python -m firmware_py`: the controller firmware process (started by `bsm-hil run`).

`--dry-run` listens to a real bus (e.g. `--bus socketcan:can0`), decodes, runs the observer and the
law and logs the torque it would send (controller.npy tau1/tau2, controller.json "dry_run"), but
never transmits a frame (docs/deploy.md). The law runs from the first complete sample, without an
Enable frame and without bringing any drive up.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from can_dbc.transport import bus_report, fast_receiver, filter_bus
from firmware_py.loops import ClockMode
from firmware_py.runtime import STATE_NAMES, TICK_COLUMNS, Firmware, FirmwareConfig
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
from hil_contracts.scenario import ConfigError
from hil_contracts.telemetry import TelemetrySender


def run() -> int:
    p = process_parser("firmware_py", __doc__)
    p.add_argument("--cpu", type=int, help="pin to this CPU")
    p.add_argument("--max-missed", type=int, default=2, help="encoder misses in a row that fault (default 2)")
    p.add_argument("--max-age-ms", type=float, default=2.0, help="an encoder sample older than this is stale")
    p.add_argument("--max-skipped", type=int, default=10,
                   help="control periods lost to one host stall that fault (OVERRUN_LIMIT; default 10)")
    p.add_argument("--clock", choices=("world", "wall"), default="wall",
                   help="realtime: world = the emulator is the clock (ticks on samples, misses counted from the "
                        "samples' counters); wall = fixed-rate wall clock (a real drive; default)")
    p.add_argument("--dead-ms", type=float, default=50.0,
                   help="world clock: a silence observed awake for this long means the emulator is dead (FAULT)")
    p.add_argument("--dry-run", action="store_true", help="listen, decode, run the law, log the torque; never send")
    args = p.parse_args()
    for name, v in (("--max-missed", args.max_missed), ("--max-skipped", args.max_skipped),
                    ("--max-age-ms", args.max_age_ms), ("--dead-ms", args.dead_ms)):
        if not v > 0:
            raise ConfigError(f"{name}: must be > 0 (got {v})")
    sc = load(args)
    bus = open_process_bus(args.bus)
    capacity = int((sc.run.duration_s + 10.0) * sc.controller.rate_hz)  # the run, plus the stop margin
    fw = Firmware(sc.controller, sc.sensors.encoder_cpr, bus,
                  FirmwareConfig(max_missed=args.max_missed, max_age_s=args.max_age_ms * 1e-3,
                                 max_skipped=args.max_skipped, max_ticks=capacity),
                  telemetry=TelemetrySender(args.telemetry), profile=sc.bus, dry_run=args.dry_run)
    on_stop_signals(fw)
    rt = setup_realtime(cpu=args.cpu) if args.timing == "realtime" else ["lockstep: no real-time setup needed"]
    for line in rt:
        print(f"firmware: rt: {line}", flush=True)
    print(f"firmware: bus {args.bus}, profile {sc.bus.profile}, {args.timing}, {sc.controller.rate_hz:g} Hz, "
          f"law {sc.controller.law}{', DRY RUN (never transmits)' if args.dry_run else ''}", flush=True)
    print(f"firmware: rx filter: {filter_bus(bus, fw.io.OWN_IDS, fw.io.RX_IDS)}", flush=True)
    if not args.dry_run:
        fw.io.recv = fast_receiver(bus)
    clock = ClockMode(args.clock)
    sync_master = getattr(fw.io, "sync_master", False) and not args.dry_run
    if clock is ClockMode.WORLD and hasattr(fw.io, "use_world_clock"):
        fw.io.use_world_clock()  # ODrive in emulation: the emulator skips no estimate pair on the world clock
    if clock is ClockMode.WORLD and not fw.io.has_counter and not sync_master:
        print(f"firmware: clock: profile {sc.bus.profile} has no sample counter: a paused world cannot be told "
              "from lost samples; wall clock", flush=True)
        clock = ClockMode.WALL
    if args.timing == "realtime":
        print(f"firmware: clock: {clock.value}" + (
            " (SYNC master: the world advances one period per SYNC; our own stalls pause it; the TPDO wait and the "
            "heartbeat watch count only time awake)" if clock is ClockMode.WORLD and sync_master else
            f" (emulator-dead bound {args.dead_ms:g} ms)" if clock is ClockMode.WORLD else ""), flush=True)
    print("READY", flush=True)
    t0 = time.time()
    try:
        if args.timing == "realtime":
            fw.run_realtime(duration_s=args.duration if args.dry_run else None, clock=clock,
                            dead_s=args.dead_ms * 1e-3)  # a dry run may end by itself
        else:
            fw.run_lockstep()
    finally:
        extra = {}
        if args.dry_run:
            extra["dry_run"] = {"frames_not_sent": fw.bus.would_send,
                                "last_frames_not_sent": {f"0x{k:03x}": v.hex() for k, v in fw.bus.last.items()}}
            print(f"firmware: dry run: {fw.bus.would_send} frames NOT sent; {fw.logged} ticks of the law logged",
                  flush=True)
        fw.send_final_zero()
        bus.shutdown()
        # the tick log as it is kept (LogRows: no numpy in this process; fw.tick_rows() is the same rows as an array)
        write_outputs(Path(args.out), "controller", LogRows(fw.log, fw.logged, len(TICK_COLUMNS)), TICK_COLUMNS, {
            "counters": fw.counters.as_dict(), "overruns": fw.clock.overruns if fw.clock else 0,
            "final_state": STATE_NAMES[fw.state], "fault_bits": fw.fault_bits, "events": fw.events,
            "rt_setup": rt, "started": t0, "clock": clock.value if args.timing == "realtime" else "lockstep",
            "own_stalls": getattr(fw.ticks, "stalls", [])[:5000],
            "own_stalls_total": len(getattr(fw.ticks, "stalls", [])), "cpu_s": cpu_seconds(), "bus_rx": bus_report(bus),
            "telemetry": {"sent": fw.telemetry.sent, "dropped": fw.telemetry.dropped},
            "barrier_hits": fw.ctrl.barrier_hits, "period_s": fw.period, "profile": fw.profile,
            "plausibility": None if fw.monitor is None else {
                "residual_max": fw.monitor.st.residual_max, "residual_limit": list(fw.monitor.lim),
                "implausible_samples": fw.monitor.st.implausible, "max_accel": list(fw.monitor.amax),
                "max_speed": list(fw.monitor.vmax)},
            **({"drive_io": fw.io.report()} if hasattr(fw.io, "report") else {}), **extra})
    return 0


if __name__ == "__main__":
    sys.exit(main_guard(run))
