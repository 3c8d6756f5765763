"""The N-joint arm's drive side over the bus (`python -m plant_emulator.arm_node`): the true arm (PlantN, the
scenario's perturbed URDF) behind the bsm-hil arm profile (can_dbc.arm_frames).

- lockstep: sample 0 goes out at the Enable; each complete, enabled answer whose echo is the last sample's
  advances the arm one control period (EmulatedDriveN, the object tools.sim.simulator_n drives) and the next
  sample goes out, so the run is bit-identical to `bsm-hil sim` of the same scenario and seed.
- realtime: world t = 0 is two periods after the Enable; sample m is taken at the schedule's instant t_m
  (m T - delay_up - jitter) and sent delay_up later on the wall clock; a torque acts delay_down after its
  frame's kernel arrival. An answer to a sample 2 or more periods older than the newest is stale (not applied);
  no complete answer for 20 ms after the first: zero torque, latched (the watchdog). World clock: a send later
  than min(T/4, 0.5 ms) pauses the world by its lateness (world time is the wall clock minus every pause), so
  an emulator or host stall is not integrated as time in which the drive held its torque (docs/hil.md).

Logged per sample (emulator.npy): t, q1..qn, dq1..dqn (the truth at the sample, as the sim's series) and the
torque acting after the answer; emulator.json has the counters.
"""

from __future__ import annotations

import dataclasses
import time

from can_dbc import arm_frames
from firmware_py.core.arm import make_model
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
from plant_emulator.plant_n import EmulatedDriveN

WATCHDOG_S = 0.020
SPIN_S = 60e-6  # wake this long before a send and spin the rest (a timer wake-up here is 20-50 us late)


class Answers:
    """Torque parts (groups, or the one FD frame) collected per echo until every part of one answer is in."""

    def __init__(self, n: int, lsb: float, lay) -> None:  # noqa: ANN001 - an arm_frames layout
        self.n, self.lsb, self.lay, self.g = n, lsb, lay, lay.parts()
        self.ids = frozenset(lay.torque_ids())
        self.parts: dict[int, dict[int, tuple[list[float], int]]] = {}
        self.counts = {"torque_ok": 0, "torque_bad": 0, "unknown_id": 0, "answers": 0, "not_enabled": 0}

    def take(self, msg) -> tuple[int, list[float], bool] | None:  # noqa: ANN001
        """(echo, torques, enabled) once an answer is complete, else None."""
        fid = msg.arbitration_id
        if fid not in self.ids:
            self.counts["unknown_id"] += 1
            return None
        d = self.lay.decode_torque(fid, bytes(msg.data), self.lsb)
        if d is None:
            self.counts["torque_bad"] += 1
            return None
        self.counts["torque_ok"] += 1
        g, vals, _, echo, flags = d
        part = self.parts.setdefault(echo, {})
        part[g] = (vals, flags)
        if len(part) < self.g:
            return None
        for e in [e for e in self.parts if (echo - e) & 0xFF < 128]:  # this one and older partial answers
            del self.parts[e]
        tau = [x for gi in range(self.g) for x in part[gi][0]][: self.n]
        enabled = all(part[gi][1] & arm_frames.FLAG_ENABLED for gi in range(self.g))
        self.counts["answers"] += 1
        return echo, tau, enabled


def main(argv: list[str] | None = None) -> int:
    args = node_args("plant_emulator.arm_node", argv)
    sc, bus = scenario_and_bus(args)
    stop = Stop()
    if sc.bus is not None:  # one ODrive axis or CiA 402 node per joint: the two-link drive families for N axes
        return _drive_bus(args, sc, bus, stop)
    c, n = sc.controller, sc.n
    period = 1.0 / c.rate_hz
    n_ticks = int(round(sc.run.duration_s * c.rate_hz)) + 1
    true = make_model("urdf", sc.plant_spec())
    limit = [pl.drive_limit if pl.drive_limit is not None else jp.torque_limit
             for jp, pl in zip(sc.joints, sc.joint_plant, strict=True)]
    scale = sc.plant.disturbance_scale
    dist = [tuple(d if scale == 1.0 else dataclasses.replace(d, amp=d.amp * scale) for d in pl.disturbance)
            for pl in sc.joint_plant]
    drive = EmulatedDriveN(true, dist, sc.plant.rate_hz, [p.q0 for p in sc.joint_plant],
                           [p.dq0 for p in sc.joint_plant], limit, sc.sensors, period, sc.run.seed)
    lay = frames(args, n)
    answers = Answers(n, c.torque_lsb, lay)
    rows: list[list[float]] = []
    info = {"timing": args.timing, "samples_sent": 0, "stale": 0, "watchdog_trips": 0, "world_pauses": 0,
            "world_paused_s": 0.0, "max_send_late_us": 0.0}
    if args.timing == "realtime":  # before "ready", as the controller and the drive nodes: mlockall takes 0.1-0.3 s,
        from hil_contracts.rt import setup_realtime  # which after the Enable delayed world t = 0 by that much

        prio = 70 if args.cpu is not None else 80  # below the controller when both share its CPU
        info["realtime_setup"] = setup_realtime(prio, args.cpu)
    print("ready", flush=True)
    while not stop.flag:  # the Enable
        msg = bus.recv(0.05)
        if msg is not None and is_enable(msg):
            break
    if args.timing == "lockstep":
        _lockstep(bus, drive, answers, n_ticks, rows, info, stop)
    else:
        _realtime(bus, drive, answers, sc, period, rows, info, stop)
    info.update(answers.counts)
    write_log(args.out, "emulator", rows, 1 + 3 * n, info)
    bus.shutdown()
    print("done", flush=True)
    return 0


