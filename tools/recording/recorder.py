"""The recorder: its own process on the bus, writing every frame and the telemetry side channel to MCAP.

Like a bus analyser it only listens: every frame of every node, in both directions, lands on
`/can/rx` (and decoded on `/can/<Message>`); the controller's per-tick internals and the
emulator's ground truth arrive as Unix datagrams on the telemetry socket it binds
(hil_contracts/telemetry.py), which the senders never block on.

Why two processes: receiving must never wait for the MCAP writer (JSON formatting and chunk
compression), and within one Python process every socket call of the receive thread would hand
the GIL to the writer and wait for it back. So the receive process (SCHED_FIFO, below the
controller and the emulator) only stamps each frame and datagram and streams it, packed, over a
pipe to a writer process (normal priority) that formats JSON and writes the MCAP file. When the
writer falls behind, the pipe (1 MiB) and then the receive process's memory hold the backlog;
the kernel socket buffers (enlarged with SO_RCVBUF(FORCE)) cover the receive process's own
pauses. Data are received in batches (RX_BATCH_S): a wake-up per frame costs more than the frame.

`python -m tools.recording.recorder --bus SPEC --out F.mcap [--telemetry PATH] [--duration S]` prints READY
once it listens; SIGINT/SIGTERM drain the sockets, and the writer finish()es the file. If the
receive process dies, the writer sees the pipe close and still finishes the file; if both are
killed, the file is readable up to its last complete chunk (`bsm-hil recover`).

(Over 400 lines on purpose: the receive loop, its sockets and its stop path are one hot loop that must be read
together.)
"""

from __future__ import annotations

import argparse
import collections
import datetime
import fcntl
import hashlib
import json
import os
import platform
import resource
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from can_dbc import codec
from hil_contracts.args import OneLineParser
from hil_contracts.lifetime import die_with_parent
from tools import recording as ml
from tools.recording.host import (
    BUS_RCVBUF,
    F_SETPIPE_SZ,
    PIPE_SIZE,
    SO_TIMESTAMPNS,
    TELEMETRY_RCVBUF,
    TIMESPEC,
    bus_socket,
    enlarge_rcvbuf,
    listen_socket,
    raise_priority,
    raise_unix_qlen,
    realtime_minus_monotonic_ns,
    udp_drops,
    versions,
)
from tools.recording.pipe import (
    K_DGRAM,
    K_END,
    K_META,
    K_NOTE,
    PIPE_REC,
    STATS_LINE,
    parse_nodes,
    pipe_frame,
    pipe_frame_fields,
    pipe_record,
)
from tools.recording.rx_ns import FloatSource, ns_reader

RX_BATCH_S = 0.002           # the receive thread gathers a batch this long between drains (senders hold ~8 ms)
RX_BATCH_LONG_S = 0.005      # ... when net.unix.max_dgram_qlen was raised (private namespace): fewer wake-ups
# ... and in a realtime run (the launcher's --meta timing=realtime): the senders' queues hold ~160 datagrams each,
# 160 ms at 1 kHz, and the bus socket 32 MiB, so 20 ms batches leave 140 ms for the receive process's own pauses;
# a wake-up costs ~30-60 us of CPU on this VM (bench_record_price.py), 200 a second at 5 ms. The live view and the
# status line then lag the bus by at most this batch plus the writer's 3 ms hold-back.
RX_BATCH_REALTIME_S = 0.02
STOP_TIMEOUT_S = 600.0       # how long stop() waits for the writer to work off its backlog


