"""The N-joint arm's controller over a drive bus, one node per joint (`python -m firmware_py.arm_node` of a scenario
with `bus: {profile: odrive-cansimple | cia402}`, hil_contracts.arm_bus): the per-joint law
(firmware_py.core.controller_n) behind the two-link drive IO, which takes N axes (firmware_py.profiles.OdriveBusIO,
firmware_py.cia402_io.Cia402BusIO: one module per drive family, not a copy for N).

- ODrive CAN Simple: on the operator's Enable, Clear_Errors -> CLOSED_LOOP_CONTROL -> torque mode per axis; ready
  once every heartbeat shows closed loop; a tick on each complete set of Get_Encoder_Estimates (the drives are the
  clock); one Set_Input_Torque per axis, which feeds each axis' watchdog. No counter on this bus: against the
  emulator the n-th set is sample n (world clock: a silence is a pause, never a loss).
- CiA 402: this controller is the master and the bus's clock: NMT, SDO set-up (CST, cycle, PDO mapping, rated
  torque, heartbeats), the 402 state machine over RPDO1, then per period SYNC -> every node's TPDO1 -> the law
  -> RPDO1 per node; the master's heartbeat; an EMCY, a lost heartbeat or a node leaving OPERATION ENABLED
  faults it in one line naming the node.

Tick policy and log are firmware_py.arm_law's (as over the bsm-hil arm profile): row k is sample k, k = 0 the
first sample the law used, which is the emulator's sample 0 (ODrive: the first estimates after every axis is
armed; CiA 402: the first SYNC after every node is OPERATION ENABLED). A drive-management fault (start-up timeout,
EMCY, ...) is one line on stderr and controller.json's "fault"; the drives are shut down (zero torque first).
"""

from __future__ import annotations

import sys
import time
from typing import Any

from can_dbc import codec
from can_dbc.transport import filter_bus
from firmware_py.arm_law import MAX_MISSED, WATCH_WAKE_S, SilenceWatch, law_for
from firmware_py.bus_io import Counters
from firmware_py.core.arm import make_model
from firmware_py.core.controller_n import ControllerN
from hil_contracts.arm_nodes import write_log

_WAITING, _ENABLED, _FAULT = codec.STATE_WAITING_ENCODER, codec.STATE_ENABLED, codec.STATE_FAULT
MASTER_HB_S = 0.05  # CiA 402: this master's heartbeat period (the drives' consumer time is 100 ms)
WORLD_DEAD_S = 0.05  # CiA 402, world clock: no answer to a SYNC for this long observed awake: a miss
OWN_STALL_S = 0.0005  # a tick's wake-up later than this is our own stall (firmware_py.loops' figure)


def drive_io(sc: Any, bus: Any, event: Any, period: float, dry_run: bool = False) -> Any:
    """The drive family's IO for the scenario's N nodes (the two-link classes, N axes)."""
    b = sc.bus
    if b.profile == "cia402":
        from firmware_py.cia402_io import Cia402BusIO

        return Cia402BusIO(bus, Counters(), b, event, dry_run=dry_run, period_s=period,
                           torque_limit=tuple(j.torque_limit for j in sc.joints))
    from firmware_py.profiles import OdriveBusIO

    return OdriveBusIO(bus, Counters(), b, event, dry_run=dry_run, period_s=period)


