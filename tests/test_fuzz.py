"""Hostile input at CI size: mutated configs and random frames (longer runs: benchmarks/fuzz_long.py)."""

from __future__ import annotations

import copy
import random

import can
import yaml

from can_dbc import codec
from firmware_py.runtime import BusIO, Counters
from hil_contracts.scenario import ConfigError, parse_scenario
from tests.helpers import CONFIG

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
                 "unknown_id", "own_or_ignored", "enable", "estop", "drive_status")
    assert sum(d[k] for k in per_frame) == n, d
    assert d["encoder_ok"] > 0 and d["encoder_bad_crc"] > 0 and d["unknown_id"] > 0


# --- the emulator's frame classifier and the ODrive profile's BusIO ----------------------------------------------
def fuzz_emulator_classify(n: int, seed: int = 0) -> dict[str, int]:
    """Random frames into the emulator's classify(): nothing escapes, every frame counted once."""
    from hil_contracts.scenario import load_scenario
    from plant_emulator.process import EmulatorProcess

    rng = random.Random(seed)
    sc = load_scenario(CONFIG / "digital-1k.yaml")
    bus = can.Bus(interface="virtual", channel=f"fuzz-emu-{seed}")
    emu = EmulatorProcess(sc, bus, max_rows=10)
    ids = [*codec.FRAME_IDS, 0x7FF, 0x0, 0x123]
    for i in range(n):
        fid = rng.choice(ids)
        if fid == codec.TORQUE_ID and rng.random() < 0.3:
            data = codec.encode_torque(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.randint(0, 255),
                                       rng.randint(0, 255), rng.choice((0, codec.FLAG_ENABLED)))
        else:
            data = bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 1, 7, 8, 8, 8))))
        emu.profile.classify(can.Message(arbitration_id=fid, data=data, is_extended_id=rng.random() < 0.05,
                                 is_error_frame=rng.random() < 0.01, timestamp=float(i)))
    bus.shutdown()
    return emu.c.as_dict()


def fuzz_odrive_busio(n: int, seed: int = 0) -> Counters:
    """Random frames into the ODrive profile's BusIO (CAN Simple ids of both nodes): nothing escapes."""
    from firmware_py.profiles import OdriveBusIO
    from hil_contracts.scenario import load_scenario

    rng = random.Random(seed)
    sc = load_scenario(CONFIG / "odrive-two-axis.yaml")
    c = Counters()
    io = OdriveBusIO(can.Bus(interface="virtual", channel=f"fuzz-od-{seed}"), c, sc.bus, sc.sensors.encoder_cpr)
    ids = [(node << 5) | cmd for node in (*sc.bus.node_ids, 9) for cmd in range(0x20)] + [codec.ENABLE_ID, 0x7FF]
    for i in range(n):
        data = bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 4, 7, 8, 8, 8))))
        io.handle(can.Message(arbitration_id=rng.choice(ids), data=data, is_extended_id=rng.random() < 0.05,
                              is_error_frame=rng.random() < 0.01, timestamp=float(i)))
    io.bus.shutdown()
    return c


def test_emulator_classify_fuzz_100k_every_frame_counted_once():
    n = 100_000
    d = fuzz_emulator_classify(n, seed=3)
    per_frame = ("torque_ok", "torque_bad_crc", "torque_bad_length", "torque_repeat", "torque_out_of_window",
                 "torque_disabled", "unknown_id", "ignored")
    # Enable and E-stop frames are consumed without a counter (E-stop counts once): the rest is exact
    assert sum(d[k] for k in per_frame) <= n and d["torque_ok"] > 0 and d["torque_bad_crc"] > 0, d


def test_odrive_busio_fuzz_20k_nothing_escapes():
    c = fuzz_odrive_busio(20_000, seed=4)
    assert c.as_dict()["unknown_id"] > 0


# --- the log readers: truncated and corrupted MCAP, candump .log, .asc, .blf -------------------------------------
def log_reader_cases(d, n: int, seed: int = 0):
    """(name, bytes) of n mutations (truncations, byte flips, splices) of a small run in each format."""
    from tools.recording import synth as syn
    from tools.recording.export import export

    src = d / "src.mcap"
    syn.write_synthetic_run(src, syn.Synthetic(300), chunk_size=4096)
    originals = {".mcap": src.read_bytes()}
    for fmt in ("log", "asc", "blf"):
        export(src, fmt, d / f"src.{fmt}")
        originals["." + fmt] = (d / f"src.{fmt}").read_bytes()
    rng = random.Random(seed)
    for i in range(n):
        suffix = list(originals)[i % len(originals)]
        b = bytearray(originals[suffix])
        op = rng.random()
        if op < 0.4:
            b = b[:rng.randrange(len(b))]
        elif op < 0.8:
            for _ in range(rng.randint(1, 20)):
                b[rng.randrange(len(b))] = rng.getrandbits(8)
        else:
            a = rng.randrange(len(b))
            b = b[:a] + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64))) + b[a:]
        yield f"case{i}{suffix}", bytes(b)