class Recorder:
    """The receive side: sockets -> packed records -> pipe -> the writer process (`python -m tools.recording.recorder
    --writer`). start(), then stop(), which returns the merged statistics once the file is finished."""

    def __init__(self, out: str | Path, bus: Any | None, channel: str = "can0", telemetry: socket.socket | None = None,
                 dbc: str | Path | None = None, encoder_cpr: int | None = None,
                 run_metadata: dict[str, dict[str, str]] | None = None, chunk_size: int = ml.CHUNK_SIZE,
                 bus_rcvbuf: int = BUS_RCVBUF, stats_path: str | Path | None = None,
                 dbc_nodes: tuple[int, ...] = (), live: tuple[str, int] | None = None,
                 status_tty: str | None = None, reserve_bytes: int = 0) -> None:
        self.out = Path(out)
        self.bus = bus
        self.channel = channel
        self.telemetry = telemetry
        self.stats: dict[str, Any] = {"bus_errors": 0, "rx_frames": 0, "rx_datagrams": 0, "pending_max_bytes": 0}
        self._stop = threading.Event()
        self.batch_s = RX_BATCH_S
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._pending: collections.deque[bytes] = collections.deque()
        self._pending_bytes = 0
        self.bus_sock = bus_socket(bus) if bus is not None else None
        # udp_multicast and SocketCAN are read here with the kernel's ns receive time; other buses through
        # python-can (float seconds, converted once)
        self._read_ns, self.t_rx_source = ns_reader(bus) if bus is not None else (None, FloatSource)
        self.stats["bus_rcvbuf"] = enlarge_rcvbuf(self.bus_sock, bus_rcvbuf) if self.bus_sock else None
        self._drops0 = udp_drops(self.bus_sock)
        if telemetry is not None:
            telemetry.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.stats["telemetry_rcvbuf"] = enlarge_rcvbuf(telemetry, TELEMETRY_RCVBUF)
        self._own_stats = stats_path is None
        self.stats_path = Path(stats_path) if stats_path else Path(tempfile.mkstemp(suffix=".json")[1])
        r, self._w = os.pipe()
        try:
            fcntl.fcntl(self._w, F_SETPIPE_SZ, PIPE_SIZE)
        except OSError:
            pass
        argv = [sys.executable, "-m", "tools.recording.record_writer", "--writer", str(r), "--out", str(self.out),
                "--chunk-size", str(chunk_size), "--channel", channel, "--stats-out", str(self.stats_path)]
        if dbc is not None:
            argv += ["--dbc", str(dbc)]
        if encoder_cpr:
            argv += ["--encoder-cpr", str(encoder_cpr)]
        if dbc_nodes:
            argv += ["--dbc-nodes", ",".join(map(str, dbc_nodes))]
        if live is not None:  # the live view and the status line live in the writer process, off the control path
            argv += ["--live", "--host", live[0], "--port", str(live[1])]
        if status_tty:
            argv += ["--status-tty", status_tty]
        if reserve_bytes:
            argv += ["--reserve-bytes", str(reserve_bytes)]
        root = Path(__file__).resolve().parents[2]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
        self.writer = subprocess.Popen(argv, pass_fds=(r,), cwd=root, env=env, stdout=subprocess.PIPE, text=True)
        os.close(r)
        meta = dict(run_metadata or {})
        meta.setdefault("versions", versions())
        meta["clocks"] = {
            "log_time": "ns CLOCK_REALTIME: kernel receive time at the recorder (SO_TIMESTAMPNS; the virtual bus: "
                        "the sender's time.time()), clamped to never decrease within the file",
            "publish_time": "the same receive time, unclamped",
            "t_rx_ns": f"/can/rx: receive time, CLOCK_REALTIME ns: {self.t_rx_source}",
            "t_rx_ns_source": "kernel" if self._read_ns is not None else "python-can float",
            "mono_ns": "/can/rx: CLOCK_MONOTONIC when the recorder's receive loop got the frame; /ctrl/*, "
                       "/plant/truth: CLOCK_MONOTONIC of the sender (same host clock)",
            "realtime_minus_monotonic_ns_start": str(realtime_minus_monotonic_ns()),
        }
        self._send_blocking(pipe_record(K_META, time.time_ns(), json.dumps(meta).encode()))
        # wait until the writer has imported everything and opened the file: its start-up must not
        # coincide with the controller's first ticks (both vCPUs busy makes the host stall the VM)
        line = self.writer.stdout.readline().strip()
        if line != "READY":
            self.writer.wait()
            raise RuntimeError(f"the writer process did not start ({line or self.writer.poll()})")
        self.t_start = time.monotonic()

    # --- to the writer ------------------------------------------------------------------------------
    def _send_blocking(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._w, view):]

    def _send(self, data: bytes | bytearray) -> None:
        """Non-blocking: what the pipe does not take now waits in memory, in order."""
        with self._lock:
            if data:
                self._pending.append(bytes(data))
                self._pending_bytes += len(data)
            while self._pending:
                head = self._pending[0]
                try:
                    n = os.write(self._w, head)
                except BlockingIOError:
                    break
                self._pending_bytes -= n
                if n < len(head):
                    self._pending[0] = head[n:]
                    break
                self._pending.popleft()
            if self._pending_bytes > self.stats["pending_max_bytes"]:
                self.stats["pending_max_bytes"] = self._pending_bytes

    # --- receive threads: stamp, pack, send ------------------------------------------------------
    def _bus_fd(self) -> int:
        try:
            return self.bus.fileno() if self.bus is not None else -1
        except (NotImplementedError, OSError, AttributeError):
            return -1

    def _drain_bus(self, out: bytearray) -> int:
        """Everything the bus socket holds now (non-blocking) into `out`; returns how many frames."""
        if self._read_ns is not None:
            return self._drain_ns(out)
        import can
        bus = self.bus
        n = 0
        while True:
            try:
                msg = bus.recv(0.0)
            except (can.CanError, OSError, ValueError):  # e.g. a foreign datagram python-can cannot unpack
                self.stats["bus_errors"] += 1
                return n
            if msg is None:
                return n
            out += pipe_frame(msg)
            n += 1
        return n

    def _drain_ns(self, out: bytearray) -> int:
        """The same from the bus socket read directly: the kernel's ns receive time (tools.recording.rx_ns)."""
        read = self._read_ns
        n = 0
        while True:
            try:
                f = read()
            except (ValueError, struct.error):  # a foreign datagram, a frame of an unknown layout: the next
                self.stats["bus_errors"] += 1
                continue
            except OSError:  # the socket itself failed: never spin on it
                self.stats["bus_errors"] += 1
                return n
            if f is None:
                return n
            out += pipe_frame_fields(*f)
            n += 1

    def _drain_telemetry(self, out: bytearray) -> int:
        sock, anc = self.telemetry, self._anc
        n = 0
        while True:
            try:
                data, ancdata, _, _ = sock.recvmsg(65536, anc)
            except (BlockingIOError, InterruptedError):
                return n
            t_ns = 0
            for level, kind, cdata in ancdata:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= TIMESPEC.size:
                    sec, nsec = TIMESPEC.unpack_from(cdata)
                    t_ns = sec * 1_000_000_000 + nsec
            out += PIPE_REC.pack(K_DGRAM, len(data), t_ns or time.time_ns())
            out += data
            n += 1

    def _drain(self, with_bus: bool) -> int:
        out = bytearray()
        nb = self._drain_bus(out) if with_bus else 0
        nt = self._drain_telemetry(out) if self.telemetry is not None else 0
        self.stats["rx_frames"] += nb
        self.stats["rx_datagrams"] += nt
        self._send(out)
        return nb + nt

    def _select_loop(self, with_bus: bool) -> None:
        """Wait until a socket is readable, drain them all, let the next batch gather for RX_BATCH_S."""
        fds = [self._bus_fd()] if with_bus else []
        if self.telemetry is not None:
            self.telemetry.setblocking(False)
            fds.append(self.telemetry.fileno())
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(fds, [], [], 0.05)
            except InterruptedError:
                continue
            if ready:
                self._drain(with_bus)
                time.sleep(self.batch_s)
            elif self._pending:
                self._send(b"")
        while self._drain(with_bus):  # what arrived before the stop request
            pass

    def _bus_thread(self) -> None:
        """A bus without a file descriptor (python-can's virtual bus): a blocking recv of its own."""
        import can

        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, OSError, ValueError):
                self.stats["bus_errors"] += 1
                time.sleep(0.001)  # never spin on a broken bus
                continue
            if msg is not None:
                self.stats["rx_frames"] += 1
                self._send(pipe_frame(msg))
        out = bytearray()
        self.stats["rx_frames"] += self._drain_bus(out)
        self._send(out)

    # --- life cycle ----------------------------------------------------------------------------------
    def start(self) -> None:
        self._anc = socket.CMSG_SPACE(TIMESPEC.size)
        os.set_blocking(self._w, False)
        self._send(pipe_record(K_NOTE, time.time_ns(), f"recording started on {self.channel}".encode()))
        selectable = self.bus is not None and self._bus_fd() >= 0
        if self.bus is not None and not selectable:
            self._threads.append(threading.Thread(target=self._bus_thread, name="rx-bus", daemon=True))
        if selectable or self.telemetry is not None:
            self._threads.append(threading.Thread(target=self._select_loop, args=(selectable,), name="rx",
                                                  daemon=True))
        for t in self._threads:
            t.start()

    def stop(self) -> dict[str, Any]:
        """Drain the sockets, hand everything and the receive statistics to the writer, wait until it has
        finished the file; returns the statistics of both sides."""
        self._stop.set()
        for t in self._threads:
            t.join()
        s = self.stats
        drops = udp_drops(self.bus_sock)
        s["bus_socket_drops"] = None if drops is None or self._drops0 is None else drops - self._drops0
        ru = resource.getrusage(resource.RUSAGE_SELF)
        s["receive_cpu_s"] = round(ru.ru_utime + ru.ru_stime, 3)
        s["duration_s"] = round(time.monotonic() - self.t_start, 3)
        os.set_blocking(self._w, True)
        with self._lock:
            while self._pending:
                self._send_blocking(self._pending.popleft())
            self._pending_bytes = 0
        self._send_blocking(pipe_record(K_END, time.time_ns(), json.dumps(s).encode()))
        os.close(self._w)
        try:
            self.writer.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.writer.kill()
            self.writer.wait()
        said = self.writer.stdout.read()  # (it has exited: EOF at once)
        self.writer.stdout.close()
        try:
            merged = json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            line = next((x for x in said.splitlines() if x.startswith(STATS_LINE)), None)
            merged = (json.loads(line[len(STATS_LINE):]) if line is not None
                      else {**s, "writer_exit": self.writer.returncode})
        if self._own_stats:
            self.stats_path.unlink(missing_ok=True)
        return merged