def run(args: Any, sc: Any, bus: Any, stop: Any, info_rt: list[str]) -> int:
    c, n = sc.controller, sc.n
    period = 1.0 / c.rate_hz
    realtime = args.timing == "realtime"
    events: list[tuple[float, str]] = []
    io = drive_io(sc, bus, lambda text: events.append((time.time(), text)), period, args.dry_run)
    cia = sc.bus.profile == "cia402"
    rx_filter = filter_bus(bus, io.OWN_IDS, io.RX_IDS)
    if not realtime:
        io.period_s = None  # lockstep has no time: a set of frames is never indexed by its receive times
        io.lockstep = True
    elif not cia:
        io.use_world_clock()  # the emulator skips no sample (its stalls pause its world): the n-th set is sample n
    else:  # world clock (emulation): the n-th answer of every node is SYNC n's; a late answer is a world pause
        io.world, io.answer_wait_s = True, WORLD_DEAD_S
    info: dict[str, Any] = {"timing": args.timing, "profile": str(sc.bus.profile), "nodes": list(sc.bus.node_ids),
                            "realtime_setup": info_rt, "rx_filter": rx_filter, "stale": 0, "lost": 0, "misses": 0,
                            "fault": None, "operator_stop": None, "torque_sent": 0}
    law = law_for(sc, ControllerN(c, sc.joints, make_model("urdf", sc.nominal_spec())), realtime, info, args.dry_run)
    print("ready", flush=True)
    state, k0, last_index = _WAITING, None, -1
    # ODrive, realtime: the estimates are the clock; none for DEAD_S observed awake is a fault (CiA 402: the
    # master waits answer_wait_s awake for its SYNC's answers; MAX_MISSED SYNCs so unanswered in a row fault)
    watch = SilenceWatch() if realtime and not cia else None
    silence: str | None = None
    silent_run = silent_seen = 0  # CiA 402: SYNCs unanswered in a row, and the IO's count at the last cycle
    clock = None
    next_hb = next_feed = 0.0
    zeros = [0.0] * n
    n_dry = int(round(sc.run.duration_s * c.rate_hz)) + 1
    while not stop.flag:
        if cia and realtime and io.started:  # the master's cycle: SYNC at the tick, then every node's TPDO1
            if clock is None or io.reanchor:  # (again after the blocking SDO start-up)
                from hil_contracts.rt import FixedRateClock

                io.reanchor = False
                clock = FixedRateClock(period, spin_s=0.0)
            timing = clock.wait()
            late_ns = timing.woke_ns - timing.deadline_ns + timing.missed * clock.period_ns
            if late_ns > OWN_STALL_S * 1e9:  # our own stall: the world waited for our SYNC; its grid restarts here
                io.own_stall(late_ns * 1e-9, timing.woke_ns * 1e-9)
                clock.next_ns = timing.woke_ns + clock.period_ns
            io.cycle(timing.deadline_ns)
            clock.next_ns += io.world_wait_ns  # the answers came late (the world paused): the grid moves with it
            # the master's silence watch: SYNCs left unanswered for answer_wait_s awake each, MAX_MISSED in a row
            # once the law runs, are silent nodes (or a dead emulator): a fault (before, only the heartbeats')
            silent_run = silent_run + io.silent_cycles - silent_seen if io.silent_cycles > silent_seen else (
                0 if io.fresh else silent_run)
            silent_seen = io.silent_cycles
            if silent_run >= MAX_MISSED and state == _ENABLED and law.started and not law.faulted:
                silence = (f"ENCODER_TIMEOUT: no answer to {silent_run} SYNCs in a row, "
                           f"{io.answer_wait_s * 1e3:g} ms each observed awake (the nodes or the emulator are silent)")
        else:
            watching = watch is not None and state == _ENABLED and law.started and not law.faulted
            t_wait = time.monotonic()
            timeout = min(period, WATCH_WAKE_S) if io.started else 0.02
            msg = io.recv(timeout)
            if msg is not None:
                io.handle(msg)
                io.drain()
            if watching and watch.after(t_wait, timeout, msg, io.fresh):
                silence = watch.why()
        if io.enable_request >= 0:
            if io.enable_request == codec.REQUEST_ENABLE and state == _WAITING:
                io.enable_wanted = True
            elif io.enable_request == codec.REQUEST_DISABLE:
                io.enable_wanted = False
                if info["operator_stop"] is None and state == _ENABLED:
                    info["operator_stop"] = f"DISABLED at tick {law.k}"
                law.faulted = True  # zero torque from now on (the drives are shut down by service())
            io.enable_request = -1
        if io.estop and info["operator_stop"] is None:
            info["operator_stop"] = f"ESTOP at tick {law.k}"
            law.faulted = True
        why = io.service(state) or silence
        silence = None
        if why is not None and state != _FAULT:
            state = _FAULT
            if law.k >= n_dry - 1:  # after the run's last tick (the emulator has ended: its heartbeats stop)
                events.append((time.time(), f"after the run's end: {why}"))
            else:
                law.fault(why)
                print(f"firmware_py.arm_node: {why}", file=sys.stderr, flush=True)
            io.service(_FAULT)  # shut the drives down now: zero torque first
        if cia and io.started and time.monotonic() >= next_hb:
            io.send_status(state, 0, 0, 0)  # the master's heartbeat (the nodes' consumer 0x1016 watches it)
            next_hb = time.monotonic() + MASTER_HB_S
        fresh = io.fresh
        io.fresh = False
        if state == _FAULT or not io.ready:
            if cia and io.started and (fresh or realtime):  # the controlwords of the 402 state machine (RPDO1)
                io.send_torques(zeros, False)
            elif io.started and realtime and time.monotonic() >= next_feed:  # ODrive: zero torque feeds the
                io.send_torques(zeros, False)  # watchdog of the axes already in closed loop while others come up
                next_feed = time.monotonic() + period
            continue
        if not fresh:
            continue  # a miss: nothing is sent (each drive holds its last torque; its watchdog watches)
        t_work = time.perf_counter()
        if k0 is None:
            k0 = io.sample_index if cia else 0  # CiA 402: the first SYNC all nodes answered enabled is sample 0
            state = _ENABLED
        index = io.sample_index - k0
        if last_index < 0:
            law.k = index - 1  # sets before the drives were ready are not the law's misses
        gap = index - (law.k if last_index < 0 else last_index)
        if gap <= 0:
            info["stale"] += 1
            continue
        last_index = index
        tau = law.sample(gap, 0.0 if cia else io.rx_time, list(io.q()))  # CiA 402: the answer to our SYNC
        if tau is None:
            continue
        io.send_torques(tau, not law.faulted)
        info["torque_sent"] += 1
        law.log(tau, t_work)
        if args.dry_run and info["torque_sent"] >= n_dry:  # a dry run ends after its duration of ticks
            break
    if io.started:
        io.enable_wanted = False
        io.service(_WAITING)  # the drives off before the log: zero torque, IDLE / disable operation
    info.update(events=events, counters=io.c.as_dict(), drive_io=io.report() if hasattr(io, "report") else {})
    info["plausibility"] = law.plausibility_report()
    info["silence_watch"] = watch.report() if watch is not None else None
    write_log(args.out, "controller", law.rows, 4 * n + 3, info)
    bus.shutdown()
    return 0