def _drive_bus(args, sc, bus, stop) -> int:  # noqa: ANN001
    """The drive nodes of the scenario's bus around the true arm (plant_emulator.lockstep_n, .realtime_n)."""
    from can_dbc.transport import filter_bus
    from plant_emulator.realtime_n import RealtimeN

    emu = RealtimeN(sc, bus)
    rx_filter = filter_bus(bus, emu.profile.OWN_IDS, emu.profile.RX_IDS)
    info: dict = {"timing": args.timing, "profile": str(sc.bus.profile), "rx_filter": rx_filter}
    if args.timing == "realtime":  # before "ready": mlockall takes 0.1-0.3 s, and the drives must answer the
        from hil_contracts.rt import setup_realtime  # controller's start-up (SDO: 0.2 s each) from the Enable on

        info["realtime_setup"] = setup_realtime(70 if args.cpu is not None else 80, args.cpu)
    print("ready", flush=True)
    if args.timing == "lockstep":
        n_ticks = int(round(sc.run.duration_s * sc.controller.rate_hz)) + 1
        done = emu.run(n_ticks, stall_timeout_s=10.0, stopped=lambda: stop.flag)
        info.update(samples_sent=len(emu.rows) + (1 if emu.rows or done else 0), stale=0,
                    watchdog_trips=0, completed=done)
    else:
        info.update(emu.run_realtime(lambda: stop.flag))
    info.update(counters=emu.c.as_dict(), events=emu.events, drives=emu.profile.report(),
                answers=emu.c.torque_ok)
    write_log(args.out, "emulator", emu.rows, 1 + 3 * sc.n, info)
    bus.shutdown()
    print("done", flush=True)
    return 0


def _lockstep(bus, drive, answers, n_ticks, rows, info, stop) -> None:
    plant = drive.plant
    k = 0
    counts, _ = drive.encoder_for_tick(0)
    row = [0.0, *plant.q.tolist(), *plant.dq.tolist()]
    send_all(bus, answers.lay.encode_samples(counts, 0), answers.lay.fd)
    info["samples_sent"] += 1
    while not stop.flag:
        msg = bus.recv(0.1)
        if msg is None:
            continue
        if msg.arbitration_id in OPERATOR_IDS and operator_stop(msg):  # the run ends here
            info["operator_stop"] = operator_stop(msg)
            return
        got = answers.take(msg)
        if got is None:
            continue
        echo, tau, enabled = got
        if echo != k & 0xFF:
            info["stale"] += 1
            continue
        if not enabled:
            answers.counts["not_enabled"] += 1
            tau = [0.0] * len(tau)
        drive.command(k, tau)
        rows.append(row + plant.tau.tolist())
        k += 1
        if k >= n_ticks:
            return
        counts, _ = drive.encoder_for_tick(k)
        row = [k * drive.period, *plant.q.tolist(), *plant.dq.tolist()]
        send_all(bus, answers.lay.encode_samples(counts, k), answers.lay.fd)
        info["samples_sent"] += 1


def _realtime(bus, drive, answers, sc, period, rows, info, stop) -> None:
    plant, enc, sched = drive.plant, drive.encoder, drive.schedule
    delay_up, delay_down = sc.sensors.delay_up_s, sc.sensors.delay_down_s
    q0 = [enc.to_counts(float(x)) for x in plant.q]
    t0 = time.monotonic() + 2 * period
    epoch_off = time.time() - time.monotonic()  # kernel receive stamps are epoch seconds
    m, t_m = 0, sched.sample_time(0)
    last_answer = None
    tripped = False
    duration = sc.run.duration_s
    pause_after = min(period / 4, 0.0005)
    while not stop.flag and t_m <= duration:
        t_send = t0 + t_m + delay_up
        while True:  # answers until the next send is due
            wait = t_send - time.monotonic() - SPIN_S
            msg = bus.recv(wait) if wait > 0 else bus.recv(0.0)
            if msg is None:
                if wait <= 0:
                    break
                continue
            if msg.arbitration_id in OPERATOR_IDS and operator_stop(msg):  # E-stop / Disable: torque off, latched
                tripped = True
                info["operator_stop"] = operator_stop(msg)
                plant.torque_off()
                continue
            got = answers.take(msg)
            if got is None:
                continue
            echo, tau, enabled = got
            if (m - 1 - echo) & 0xFF >= 2:  # answers a sample 2+ periods older than the newest sent
                info["stale"] += 1
                continue
            t_arr = msg.timestamp - epoch_off - t0 if msg.timestamp else time.monotonic() - t0
            last_answer = time.monotonic()
            if not tripped:
                plant.schedule_torque(max(t_arr + delay_down, plant.t), tau if enabled else [0.0] * len(tau))
        while time.monotonic() < t_send:
            pass
        late = time.monotonic() - t_send
        info["max_send_late_us"] = max(info["max_send_late_us"], late * 1e6)
        if late > pause_after:  # the emulator (or the host) was away: the world pauses, it does not jump
            t0 += late
            info["world_pauses"] += 1
            info["world_paused_s"] += late
        if last_answer is not None and not tripped and time.monotonic() - last_answer > WATCHDOG_S:
            tripped = True
            info["watchdog_trips"] += 1
            plant.torque_off()
        if t_m > 0.0:
            plant.advance_to(t_m)
            counts = [enc.to_counts(float(x)) for x in plant.q]
        else:
            counts = q0
        send_all(bus, answers.lay.encode_samples(counts, m), answers.lay.fd)
        info["samples_sent"] += 1
        rows.append([max(t_m, 0.0), *plant.q.tolist(), *plant.dq.tolist(), *plant.tau.tolist()])
        m += 1
        t_m = sched.sample_time(m)


if __name__ == "__main__":
    raise SystemExit(main())
