"""The recorder's writer process, priced per message: what one second of each profile's run costs it.

The writer (tools/recording/record_writer.py) turns the pipe's records (bus frames, the controller's and the
emulator's telemetry datagrams) into MCAP messages: /can/rx for every frame, /can/<Message> for the frames it
decodes, /ctrl/loop, /ctrl/state, /ctrl/margins per controller tick, /truth per emulator sample. Here each
profile's mix of records, at the rates a 1 kHz run has (counted in the runs' recorder.json: `frames_by_id`,
`telemetry`), is fed to a RecordWriter in 2 ms batches as the pipe delivers them, writing a real file. Printed:
CPU µs per message and per record, and the core it takes at the run's rate (records/s x µs/record). Figures
only, never an assertion.

Usage: python benchmarks/bench_record_writer.py [--seconds 5] [--profile NAME] [--profile-calls]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import random
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from can_dbc import codec  # noqa: E402
from hil_contracts.telemetry import CTRL_STRUCT, TRUTH_STRUCT  # noqa: E402
from tools import recording as ml  # noqa: E402
from tools.recording.pipe import K_DGRAM, K_FRAME, PIPE_FRAME  # noqa: E402
from tools.recording.record_writer import RecordWriter  # noqa: E402

BATCH_NS = 2_000_000  # the receive process drains every 2 ms (RX_BATCH_S)
RUN_META = {"run": {"kb1": "[0.3, 0.3]", "kb2": "[1.0, 1.0]", "ks": "[2.0, 2.0]", "torque_limit": "[12.0, 12.0]",
                    "config": "bench"}}


def _bsm_frames(rng: random.Random, k: int) -> list[tuple[int, bytes]]:
    """One 1 ms tick of the bsm-hil profile: encoder sample, torque; status frames at 100 Hz (valid CRCs)."""
    out = [(codec.ENCODER_ID, codec.encode_encoder(rng.randrange(-30000, 30000), rng.randrange(-30000, 30000),
                                                   k & 0xFF)),
           (codec.TORQUE_ID, codec.encode_torque(rng.uniform(-5, 5), rng.uniform(-5, 5), k & 0xFF, k & 0xFF,
                                                 codec.FLAG_ENABLED))]
    if k % 10 == 0:
        out += [(codec.CTRL_STATUS_ID, bytes(8)), (codec.EMU_STATUS_ID, bytes(8))]
    return out


def _odrive_frames(rng: random.Random, k: int) -> list[tuple[int, bytes]]:
    """ODrive CANSimple, nodes 2 and 3: Get_Encoder_Estimates (0x09) and Set_Input_Torque (0x0E) per axis."""
    import struct

    out = []
    for node in (2, 3):
        out.append(((node << 5) | 0x09, struct.pack("<ff", rng.uniform(-1, 1), rng.uniform(-5, 5))))
        out.append(((node << 5) | 0x0E, struct.pack("<f", rng.uniform(-5, 5)) + bytes(4)))
    return out


def _cia402_frames(rng: random.Random, k: int) -> list[tuple[int, bytes]]:
    """CiA 402, nodes 2 and 3: SYNC, TPDO1 (statusword + position), RPDO1 (controlword + torque); heartbeats 10 Hz."""
    out = [(0x080, b"")]
    for node in (2, 3):
        out.append((0x180 + node, rng.randbytes(8)))
        out.append((0x200 + node, rng.randbytes(4)))
    if k % 100 == 0:
        out += [(0x702, b"\x05"), (0x703, b"\x05")]
    return out


PROFILES = {
    "digital-1k": (_bsm_frames, None, ()),
    "odrive-two-axis": (_odrive_frames, codec.DBC_PATH.with_name("odrive_cansimple.dbc"), (2, 3)),
    "cia402-two-axis": (_cia402_frames, None, ()),
}


def items(profile: str, seconds: float, seed: int = 0) -> list[tuple[int, int, bytes]]:
    """The pipe's records of `seconds` of a 1 kHz run: frames, a ctrl datagram per tick, a truth one per sample."""
    frames_of = PROFILES[profile][0]
    rng = random.Random(seed)
    t0 = time.time_ns()
    out = []
    for k in range(int(seconds * 1000)):
        t = t0 + k * 1_000_000
        for j, (fid, data) in enumerate(frames_of(rng, k)):
            out.append((t + j * 20_000, K_FRAME, PIPE_FRAME.pack(t, fid, 0, len(data)) + data))
        truth = TRUTH_STRUCT.pack(b"T", k, *(rng.uniform(-1, 1) for _ in range(TRUTH_STRUCT.size // 8 - 1)))
        ctrl = CTRL_STRUCT.pack(b"C", k, *(rng.uniform(-1, 1) for _ in range(CTRL_STRUCT.size // 8 - 1)))
        out += [(t + 150_000, K_DGRAM, truth), (t + 400_000, K_DGRAM, ctrl)]
    return out


def feed_in_batches(w: RecordWriter, recs: list[tuple[int, int, bytes]]) -> None:
    """Feed the records in the 2 ms batches the receive process hands over (BATCH_NS of record time each)."""
    i = 0
    while i < len(recs):
        end_t = recs[i][0] + BATCH_NS
        j = i
        while j < len(recs) and recs[j][0] < end_t:
            j += 1
        w.feed(recs[i:j])
        i = j


def run(profile: str, seconds: float, calls: bool) -> dict[str, float]:
    recs = items(profile, seconds)
    _, dbc, nodes = PROFILES[profile]
    with tempfile.TemporaryDirectory() as d:
        decoder = ml.FrameDecoder(dbc, 8192, nodes)
        prof = cProfile.Profile() if calls else None
        c0 = time.process_time()
        if prof:
            prof.enable()
        w = RecordWriter(Path(d) / "run.mcap", decoder, "udp-netns", ml.CHUNK_SIZE, RUN_META)
        feed_in_batches(w, recs)
        stats = w.close(None)
        if prof:
            prof.disable()
        cpu = time.process_time() - c0
        size = (Path(d) / "run.mcap").stat().st_size
    msgs = stats["messages"]
    res = {"records": len(recs), "messages": msgs, "cpu_s": cpu, "us_per_message": 1e6 * cpu / msgs,
           "us_per_record": 1e6 * cpu / len(recs), "cores_at_run_rate": cpu / seconds, "mb_per_s": size / 1e6 / seconds}
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(14)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds of run fed to the writer (default 5)")
    ap.add_argument("--profile", choices=sorted(PROFILES), action="append", help="only these (default all)")
    ap.add_argument("--profile-calls", action="store_true", help="print cProfile's top calls per profile")
    a = ap.parse_args()
    print(f"recorder writer, {a.seconds:g} s of each profile's 1 kHz run fed in 2 ms batches "
          "(CPU time of this process)")
    for p in a.profile or list(PROFILES):
        r = run(p, a.seconds, a.profile_calls)
        print(f"{p:16s} {r['records'] / a.seconds:6.0f} records/s -> {r['messages'] / a.seconds:6.0f} messages/s: "
              f"{r['us_per_message']:5.2f} us/message, {r['us_per_record']:5.2f} us/record, "
              f"{r['cores_at_run_rate']:.3f} core at the run's rate, {r['mb_per_s']:.2f} MB/s of MCAP")


if __name__ == "__main__":
    main()
