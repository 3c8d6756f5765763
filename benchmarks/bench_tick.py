"""The firmware's realtime path in one process, stage by stage (issue 25 items 1-2): tick work and the latency
chain without the host's scheduling in it.

The real `Firmware` (digital-1k, the compiled core), its world-clock tick source (`WorldClockTicks`: the loop of
`bsm-hil run`), the project's udp reader (`can_dbc.transport.fast_receiver`) and sender, and the telemetry
datagram to a bound Unix socket, all as `bsm-hil run` wires them; only the bus is a loopback UDP socket pair in
this process instead of the multicast group in a namespace (the same msgpack datagrams python-can's
udp_multicast carries). The emulated drive (`plant_emulator.emulator.EmulatedDrive`) closes the loop in between
ticks (not timed), paced at the control rate: encoder datagram out, one `next()` + `tick()`, torque datagram back
into the plant.

Per tick, on CLOCK_MONOTONIC (the kernel's receive stamps of both datagrams converted from epoch):
  rx -> wake        the encoder datagram queued at the controller's socket -> its reader returned it
  wake -> law start the frame's handling, the drain, the tick source's bookkeeping
  law start -> done `tick()` up to the law's end: commands, service, checks, the law (the tick work)
  done -> on bus    the torque frame encoded and sent (its kernel stamp at the receiving socket)
  rx -> on bus      the controller's whole share of sample -> applied
Prints p50/p99/p99.9 per stage in us. No timed assertion. Run it twice side by side to compare two trees
(PYTHONPATH=<other tree> python benchmarks/bench_tick.py).

--stages adds a price list of the tick's parts after each round, each called 2000 times in a row in the same
process (hot caches: a floor, not the realtime figure; the chain above is that): the udp read of one queued frame
(recvmsg + parse), its classification (decode, CRC, counter window), the encoder monitor's check, the law, the
residual monitor's step, the tick record (log row + telemetry datagram), the torque frame's encode + send, and
the codec's encode and decode alone. CPU time per call (thread_time), so a loaded host inflates less.

Usage: python benchmarks/bench_tick.py [--ticks 5000] [--config config/digital-1k.yaml] [--rounds 3] [--cpu 0]
                                       [--stages]
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import struct
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np
from can.interfaces.udp_multicast.utils import pack_message

ROOT = Path(__file__).resolve().parent.parent
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
TS = struct.Struct("@ll")


class _Multicast:
    """What can_dbc.transport.fast_receiver reads of python-can's udp_multicast (here a unicast socket)."""

    timestamp_nanosecond = True
    received_ancillary_buffer_size = socket.CMSG_SPACE(TS.size)
    received_timestamp_struct = "@ll"

    def __init__(self, sock: socket.socket) -> None:
        self._socket = sock


class LoopbackBus(can.BusABC):
    """The controller's end: receives on `rx`, sends to `dest` (python-can's udp_multicast datagrams)."""

    def __init__(self, rx: socket.socket, dest: tuple[str, int]) -> None:
        self._multicast = _Multicast(rx)
        self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._dest = dest
        self.channel_info = "bench loopback"
        super().__init__(channel="bench")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002
        self._tx.sendto(pack_message(msg), self._dest)

    def _recv_internal(self, timeout: float | None):  # noqa: ANN202 - python-can's path (the first frame)
        import select

        from can.interfaces.udp_multicast.utils import unpack_message

        sock = self._multicast._socket
        if not select.select((sock,), (), (), timeout)[0]:
            return None, False
        return unpack_message(sock.recv(4096)), False

    def shutdown(self) -> None:
        self._tx.close()
        super().shutdown()


def _udp(stamp: bool) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    if stamp:
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    return s