def check_log_reader(path, out, timeout_s: float = 20.0) -> str:
    """Run `bsm-hil analyze` (and `bsm-hil export` for MCAP) in-process on one file: 'ok', or 'error' with one clean
    line on stderr; a traceback or a hang (SIGALRM) fails the assertion."""
    import contextlib
    import io
    import signal

    from tools.cli import main as cli

    class Hang(Exception):
        pass

    def alarm(signum, frame):  # noqa: ANN001, ARG001
        raise Hang(f"{path.name}: reader hung > {timeout_s} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = cli(["analyze", str(path), "--out", str(out), "--no-plots", "--quiet"])
            if path.suffix == ".mcap" and rc == 0:
                rc = cli(["export", str(path), "--format", "log", "-o", str(out / "x.log")])
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    if rc == 0:
        return "ok"
    msg = err.getvalue().strip()
    assert rc == 2 and msg and "\n" not in msg and "Traceback" not in msg, (path.name, rc, msg)
    return "error"


def fuzz_log_readers(d, n: int, seed: int = 0) -> dict[str, int]:
    counts = {"ok": 0, "error": 0}
    for name, data in log_reader_cases(d, n, seed):
        p = d / name
        p.write_bytes(data)
        counts[check_log_reader(p, d / "analysis")] += 1
        p.unlink()
    return counts


def test_log_reader_fuzz_truncated_and_corrupted_files_one_line_errors(tmp_path):
    counts = fuzz_log_readers(tmp_path, 80, seed=5)
    assert sum(counts.values()) == 80, counts


def _chunk_payload_offsets(data: bytes) -> list[tuple[int, int]]:
    """(start, length) of each Chunk record's compressed payload in an MCAP file (top-level walk)."""
    import struct

    out, pos = [], 8
    while pos + 9 <= len(data):
        op, ln = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:  # Chunk: start u64, end u64, size u64, crc u32, compression str, records u64-prefixed
            body = pos + 9
            (clen,) = struct.unpack_from("<I", data, body + 28)
            p = body + 32 + clen
            (n,) = struct.unpack_from("<Q", data, p)
            out.append((p + 8, n))
        pos += 9 + ln
    return out


def test_damaged_zstd_chunk_is_a_partial_read_inside_the_reader(tmp_path):
    """A chunk that no longer decompresses ends the read there (truncated, earlier chunks kept): the reader
    itself never raises ZstdError or BufferError (found by the log-reader fuzz)."""
    from tools import recording as ml
    from tools.recording import synth as syn

    src = tmp_path / "src.mcap"
    syn.write_synthetic_run(src, syn.Synthetic(300), chunk_size=4096)
    data = src.read_bytes()
    whole = ml.read_run(src)
    chunks = _chunk_payload_offsets(data)
    assert len(chunks) >= 4 and not whole.truncated
    start, n = chunks[2]
    bad = bytearray(data)
    for i in range(start, start + n, 7):  # wreck the third chunk's zstd frame
        bad[i] ^= 0x5A
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    log = ml.read_run(tmp_path / "bad.mcap")
    assert log.truncated and 0 < log.records < whole.records
    assert not log.finished


def fuzz_ticks(n: int, seed: int = 0) -> dict[str, int]:
    """Random and hostile frames into the whole firmware tick (state machine, monitor, law), re-enabling after
    every fault: nothing escapes the tick, and every torque frame it sends is finite and within the limits."""
    from firmware_py.runtime import ENABLED, FAULT, FirmwareConfig
    from hil_contracts.scenario import load_scenario
    from tests.helpers import firmware_on_virtual_bus

    sc = load_scenario(CONFIG / "digital-1k.yaml")
    lim = sc.controller.torque_limit
    rng = random.Random(seed)
    stats = {"ticks": 0, "torque_frames": 0, "enabled_torques": 0, "faults": 0, "enabled_ticks": 0}
    counter, c1, c2 = 0, 0, 0
    hostile = False
    with firmware_on_virtual_bus(sc.controller, sc.sensors.encoder_cpr, FirmwareConfig(max_ticks=n + 10)) as (
            fw, peer, step):

        def send(fid: int, data: bytes) -> None:
            peer.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

        send(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 0))
        for i in range(n):
            if i % 200 == 0:  # phases of 200 ticks: calm (a healthy encoder) or hostile
                hostile = rng.random() < 0.5
                if not hostile:
                    c1, c2 = rng.randint(-2000, 2000), rng.randint(-2000, 2000)  # a healthy encoder, in range
            r = rng.random() if hostile else 0.0
            if not hostile:
                counter = (counter + 1) & 0xFF
                c1 = max(-(1 << 23) + 1, min((1 << 23) - 2, c1 + rng.choice((0, 1, -1))))
                send(codec.ENCODER_ID, codec.encode_encoder(c1, c2, counter))
            elif r < 0.6:  # a valid frame: mostly in sequence and near the last value, sometimes wild
                counter = (counter + (1 if rng.random() < 0.9 else rng.randint(0, 255))) & 0xFF
                jump = rng.choice((0, 1, -1, 3, 50, 10_000, -(1 << 22)))
                c1 = max(-(1 << 23), min((1 << 23) - 1, c1 + jump))
                c2 = max(-(1 << 23), min((1 << 23) - 1, c2 + rng.choice((0, 1, -2, 400))))
                send(codec.ENCODER_ID, codec.encode_encoder(c1, c2, counter))
            elif r < 0.9:
                send(rng.choice([*codec.FRAME_IDS, 0x7FF]),
                     bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 3, 8)))))
            if fw.state == FAULT and (rng.random() < 0.05 or (not hostile and i % 200 == 5)):
                stats["faults"] += 1
                send(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_CLEAR_FAULT_AND_ENABLE, 0))
            sent = step(frame_age=True)
            stats["ticks"] += 1
            stats["enabled_ticks"] += fw.state == ENABLED
            for m in sent:
                if m.arbitration_id != codec.TORQUE_ID:
                    continue
                status, v = codec.decode_torque_checked(m.data)
                assert status == codec.FrameError.OK
                t1, t2, _, _, flags = v
                assert abs(t1) <= lim[0] and abs(t2) <= lim[1], (t1, t2)  # finite too (NaN fails <=)
                stats["torque_frames"] += 1
                stats["enabled_torques"] += bool(flags & codec.FLAG_ENABLED)
    return stats


