"""The hostile-input fuzzers of tests/test_fuzz.py at long size (not in CI).

Defaults: 20k config mutations, 1M random frames into the firmware's BusIO, 1M into the emulator's classify(),
200k into the ODrive profile's BusIO, 200k firmware ticks on hostile frames, 1000 mutated log files (MCAP,
candump .log, .asc, .blf) through
`bsm-hil analyze`/`export` with a per-file timeout. Prints counts and wall time; exit 1 if anything escaped.
Usage: python benchmarks/fuzz_long.py [--scale F] [--seed N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.test_fuzz import (  # noqa: E402
    fuzz_configs,
    fuzz_emulator_classify,
    fuzz_frames,
    fuzz_log_readers,
    fuzz_odrive_busio,
    fuzz_ticks,
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", type=float, default=1.0, help="multiply every count (0.01 for a smoke run)")
    p.add_argument("--seed", type=int, default=100)
    a = p.parse_args()
    n = {k: max(1, int(v * a.scale)) for k, v in
         {"configs": 20_000, "frames": 1_000_000, "emulator": 1_000_000, "odrive": 200_000, "logs": 1000,
                                       "ticks": 200_000}.items()}
    failed = False
    jobs = [("config mutations", "configs", lambda k: f"accepted/rejected {fuzz_configs(k, a.seed)}"),
            ("firmware BusIO frames", "frames", lambda k: f"encoder_ok {fuzz_frames(k, a.seed).encoder_ok}"),
            ("emulator classify frames", "emulator",
             lambda k: f"torque_ok {fuzz_emulator_classify(k, a.seed)['torque_ok']}"),
            ("ODrive BusIO frames", "odrive", lambda k: f"unknown {fuzz_odrive_busio(k, a.seed).unknown_id}"),
            ("firmware ticks (hostile/calm phases, re-enabled after faults)", "ticks",
             lambda k: str(fuzz_ticks(k, a.seed)))]
    for label, key, fn in jobs:
        t0 = time.monotonic()
        try:
            what = fn(n[key])
        except AssertionError as e:
            what, failed = f"FAILED: {e}", True
        print(f"{label}: {n[key]} in {time.monotonic() - t0:.1f} s: {what}", flush=True)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as d:
        try:
            what = fuzz_log_readers(Path(d), n["logs"], a.seed)
        except AssertionError as e:
            what, failed = f"FAILED: {e}", True
    print(f"mutated log files (mcap/log/asc/blf): {n['logs']} in {time.monotonic() - t0:.1f} s: {what}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
