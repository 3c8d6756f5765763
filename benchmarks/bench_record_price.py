"""The recorder's price per message, stage by stage, for one or more source trees side by side.

Each tree is priced in a child process of its own (its directory first on sys.path), and the trees alternate
round by round, so a busy host weighs on both alike. Printed, in µs of this process's CPU (process_time):

- the writer process per record kind: a stream of only that record (a bus frame of one id, a ctrl or truth
  datagram) fed to RecordWriter in the 2 ms batches the pipe delivers, a real file written, per record and per
  MCAP message (formatting, framing, chunking, compression and CRC included);
- its parts: the pipe's records parsed back, McapSink.write per message, one 256 KiB chunk's zstd (level 1 and
  3) and lz4 and its CRC32, per message of the digital-1k mix;
- the receive side, on a loopback UDP socket pair made here: recvmsg with SO_TIMESTAMPNS per datagram, the msgpack parse
  of a python-can udp_multicast datagram, the pipe record packed, the empty recvmsg that ends a drain,
  select() and the batch sleep of each wake-up.

Figures only, never an assertion. Usage: python benchmarks/bench_record_price.py [--trees A,B] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _cpu_us(fn, n: int, repeat: int = 5) -> float:
    """Median CPU µs per call of fn() over `repeat` loops of n calls."""
    out = []
    for _ in range(repeat):
        c0 = time.process_time()
        for _ in range(n):
            fn()
        out.append((time.process_time() - c0) / n * 1e6)
    return statistics.median(out)


def _stream(kind: str, seconds: float) -> list[tuple[int, int, bytes]]:
    """One record kind at 1 kHz for `seconds`: (t_ns, pipe kind, payload) as the writer's feed() takes them."""
    import random
    import struct

    from can_dbc import codec
    from hil_contracts.telemetry import CTRL_STRUCT, TRUTH_STRUCT
    from tools.recording.pipe import K_DGRAM, K_FRAME, PIPE_FRAME

    rng = random.Random(1)
    t0 = time.time_ns()
    out = []
    for k in range(int(seconds * 1000)):
        t = t0 + k * 1_000_000
        if kind == "Encoder":
            data = codec.encode_encoder(rng.randrange(-30000, 30000), rng.randrange(-30000, 30000), k & 0xFF)
            out.append((t, K_FRAME, PIPE_FRAME.pack(t, codec.ENCODER_ID, 0, 8) + data))
        elif kind == "Torque":
            data = codec.encode_torque(rng.uniform(-5, 5), rng.uniform(-5, 5), k & 0xFF, k & 0xFF,
                                       codec.FLAG_ENABLED)
            out.append((t, K_FRAME, PIPE_FRAME.pack(t, codec.TORQUE_ID, 0, 8) + data))
        elif kind == "odrive":
            data = struct.pack("<ff", rng.uniform(-1, 1), rng.uniform(-5, 5))
            out.append((t, K_FRAME, PIPE_FRAME.pack(t, (2 << 5) | 0x09, 0, 8) + data))
        elif kind == "cia402":
            data = rng.randbytes(8)
            out.append((t, K_FRAME, PIPE_FRAME.pack(t, 0x182, 0, 8) + data))
        elif kind == "ctrl":
            out.append((t, K_DGRAM, CTRL_STRUCT.pack(b"C", k, *(rng.uniform(-1, 1)
                                                              for _ in range(CTRL_STRUCT.size // 8 - 1)))))
        elif kind == "truth":
            out.append((t, K_DGRAM, TRUTH_STRUCT.pack(b"T", k, *(rng.uniform(-1, 1)
                                                               for _ in range(TRUTH_STRUCT.size // 8 - 1)))))
    return out


KINDS = {  # record kind -> (what it becomes, dbc, nodes)
    "Encoder": ("/can/rx + /can/Encoder", None, ()),
    "Torque": ("/can/rx + /can/Torque", None, ()),
    "odrive": ("/can/rx + /can/Get_Encoder_Estimates_node2", "odrive_cansimple.dbc", (2,)),
    "cia402": ("/can/rx (TPDO1, no DBC name)", None, ()),
    "ctrl": ("/ctrl/loop + /ctrl/state + /ctrl/margins", None, ()),
    "truth": ("/plant/truth", None, ()),
}
RUN_META = {"run": {"kb1": "[0.3, 0.3]", "kb2": "[1.0, 1.0]", "ks": "[2.0, 2.0]", "torque_limit": "[12.0, 12.0]"}}


def price_writer(seconds: float) -> dict[str, dict[str, float]]:
    from can_dbc import codec
    from tools import recording as ml
    from tools.recording.record_writer import RecordWriter

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_record_writer import feed_in_batches

    res = {}
    for kind, (_, dbc, nodes) in KINDS.items():
        recs = _stream(kind, seconds)
        best = None
        for _ in range(3):
            with tempfile.TemporaryDirectory() as d:
                decoder = ml.FrameDecoder(codec.DBC_PATH.with_name(dbc) if dbc else None, 8192, nodes)
                w = RecordWriter(Path(d) / "run.mcap", decoder, "udp-netns", ml.CHUNK_SIZE, RUN_META)
                c0 = time.process_time()
                feed_in_batches(w, recs)
                w.feed([], final=True)
                w.sink.flush()
                cpu = time.process_time() - c0
                msgs = w.sink.messages
                w.close(None)
            if best is None or cpu < best[0]:
                best = (cpu, msgs)
        res[kind] = {"us_per_record": 1e6 * best[0] / len(recs), "us_per_message": 1e6 * best[0] / best[1],
                     "messages_per_record": best[1] / len(recs)}
    return res


def price_parts() -> dict[str, float]:
    """The writer's parts, per message of the digital-1k mix (state, loop, margins, truth, frames)."""
    import zlib

    import zstandard

    from tools import recording as ml

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_record_writer import items

    recs = items("digital-1k", 1.0)
    res: dict[str, float] = {}
    # the pipe protocol, the writer's side: records -> (t_ns, kind, payload)
    from tools.recording.pipe import PIPE_REC

    blob = b"".join(PIPE_REC.pack(k, len(p), t) + p for t, k, p in recs)

    def parse() -> None:
        pos, n, out = 0, len(blob), []
        while pos + PIPE_REC.size <= n:
            kind, length, t_ns = PIPE_REC.unpack_from(blob, pos)
            end = pos + PIPE_REC.size + length
            out.append((t_ns, kind, blob[pos + PIPE_REC.size:end]))
            pos = end

    res["pipe parse, per record (writer)"] = _cpu_us(parse, 3) / len(recs)
    with tempfile.TemporaryDirectory() as d:
        sink = ml.McapSink(Path(d) / "m.mcap", "bench", chunk_size=1 << 40)  # never closes a chunk here
        cid = sink.channel("/x", ml.STATE_SCHEMA)
        body = b"x" * 600
        t = [0]

        def write() -> None:
            t[0] += 1
            sink.write(cid, t[0], body, t[0], t[0])

        res["McapSink.write, framing + index (no chunk close)"] = _cpu_us(write, 20000)
        sink._chunk, sink._index = [], {}
        sink.finish()
    # one chunk as the writer makes it: every message of the mix, framed
    from tools.recording.record_writer import RecordWriter

    with tempfile.TemporaryDirectory() as d:
        w = RecordWriter(Path(d) / "r.mcap", ml.FrameDecoder(None, 8192), "udp-netns", 1 << 40, RUN_META)
        w.feed(recs, final=True)
        data = b"".join(w.sink._chunk)
        msgs = w.sink.messages
        w.sink._chunk, w.sink._index = [], {}
        w.close(None)
    per = msgs / (len(data) / ml.CHUNK_SIZE)  # messages in one 256 KiB chunk
    chunk = data[:ml.CHUNK_SIZE]
    res["bytes per message (mix)"] = len(data) / msgs
    for level in (1, 3):
        z = zstandard.ZstdCompressor(level=level)
        res[f"zstd level {level}, per message"] = _cpu_us(lambda z=z: z.compress(chunk), 5) / per
        res[f"zstd level {level} ratio"] = len(chunk) / len(z.compress(chunk))
    try:
        import lz4.frame

        res["lz4, per message"] = _cpu_us(lambda: lz4.frame.compress(chunk), 5) / per
        res["lz4 ratio"] = len(chunk) / len(lz4.frame.compress(chunk))
    except ImportError:
        pass
    res["crc32 of the chunk, per message"] = _cpu_us(lambda: zlib.crc32(chunk), 20) / per
    return res


def price_receive() -> dict[str, float]:
    """The receive process's costs per datagram and per wake-up, on a loopback UDP socket pair made here."""
    import select
    import socket

    import msgpack

    from tools.recording.host import SO_TIMESTAMPNS, TIMESPEC
    from tools.recording.pipe import pipe_frame_fields
    from tools.recording.rx_ns import kernel_ns, parse_udp_datagram

    res: dict[str, float] = {}
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # loopback UDP, as the bus's multicast datagrams
    b.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    b.bind(("127.0.0.1", 0))
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.connect(b.getsockname())
    b.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    b.setblocking(False)
    anc = socket.CMSG_SPACE(TIMESPEC.size)
    dgram = msgpack.packb({"timestamp": 1.8e9, "arbitration_id": 0x100, "is_extended_id": False,
                           "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": 8,
                           "data": bytes(range(8)), "is_fd": False, "bitrate_switch": False,
                           "error_state_indicator": False}, use_bin_type=True)
    n = 200

    def fill() -> None:
        for _ in range(n):
            a.send(dgram)

    def recv_all() -> None:
        for _ in range(n):
            data, ancdata, _, _ = b.recvmsg(65536, anc)
            kernel_ns(ancdata)

    samples = []
    for _ in range(7):
        fill()
        c0 = time.process_time()
        recv_all()
        samples.append((time.process_time() - c0) / n * 1e6)
    res["recvmsg + SO_TIMESTAMPNS, per datagram"] = statistics.median(samples)
    samples = []
    for _ in range(7):
        c0 = time.process_time()
        for _ in range(n):
            a.send(dgram)
        samples.append((time.process_time() - c0) / n * 1e6)
    res["(the sender's send, per datagram, for scale)"] = statistics.median(samples)

    def empty() -> None:
        try:
            b.recvmsg(65536, anc)
        except BlockingIOError:
            pass

    res["the empty recvmsg that ends a drain (BlockingIOError)"] = _cpu_us(empty, 5000)
    res["msgpack parse of a udp_multicast datagram"] = _cpu_us(lambda: parse_udp_datagram(dgram, 1, msgpack.unpackb),
                                                               20000)
    res["pipe record packed (receive side)"] = _cpu_us(lambda: pipe_frame_fields(1, 0x100, 0, 8, bytes(8)), 20000)
    fds = [b.fileno()]
    a.send(dgram)
    res["select() on ready sockets, per wake-up"] = _cpu_us(lambda: select.select(fds, [], [], 0.05), 5000)
    res["time.sleep(0.002) syscall, per wake-up (CPU, not the wait)"] = _cpu_us(lambda: time.sleep(0.002), 300, 3)
    a.close()
    b.close()
    return res


def child(seconds: float) -> None:
    out = {"writer": price_writer(seconds), "parts": price_parts(), "receive": price_receive()}
    print("RESULT " + json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trees", default=str(ROOT), help="comma-separated source trees to price side by side")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds of 1 kHz records per kind")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a.seconds)
    trees = [t for t in a.trees.split(",") if t]
    got: dict[str, list[dict]] = {t: [] for t in trees}
    for r in range(a.rounds):
        for t in trees:
            env = dict(os.environ, PYTHONPATH=t)
            p = subprocess.run([sys.executable, __file__, "--child", "--seconds", str(a.seconds)], cwd=t, env=env,
                               capture_output=True, text=True)
            line = next((x for x in p.stdout.splitlines() if x.startswith("RESULT ")), None)
            if line is None:
                print(f"round {r + 1} {t}: failed: {p.stderr.strip()[-400:]}")
                continue
            got[t].append(json.loads(line[7:]))
    print(f"recorder price per message, median of {a.rounds} rounds alternating, µs of CPU "
          f"(load average {os.getloadavg()[0]:.1f})")
    head = "".join(f" | {Path(t).name or t:>14s}" for t in trees)

    def row(label: str, vals: list[float | None], fmt: str = "{:14.2f}") -> None:
        print(f"{label:58s}" + "".join(" | " + (fmt.format(v) if v is not None else f"{'-':>14s}") for v in vals))

    def med(t: str, *path: str) -> float | None:
        xs = []
        for res in got[t]:
            x = res
            for p in path:
                x = x.get(p) if isinstance(x, dict) else None
            if x is not None:
                xs.append(x)
        return statistics.median(xs) if xs else None

    print(f"{'writer, per record (per MCAP message)':58s}{head}")
    for kind, (what, _, _) in KINDS.items():
        row(f"  {kind}: {what}", [med(t, "writer", kind, "us_per_record") for t in trees])
        row("      per message", [med(t, "writer", kind, "us_per_message") for t in trees])
    print("writer parts")
    keys = list(got[trees[0]][0]["parts"]) if got[trees[0]] else []
    for k in keys:
        row(f"  {k}", [med(t, "parts", k) for t in trees])
    print("receive side")
    keys = list(got[trees[0]][0]["receive"]) if got[trees[0]] else []
    for k in keys:
        row(f"  {k}", [med(t, "receive", k) for t in trees])


if __name__ == "__main__":
    main()