def one_round(config: str, ticks: int) -> dict[str, np.ndarray]:
    import msgpack

    from can_dbc import codec
    from can_dbc.transport import fast_receiver
    from firmware_py.loops import WorldClockTicks
    from firmware_py.runtime import Firmware, FirmwareConfig
    from hil_contracts.scenario import load_scenario
    from hil_contracts.telemetry import TelemetrySender, bind_receiver, decode
    from plant_emulator.emulator import EmulatedDrive

    sc = load_scenario(config)
    c = sc.controller
    ctrl_rx, sink = _udp(True), _udp(True)
    plant_tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = LoopbackBus(ctrl_rx, sink.getsockname())
    tdir = tempfile.mkdtemp(prefix="bench-tick-")
    tel_path = os.path.join(tdir, "t.sock")
    tel_rx = bind_receiver(tel_path)
    tel_rx.setblocking(False)
    fw = Firmware(c, sc.sensors.encoder_cpr, bus, FirmwareConfig(max_ticks=ticks + 100),
                  telemetry=TelemetrySender(tel_path))
    fw.io.recv = fast_receiver(bus)
    drive = EmulatedDrive(sc.plant_model, sc.plant, sc.sensors, 1.0 / c.rate_hz, 0)
    dest = ctrl_rx.getsockname()
    anc = socket.CMSG_SPACE(TS.size)
    off_ns = time.time_ns() - time.monotonic_ns()  # epoch - monotonic

    def encoder(k: int) -> None:
        c1, c2, _ = drive.encoder_for_tick(k)
        plant_tx.sendto(pack_message(can.Message(arbitration_id=codec.ENCODER_ID, is_extended_id=False,
                                                 data=codec.encode_encoder(c1, c2, k & 0xFF))), dest)

    plant_tx.sendto(pack_message(can.Message(arbitration_id=codec.ENABLE_ID, is_extended_id=False,
                                             data=codec.encode_enable(codec.REQUEST_ENABLE, 0))), dest)
    encoder(0)
    source = WorldClockTicks(fw, dead_s=10.0)  # takes the first frame; the world clock's bookkeeping as in a run
    fw.io.burst_s = 0.0  # this process' own pacing jitter on a shared host is no transport burst
    rx, bus_t, wake, done, work = (np.zeros(ticks) for _ in range(5))
    period_ns = round(1e9 / c.rate_hz)
    t_next = time.monotonic_ns()
    for k in range(1, ticks + 1):
        t_next += period_ns  # paced at the control rate: the world clock takes samples closer than T/2 for a burst
        time.sleep(max(0, t_next - time.monotonic_ns()) * 1e-9)
        source.prev_end_ns = time.monotonic_ns()  # (a run waits inside next(); here the pacing is outside it)
        encoder(k)
        t = source.next()
        if t is None:
            continue
        rx_epoch = fw.io.rx_time
        fw.tick(*t)
        try:
            data, ancdata, _, _ = sink.recvmsg(256, anc, socket.MSG_DONTWAIT)
        except BlockingIOError:
            data = None
        while True:  # the status frame, if any, too
            try:
                sink.recvmsg(256, anc, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
        done_ns = work_ns = None
        while True:  # the tick's telemetry: its law-done instant (mono_ns) and work, as the latency chain reads
            try:
                got = decode(tel_rx.recv(4096))
            except BlockingIOError:
                break
            if got is not None and got[0] == "ctrl":
                done_ns, work_ns = got[2]["mono_ns"], got[2]["work_ns"]
        if data is None or done_ns is None:
            continue
        d = msgpack.unpackb(data, raw=False)
        tq = codec.decode_torque(d["data"]) if d["arbitration_id"] == codec.TORQUE_ID else None
        if tq is None:
            continue
        drive.command(k, tq[0], tq[1])
        sec, nsec = TS.unpack(ancdata[0][2])
        i = k - 1
        rx[i] = rx_epoch * 1e9 - off_ns
        bus_t[i] = sec * 1e9 + nsec - off_ns
        wake[i], done[i], work[i] = t[0], done_ns, work_ns
    prices = _prices(fw, plant_tx, dest, sink, tel_rx, ticks) if STAGES else {}
    bus.shutdown()
    for s in (ctrl_rx, sink, plant_tx, tel_rx):
        s.close()
    ok = bus_t > 0
    rx, bus_t, wake, done, work = rx[ok], bus_t[ok], wake[ok], done[ok], work[ok]
    start = done - work
    return {"rx -> wake": wake - rx, "wake -> law start": start - wake, "law start -> done (tick work)": work,
            "done -> on bus": bus_t - done, "rx -> on bus": bus_t - rx, "events": fw.events, "prices": prices}


STAGES = False
N_PRICE = 2000


def _flush(sock: socket.socket) -> None:
    while True:
        try:
            sock.recv(4096, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return


def _prices(fw, plant_tx, dest, sink, tel_rx, ticks: int) -> dict[str, float]:  # noqa: ANN001 - the round's parts
    """Median CPU us per call of each part of the tick, N_PRICE calls each, on the round's own firmware."""
    from can_dbc import codec

    clock = time.thread_time_ns
    io, out = fw.io, {}

    def price(name: str, call, prep=None) -> None:  # noqa: ANN001
        v = []
        for i in range(N_PRICE):
            arg = prep(i) if prep is not None else None
            t0 = clock()
            call(arg)
            v.append(clock() - t0)
            if i % 100 == 99:
                _flush(sink)
                _flush(tel_rx)
        out[name] = float(np.median(v)) / 1e3

    k0 = ticks + 10
    datagrams = [pack_message(can.Message(arbitration_id=codec.ENCODER_ID, is_extended_id=False,
                                          data=codec.encode_encoder(1000 + i, -1000 - i, (k0 + i) & 0xFF)))
                 for i in range(N_PRICE)]
    frames = []

    def queued(i: int) -> None:
        plant_tx.sendto(datagrams[i], dest)
        while not select.select((io.recv.rsock if hasattr(io.recv, "rsock") else fw.bus._multicast._socket,),
                                (), (), 0.1)[0]:
            pass

    price("udp read of a queued frame (recvmsg + parse)", lambda _: frames.append(io.recv(0.0)), queued)
    price("classify it (decode, CRC, counters)", lambda i: io.handle(frames[i]), lambda i: i)
    enc = codec.encode_encoder(1000, -1000, 5)
    price("  codec decode alone", lambda _: codec.decode_encoder_checked(enc))
    mon, ctrl = fw.monitor, fw.ctrl
    q1, q2 = io.q()
    if mon is not None:
        price("encoder monitor check", lambda i: mon.check(io.sample_index + i + 1, q1, q2), lambda i: i)
    price("the law (Controller.update)", lambda i: ctrl.update((fw.k + i) * fw.period, q1, q2), lambda i: i)
    if mon is not None:
        price("residual monitor step", lambda _: mon.step(q1, q2, 0.1, -0.1))
    fw.cfg.max_ticks = fw.logged  # (the record's price without filling the log past the round)
    price("tick record: telemetry datagram (+ log row)", lambda _: fw._log(0, 0, 0, 1, 0.0001, 1))
    fw.cfg.max_ticks = fw.logged + N_PRICE
    price("tick record: log row + telemetry datagram", lambda _: fw._log(0, 0, 0, 1, 0.0001, 1))
    price("torque frame encode + send", lambda _: io.send_torque(1.2345, -0.5, 7, True))
    price("  codec encode alone", lambda _: codec.encode_torque(1.2345, -0.5, 3, 7, 1))
    price("  the send alone (datagram, syscall)", lambda _: io.send_frame(codec.TORQUE_ID, enc))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "digital-1k.yaml"))
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cpu", type=int, default=0, help="pin here at SCHED_FIFO 80 (as bsm-hil run's loop; root)")
    ap.add_argument("--stages", action="store_true", help="a hot-cache price list of the tick's parts per round")
    a = ap.parse_args()
    global STAGES
    STAGES = a.stages
    import firmware_py
    from hil_contracts.rt import setup_realtime

    print("rt:", "; ".join(setup_realtime(cpu=a.cpu)))

    print(f"bench_tick: {a.ticks} ticks x {a.rounds} rounds, {Path(a.config).name}, firmware from "
          f"{Path(firmware_py.__file__).parent.parent}")
    order = ["rx -> wake", "wake -> law start", "law start -> done (tick work)", "done -> on bus", "rx -> on bus"]
    for r in range(a.rounds):
        res = one_round(a.config, a.ticks)
        skip = a.ticks // 20  # the first 5 %: caches, the law's start
        print(f" round {r + 1}: {len(res['rx -> wake'])} ticks with a torque; events {[e for _, e in res['events']]}")
        for name in order:
            if name not in res:
                continue
            v = np.sort(res[name][skip:]) / 1e3
            print(f"   {name:30s} p50 {np.percentile(v, 50):7.2f}  p99 {np.percentile(v, 99):7.2f}  "
                  f"p99.9 {np.percentile(v, 99.9):7.2f} us")
        for name, us in res["prices"].items():
            print(f"   price: {name:46s} {us:6.2f} us CPU (median, hot)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