# --- run metadata -----------------------------------------------------------------------------------
def run_metadata(bus_spec: str, config: str | None, overrides: dict[str, Any], extra: dict[str, str],
                 dbc: Path) -> dict[str, dict[str, str]]:
    """Metadata records: run (bounds Kb1, Kb2, Ks and the settings analysis needs), config text, DBC, versions."""
    sc = None
    if config:
        from hil_contracts.scenario import load_scenario

        sc = load_scenario(config).with_overrides(**{k: v for k, v in overrides.items() if v is not None})
    return scenario_metadata(bus_spec, sc, config, overrides, extra, dbc)


def scenario_metadata(bus_spec: str, sc: Any, config: str | None, overrides: dict[str, Any], extra: dict[str, str],
                      dbc: Path) -> dict[str, dict[str, str]]:
    """run_metadata of a scenario already loaded (with its overrides): `bsm-hil run` makes the records itself and
    hands them to the recorder (--meta-json), whose receive process then never imports the scenario loader."""
    meta: dict[str, dict[str, str]] = {}
    run: dict[str, str] = {"bus": bus_spec, "started_utc": datetime.datetime.now(datetime.UTC).isoformat(),
                           "host": platform.node(), **extra}
    if sc is not None:
        c = sc.controller
        run.update({"scenario": sc.name, "law": c.law, "rate_hz": repr(c.rate_hz), "seed": str(sc.run.seed),
                    "duration_s": repr(sc.run.duration_s), "encoder_cpr": str(sc.sensors.encoder_cpr),
                    "plant_rate_hz": repr(sc.plant.rate_hz), "delay_up_s": repr(sc.sensors.delay_up_s),
                    "delay_down_s": repr(sc.sensors.delay_down_s), "jitter_s": repr(sc.sensors.jitter_s)})
        if hasattr(sc, "joint_plant"):  # an N-joint arm: its bounds per joint in the "arm" record, not the pairs
            from tools.recording.arm_decoder import ARM_META, arm_metadata

            meta[ARM_META] = arm_metadata(sc, extra.get("arm_layout") == "fd")
            run["joints"] = str(sc.n)
        else:
            run.update({"kb1": json.dumps(list(c.kb1)), "kb2": json.dumps(list(c.kb2)), "ks": json.dumps(list(c.ks)),
                        "rho": json.dumps(list(c.rho)), "torque_limit": json.dumps(list(c.torque_limit))})
        meta["config"] = {"path": str(config), "text": Path(config).read_text(encoding="utf-8"),
                          "overrides": json.dumps({k: v for k, v in overrides.items() if v is not None})}
    meta["run"] = run
    text = dbc.read_bytes()
    # the DBC itself is the file's attachment (the writer process attaches it): here its name and sha256 only,
    # never the recording host's absolute path
    meta["dbc"] = {"file": dbc.name, "sha256": hashlib.sha256(text).hexdigest(), "attachment": dbc.name}
    return meta


