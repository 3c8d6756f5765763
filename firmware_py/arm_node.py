"""The N-joint arm's controller over the bus (`python -m firmware_py.arm_node`): the per-joint BSM law
(firmware_py.core.controller_n on the scenario's nominal URDF) behind the bsm-hil arm profile
(can_dbc.arm_frames); a scenario with a drive bus (`bus: {profile: odrive-cansimple | cia402}`) runs over its
nodes instead (firmware_py.arm_drive_node).

A tick runs when every encoder group of one sample has arrived (the emulator is the clock, in both timings);
its index is the sample counter unwrapped, its time index x T, so lockstep is the sim's tick for tick. Never
stale: a sample older than MAX_AGE_S at the tick (realtime, from its frames' kernel receive stamps) is not used;
a lost or stale sample is a miss (the observer coasts, nothing is sent); more than MAX_MISSED in a row, or a
non-finite torque: FAULT, zero torque with the enabled flag clear, until the run ends. Logged per tick
(controller.npy): k, q*, q'-hat, s, tau per joint, the fault flag and the tick's work.

--dry-run (before torque on a real bench): the bus is firmware_py.profiles.ListenOnlyBus, which never transmits;
the law runs from the first complete sample (no Enable needed) for --duration, and the torque it would send is
logged (controller.npy; controller.json "dry_run" counts the frames not sent).
"""

from __future__ import annotations

import math
import time

import can

from can_dbc import arm_frames
from firmware_py.arm_law import WATCH_WAKE_S, SilenceWatch, law_for
from firmware_py.core.arm import make_model
from firmware_py.core.controller_n import ControllerN
from hil_contracts import urdf_model  # noqa: F401 - registers the "urdf" arm model
from hil_contracts.arm_nodes import (
    OPERATOR_IDS,
    Stop,
    frames,
    is_enable,
    node_args,
    operator_stop,
    scenario_and_bus,
    send_all,
    write_log,
)


class Samples:
    """Encoder parts (groups, or the one FD frame) collected per sample counter until one sample is complete."""

    def __init__(self, n: int, lay) -> None:  # noqa: ANN001 - an arm_frames layout
        self.n, self.lay, self.g = n, lay, lay.parts()
        self.ids = frozenset(lay.encoder_ids())
        self.parts: dict[int, dict[int, list[int]]] = {}
        self.first_rx: dict[int, float] = {}
        self.counts = {"encoder_ok": 0, "encoder_bad": 0, "unknown_id": 0, "samples": 0}

    def take(self, msg: can.Message) -> tuple[int, list[int], float] | None:
        """(sample counter, counts, oldest part's receive time) once a sample is complete, else None."""
        fid = msg.arbitration_id
        if fid not in self.ids:
            self.counts["unknown_id"] += 1
            return None
        d = self.lay.decode_sample(fid, bytes(msg.data))
        if d is None:
            self.counts["encoder_bad"] += 1
            return None
        self.counts["encoder_ok"] += 1
        g, vals, c = d
        part = self.parts.setdefault(c, {})
        part[g] = vals
        rx = self.first_rx.setdefault(c, msg.timestamp)
        if len(part) < self.g:
            return None
        for e in [e for e in self.parts if (c - e) & 0xFF < 128]:  # this one and any older partial sample
            del self.parts[e]
            self.first_rx.pop(e, None)
        self.counts["samples"] += 1
        return c, [x for gi in range(self.g) for x in part[gi]][: self.n], rx


def main(argv: list[str] | None = None) -> int:
    args = node_args("firmware_py.arm_node", argv)
    sc, bus = scenario_and_bus(args)
    if args.dry_run:  # a real drive's bus: receive as usual, never transmit (counts what it would have sent)
        from firmware_py.profiles import ListenOnlyBus

        bus = ListenOnlyBus(bus)
    stop = Stop()
    info_rt: list[str] = []
    if args.timing == "realtime":
        from hil_contracts.rt import setup_realtime

        info_rt = setup_realtime(80, args.cpu)
    if sc.bus is not None:  # one ODrive axis or CiA 402 node per joint: the two-link drive IO for N axes
        from firmware_py import arm_drive_node

        return arm_drive_node.run(args, sc, bus, stop, info_rt)
    c, n = sc.controller, sc.n
    rad_per_count = 2.0 * math.pi / sc.sensors.encoder_cpr
    ctrl = ControllerN(c, sc.joints, make_model("urdf", sc.nominal_spec()))
    lsb = c.torque_lsb
    lay = frames(args, n)
    samples = Samples(n, lay)
    info = {"timing": args.timing, "realtime_setup": info_rt, "stale": 0, "lost": 0, "misses": 0, "fault": None,
            "operator_stop": None, "torque_sent": 0}
    law = law_for(sc, ctrl, args.timing == "realtime", info, args.dry_run)
    print("ready", flush=True)
    enabled = args.dry_run  # a dry run needs no Enable: it runs the law from the first complete sample
    n_ticks = int(round(sc.run.duration_s * c.rate_hz)) + 1 if args.dry_run else None
    last_c, tx, seen = -1, 0, 0
    watch = SilenceWatch() if args.timing == "realtime" else None  # lockstep has no time: the emulator waits
    last_k = int(round(sc.run.duration_s * c.rate_hz))
    while not stop.flag:
        # (after the run's last tick the emulator has ended: its silence until the launcher's Disable is no fault)
        watching = watch is not None and law.started and not law.faulted and law.k < last_k
        t_wait = time.monotonic()
        timeout = WATCH_WAKE_S if watching else 0.1
        msg = bus.recv(timeout)
        if watching and watch.after(t_wait, timeout, msg, samples.counts["samples"] != seen):
            law.fault(watch.why())  # zero torque, the enabled flag clear, echoing the last sample
            send_all(bus, lay.encode_torques([0.0] * n, lsb, tx, max(last_c, 0), 0), lay.fd)
            tx += 1
        seen = samples.counts["samples"]
        if msg is None:
            continue
        if not enabled:
            enabled = is_enable(msg)
            continue
        if msg.arbitration_id in OPERATOR_IDS:
            why = operator_stop(msg)
            if why is not None and not law.faulted:  # zero torque, enabled flag clear, until the run ends (no
                law.faulted, info["operator_stop"] = True, f"{why} at tick {law.k}"  # fault: the launcher's Disable)
            continue
        got = samples.take(msg)
        if got is None:
            continue
        t_work = time.perf_counter()
        cnt, counts, rx = got
        gap = 1 if last_c < 0 else (cnt - last_c) & 0xFF
        if gap == 0 or gap > 128:  # a repeat or an old sample
            info["stale"] += 1
            continue
        last_c = cnt
        tau = law.sample(gap, rx, [x * rad_per_count for x in counts])
        if tau is None:
            continue
        flags = 0 if law.faulted else arm_frames.FLAG_ENABLED
        send_all(bus, lay.encode_torques(tau, lsb, tx, cnt, flags), lay.fd)
        tx += 1
        info["torque_sent"] += 1
        law.log(tau, t_work)
        if n_ticks is not None and info["torque_sent"] >= n_ticks:  # a dry run ends after its duration of ticks
            break
    info.update(samples.counts)
    if args.dry_run:
        info["dry_run"] = {"frames_not_sent": bus.would_send, "last": {hex(i): d.hex() for i, d in bus.last.items()}}
    info["plausibility"] = law.plausibility_report()
    info["silence_watch"] = watch.report() if watch is not None else None
    write_log(args.out, "controller", law.rows, 4 * n + 3, info)
    bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