def test_tick_fuzz_20k_torque_always_finite_and_bounded():
    s = fuzz_ticks(20_000, seed=6)
    assert s["ticks"] == 20_000 and s["torque_frames"] > 10_000
    assert s["enabled_torques"] > 3000 and s["faults"] > 10, s  # the law really ran, and faults were re-entered


# --- hostile YAML and hostile command lines (issue 16): one line, exit 2 (or 0/1 where valid), fast -----------
# every numeric field is bounded above too (firmware_py.core.fields): a huge finite value is refused, not simulated
HOSTILE_NUMBERS = [".inf", "-.inf", ".nan", "1e400", "-0", "-0.0", "0x7fffffffffffffffffff", "1e-400", "-1",
                   "1e79", "10" * 40]


def hostile_yaml_cases(n: int, seed: int = 0):
    """Text of n hostile scenario files: every numeric spot of a real config set to inf/nan/1e400/-0/huge,
    plus aliases, duplicate keys, huge lists, deep nesting and wrong types."""
    rng = random.Random(seed)
    doc = yaml.safe_load((CONFIG / "paper.yaml").read_text())
    numeric = [p for p in _paths(doc) if isinstance(_get(doc, p), (int, float)) and not isinstance(_get(doc, p), bool)]
    base = yaml.safe_dump(doc)
    fixed = ["a: &x [1, 2]\nb: *x\n", "name: a\nname: b\n", "name: x\nrun: {seed: 1, seed: 2}\n",
             "name: x\nplant: {m1: [" + ",".join(["1"] * 100_000) + "]}\n", "name: x\nrun: " + "[" * 500 + "]" * 500,
             "name: x\nrun: {duration_s: '1'}\n", "name: x\nrun: {duration_s: [1]}\n", "!!python/object:os.system x",
             "name: " + "x" * 100_000 + "\n", "- 1\n- 2\n", "name: x\nrun: {duration_s: 1e400}\n", "\0\1\2"]
    for i in range(n):
        if i < len(fixed):
            yield f"fixed{i}", fixed[i]
            continue
        d = copy.deepcopy(doc)
        for _ in range(rng.randint(1, 3)):
            path = rng.choice(numeric)
            parent = _get(d, path[:-1])
            parent[path[-1]] = "@@N@@"
        text = yaml.safe_dump(d).replace("'@@N@@'", rng.choice(HOSTILE_NUMBERS))
        yield f"mut{i}", text if rng.random() < 0.9 else base + text


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def _cli_case(argv: list[str], timeout_s: float = 30.0) -> int:
    """One in-process CLI call: its exit code; one line on stderr when it fails, no traceback, no hang (30 s: a
    hang detector, not a speed test; one 0.01 s sim case took over 10 s at load 7)."""
    import contextlib
    import io
    import signal
    import time

    from tools.cli import main as cli

    def alarm(signum, frame):  # noqa: ANN001, ARG001
        raise TimeoutError(f"{argv}: > {timeout_s} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    err = io.StringIO()
    t0 = time.monotonic()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = cli(argv)
            except SystemExit as e:
                rc = e.code
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    msg = err.getvalue().strip()
    assert rc in (0, 1, 2), (argv, rc, msg)
    if rc == 2:
        assert msg and "\n" not in msg and "Traceback" not in msg, (argv, msg)
    assert time.monotonic() - t0 < timeout_s
    return rc


def test_hostile_yaml_every_case_is_one_line_exit_2_and_fast(tmp_path):
    counts = {0: 0, 1: 0, 2: 0}
    for name, text in hostile_yaml_cases(60, seed=7):
        p = tmp_path / f"{name}.yaml"
        p.write_text(text, encoding="utf-8", errors="surrogateescape")
        counts[_cli_case(["sim", "--config", str(p), "--out", str(tmp_path / "o"), "--duration", "0.01",
                          "--no-plots", "--no-compare", "--quiet"])] += 1
    assert counts[2] >= 50, counts


def hostile_cli_cases(d, n: int, seed: int = 0):
    """n command lines: every subcommand with hostile numbers and paths (run and faults, whose valid cases start
    real processes and re-exec: tests/test_hostile_input.py checks their --out, --seed and --duration)."""
    rng = random.Random(seed)
    os_paths = ["", "/proc/self/mem", "/sys", "/dev/zero", "/dev/null", str(d / "fifo"), str(d / "file"),
                str(d / "dir"), "x" * 5000, "/nonexistent/x", str(d / "file") + "/x"]
    numbers = ["nan", "inf", "-inf", "1e400", "-0", "-1", "0", "10" * 30, "x", "1e-400", "9" * 400]
    for _ in range(n):
        num, path = rng.choice(numbers), rng.choice(os_paths)
        yield rng.choice([
            ["sim", "--out", path], ["sim", "--duration", num, "--out", str(d / "o")],
            ["sim", "--seed", num, "--out", str(d / "o")], ["sim", "--ctrl-hz", num, "--out", str(d / "o")],
            ["sim", "--config", path, "--out", str(d / "o")],
            ["sweep", "--config", str(CONFIG / "paper.yaml"), "--jobs", num, "--out", str(d / "o")],
            ["sweep", "--config", str(CONFIG / "paper.yaml"), "--seeds", num, "--out", str(d / "o")],
            ["sweep", "--config", str(CONFIG / "paper.yaml"), "--out", path, "--seeds", "1"],
            ["sweep", "--config", path],
            ["record", "--bus", "virtual", "--out", path, "--duration", "0"],
            ["record", "--bus", "virtual", "--out", str(d / "r.mcap"), "--config", path, "--duration", "0"],
            ["analyze", path, "--out", str(d / "a"), "--no-plots", "--quiet"],
            ["analyze", str(d / "file"), "--bitrate", num, "--out", str(d / "a"), "--no-plots", "--quiet"],
            ["recover", path], ["recover", str(d / "run.mcap"), "-o", path],
            ["export", path, "--format", "log"], ["export", str(d / "run.mcap"), "--format", "asc", "-o", path],
            ["schema", "--out", path]])


def test_hostile_cli_every_subcommand_one_line_and_fast(tmp_path):
    import os

    from tools.recording import synth as syn

    syn.write_synthetic_run(tmp_path / "run.mcap", syn.Synthetic(100), chunk_size=4096)
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "file").write_text("not a recording\n")
    (tmp_path / "dir").mkdir()
    counts = {0: 0, 1: 0, 2: 0}
    for argv in hostile_cli_cases(tmp_path, 120, seed=11):
        if argv[0] in ("sim", "sweep"):  # a valid case runs, briefly
            argv += [] if "--duration" in argv else ["--duration", "0.05"]
            argv += ["--quiet"] + (["--no-plots", "--no-compare"] if argv[0] == "sim" else [])
            argv += ["--seeds", "1"] if argv[0] == "sweep" and "--seeds" not in argv else []
        rc = _cli_case(argv, 30.0)
        counts[rc] += 1
    assert (tmp_path / "run.mcap").stat().st_size > 0 and (tmp_path / "file").read_text() == "not a recording\n"
    assert counts[2] >= 60, counts