def build_parser(prog: str = "bsm-hil record") -> argparse.ArgumentParser:
    from tools.commands.record import add_arguments as add_record_arguments

    p = OneLineParser(prog=prog, description="record a CAN bus (and the telemetry side channel) to MCAP")
    add_record_arguments(p)
    return p


def run_record(args: argparse.Namespace) -> int:
    """The recorder process: open, print READY, record until stopped, finish, print a summary."""
    from can_dbc.transport import BusSpecError, open_bus, parse_bus_spec

    try:
        spec = parse_bus_spec(args.bus)
    except BusSpecError as e:
        print(f"bsm-hil record: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    die_with_parent()  # the launcher's death ends the recording cleanly (SIGTERM -> finish())
    dbc = Path(args.dbc) if args.dbc else codec.DBC_PATH
    extra = dict(kv.split("=", 1) for kv in args.meta if "=" in kv)
    overrides = {"law": args.law, "ctrl_hz": args.ctrl_hz, "seed": args.seed, "duration_s": args.run_duration}
    try:
        meta = (json.loads(args.meta_json) if getattr(args, "meta_json", None)
                else run_metadata(str(spec), args.config, overrides, extra, dbc))
    except (OSError, ValueError) as e:
        print(f"bsm-hil record: {e}", file=sys.stderr)
        return 2
    cpr = int(meta["run"]["encoder_cpr"]) if "encoder_cpr" in meta["run"] else None
    qlen = raise_unix_qlen() if args.telemetry else None
    telemetry_sock = None
    try:  # udp-netns: the group's socket without python-can (host.ListenSocket); any other bus: python-can's
        bus = listen_socket(spec) or open_bus(spec, fd=extra.get("arm_layout") == "fd")  # (an arm's FD SocketCAN)
    except OSError as e:
        print(f"bsm-hil record: {spec}: cannot open ({e})", file=sys.stderr)
        return 2
    except BusSpecError as e:
        print(f"bsm-hil record: {e}", file=sys.stderr)
        return 2
    try:
        if args.telemetry:
            from hil_contracts.telemetry import bind_receiver

            telemetry_sock = bind_receiver(args.telemetry, TELEMETRY_RCVBUF)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        priority = raise_priority(args.rt_priority)  # (the writer process puts itself back to normal)
        try:
            rec = Recorder(out, bus, str(spec), telemetry_sock, dbc, cpr, meta, args.chunk_size,
                           stats_path=args.stats, dbc_nodes=parse_nodes(args.dbc_nodes),
                           live=(args.host, args.port) if getattr(args, "live", False) else None,
                           status_tty=getattr(args, "status_tty", None),
                           reserve_bytes=getattr(args, "reserve_bytes", 0) or 0)
        except (RuntimeError, BrokenPipeError) as e:
            print(f"bsm-hil record: {args.out}: {e}", file=sys.stderr)
            return 2
        rec.stats["unix_max_dgram_qlen"] = qlen
        if qlen is not None and qlen >= 1024:  # telemetry queues hold far more than a long batch
            rec.batch_s = RX_BATCH_REALTIME_S if extra.get("timing") == "realtime" else RX_BATCH_LONG_S
        rec.stats["priority"] = priority
        rec.stats["rx_batch_s"] = rec.batch_s
        rec.start()
        print("READY", flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.05 if end is None else max(0.0, min(0.05, end - time.monotonic())))
        stats = rec.stop()
    finally:
        bus.shutdown()
        if telemetry_sock is not None:
            telemetry_sock.close()
            try:
                os.unlink(args.telemetry)
            except OSError:
                pass
    if args.stats and not Path(args.stats).exists():  # a full disk: the statistics to the launcher on stdout
        print(STATS_LINE + json.dumps(stats, separators=(",", ":")), flush=True)
    if "write_error" in stats:  # disk full: the loop never waited for us; say what the file holds
        print(f"bsm-hil record: {args.out}: {disk_full_line(stats)}", file=sys.stderr, flush=True)
        return 1
    if "telemetry" not in stats:  # the writer process died: its statistics never came
        print(f"bsm-hil record: {args.out}: the writer process ended with {stats.get('writer_exit')}; the file is "
              f"readable up to its last complete chunk (`bsm-hil recover`)", file=sys.stderr, flush=True)
        return 1
    if not args.quiet:
        tel = stats["telemetry"]
        print(f"recorder: {stats['frames']} frames, {sum(tel.values())} telemetry datagrams "
              f"({', '.join(f'{k} {v}' for k, v in tel.items()) or 'none'}), {stats['messages']} messages, "
              f"queue max {stats['queue_max']}, socket drops {stats['bus_socket_drops']}, to {args.out}", flush=True)
    return 0


def disk_full_line(stats: dict[str, Any]) -> str:
    """What a recording that met a full disk holds (the recorder's statistics), in one line."""
    kept = stats["messages"] - stats["messages_lost"]
    how = ("finished with its summary: readable as is" if stats.get("summary_written") else
           "readable up to its last complete chunk; `bsm-hil recover` finishes it")
    return (f"{stats['write_error']}: kept the first {kept} messages ({how}), lost {stats['messages_lost']} "
            "messages after that")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--writer"]:
        from tools.recording.record_writer import writer_main  # (the receive process never needs the writer's code)

        return writer_main(argv)
    return run_record(build_parser("python -m tools.recording.recorder").parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
