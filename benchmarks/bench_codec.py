"""Per-call cost of the fast tick-path codecs (can_dbc/codec.py) against cantools on the same DBC.

Prints the median over several timeit repeats beside the reference figures that motivated the
struct codecs: cantools encode 4-6 us, decode 1.5-1.8 us; struct pack/unpack 0.4/0.25 us.
Figures only, never an assertion. Usage: python benchmarks/bench_codec.py [--number N] [--repeat R]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import struct
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from can_dbc import codec  # noqa: E402

REFERENCE = "reference: cantools encode 4-6 us, decode 1.5-1.8 us; struct pack/unpack 0.4/0.25 us"


def median_us(fn, number: int, repeat: int) -> float:
    """Median per-call time in microseconds over `repeat` runs of `number` calls."""
    runs = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(runs) / number * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    n, r = args.number, args.repeat

    db = codec.load_database()
    enc_frame = codec.encode_encoder(123456, -654321, 77)
    tq_frame = codec.encode_torque(1.2345, -0.5, 9, 77, codec.FLAG_ENABLED)
    enc_values = db.decode_message(codec.ENCODER_ID, enc_frame, decode_choices=False)
    tq_values = db.decode_message(codec.TORQUE_ID, tq_frame, decode_choices=False)
    s = struct.Struct("<hhBBBB")
    raw = s.pack(1234, -500, 9, 77, 1, 0)

    cases = [
        ("Encoder  fast encode_encoder", lambda: codec.encode_encoder(123456, -654321, 77)),
        ("Encoder  fast decode_encoder", lambda: codec.decode_encoder(enc_frame)),
        ("Encoder  fast decode_encoder_checked", lambda: codec.decode_encoder_checked(enc_frame)),
        ("Encoder  cantools encode_message", lambda: db.encode_message(codec.ENCODER_ID, enc_values)),
        ("Encoder  cantools decode_message", lambda: db.decode_message(codec.ENCODER_ID, enc_frame)),
        ("Torque   fast encode_torque", lambda: codec.encode_torque(1.2345, -0.5, 9, 77, 1)),
        ("Torque   fast decode_torque", lambda: codec.decode_torque(tq_frame)),
        ("Torque   fast decode_torque_checked", lambda: codec.decode_torque_checked(tq_frame)),
        ("Torque   cantools encode_message", lambda: db.encode_message(codec.TORQUE_ID, tq_values)),
        ("Torque   cantools decode_message", lambda: db.decode_message(codec.TORQUE_ID, tq_frame)),
        ("Torque   quantize_torque", lambda: codec.quantize_torque(1.2345)),
        ("baseline struct pack <hhBBBB", lambda: s.pack(1234, -500, 9, 77, 1, 0)),
        ("baseline struct unpack <hhBBBB", lambda: s.unpack(raw)),
        ("baseline crc8 (loop, with id)", lambda: codec.crc8(tq_frame, codec.TORQUE_ID)),
    ]
    print(f"Python {platform.python_version()} on {platform.machine()}, median of {r} x {n} calls")
    for name, fn in cases:
        print(f"  {name:<40s} {median_us(fn, n, r):6.2f} us")
    print(REFERENCE)


if __name__ == "__main__":
    main()
