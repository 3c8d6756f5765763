"""Hostile input at CI size: mutated configs and random frames (longer runs: benchmarks/fuzz_long.py)."""

from __future__ import annotations

import copy
import random

import can
import yaml

from can_dbc import codec
from firmware_py.runtime import BusIO, Counters
from tests.conftest import CONFIG
from tools.config import ConfigError, parse_scenario

JUNK = [None, True, -1, 0, 1e308, float("nan"), "x", [], [1], [1, 2, 3], {}, {"a": 1}, -0.5, "1.0", 10**30]


def _paths(doc, prefix=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def _mutate(doc, rng: random.Random):
    doc = copy.deepcopy(doc)
    paths = list(_paths(doc))
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(paths)
        op = rng.random()
        try:
            parent = doc
            for p in path[:-1]:
                parent = parent[p]
            if op < 0.6:
                parent[path[-1]] = rng.choice(JUNK)
            elif op < 0.8 and isinstance(parent, dict):
                del parent[path[-1]]
            elif isinstance(parent, dict):
                parent[rng.choice(["kb3", "Rate_hz", "", "law "])] = 1
        except (KeyError, IndexError, TypeError):
            pass
    return doc


def mutated_configs(n: int, seed: int = 0):
    rng = random.Random(seed)
    docs = [yaml.safe_load(p.read_text()) for p in sorted(CONFIG.glob("*.yaml"))]
    for _ in range(n):
        yield _mutate(rng.choice(docs), rng)


def fuzz_configs(n: int, seed: int = 0) -> tuple[int, int]:
    """(accepted, rejected): every rejection is a one-line ConfigError naming a key path."""
    ok = bad = 0
    for doc in mutated_configs(n, seed):
        try:
            parse_scenario(doc)
            ok += 1
        except ConfigError as e:
            msg = str(e)
            assert "\n" not in msg and ":" in msg, msg
            bad += 1
    return ok, bad


def fuzz_frames(n: int, seed: int = 0) -> Counters:
    """Random frames into the firmware's frame handler: nothing escapes, every frame counted once."""
    rng = random.Random(seed)
    c = Counters()
    io = BusIO(can.Bus(interface="virtual", channel=f"fuzz-{seed}"), c)
    ids = [*codec.FRAME_IDS, 0x7FF, 0x0, 0x123]
    valid = 0
    for i in range(n):
        fid = rng.choice(ids)
        r = rng.random()
        if r < 0.3 and fid == codec.ENCODER_ID:  # well-formed frames with random counters
            data = codec.encode_encoder(rng.randint(-1000, 1000), 0, rng.randint(0, 255))
            valid += 1
        else:
            data = bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 1, 7, 8, 8, 8))))
        msg = can.Message(arbitration_id=fid, data=data, is_extended_id=rng.random() < 0.05,
                          is_error_frame=rng.random() < 0.01, timestamp=float(i))
        io.handle(msg)
    io.bus.shutdown()
    return c


def test_config_fuzz_1000_mutations_only_one_line_errors():
    ok, bad = fuzz_configs(1200, seed=1)
    assert ok + bad == 1200 and bad > 600  # most mutations are invalid and rejected cleanly


def test_frame_fuzz_100k_nothing_escapes_and_counts_are_exact():
    n = 100_000
    c = fuzz_frames(n, seed=2)
    d = c.as_dict()
    per_frame = ("encoder_ok", "encoder_bad_crc", "encoder_bad_length", "encoder_repeat", "encoder_out_of_window",
                 "unknown_id", "own_or_ignored", "enable", "estop")
    assert sum(d[k] for k in per_frame) == n, d
    assert d["encoder_ok"] > 0 and d["encoder_bad_crc"] > 0 and d["unknown_id"] > 0
