"""Issue 16: no command destroys data, every input has a bound (docs/safety.md, "hostile input and shutdown").
Each case runs the CLI in-process and checks the exit code, one line on stderr, and what is left on disk."""

from __future__ import annotations

import contextlib
import os
import shutil
import struct
import subprocess
import sys
import time

import pytest

from tests.helpers import CONFIG, ROOT, run_cli


def one_line(err: str) -> str:
    assert err and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.fixture
def run_mcap(tmp_path):
    from tools.recording import synth as syn

    p = tmp_path / "run.mcap"
    syn.write_synthetic_run(p, syn.Synthetic(300), chunk_size=4096)
    return p


# --- 2: no command writes over its input -------------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["export", "recover"])
def test_output_that_is_the_input_is_refused_and_the_input_kept(run_mcap, tmp_path, cmd):
    before = run_mcap.read_bytes()
    os.link(run_mcap, tmp_path / "hard.mcap")
    (tmp_path / "sym.mcap").symlink_to(run_mcap)
    extra = ["--format", "log"] if cmd == "export" else []
    for out in (run_mcap, tmp_path / "hard.mcap", tmp_path / "sym.mcap", tmp_path / "." / "run.mcap"):
        rc, _, err = run_cli(cmd, str(run_mcap), *extra, "-o", str(out))
        assert rc == 2 and "refusing to write over it" in one_line(err)
    assert run_mcap.read_bytes() == before


def test_export_of_a_log_onto_itself_keeps_it(run_mcap, tmp_path):
    log = tmp_path / "f.log"
    assert run_cli("export", str(run_mcap), "--format", "log", "-o", str(log))[0] == 0
    before = log.read_bytes()
    rc, _, err = run_cli("export", str(log), "--format", "log")  # the default output is the input itself
    assert rc == 2 and "refusing" in one_line(err)
    assert log.read_bytes() == before and len(before) > 0


def test_export_writes_through_a_temporary_file(run_mcap, tmp_path):
    dst = tmp_path / "out.blf"
    dst.write_bytes(b"old")
    assert run_cli("export", str(run_mcap), "--format", "blf", "-o", str(dst))[0] == 0
    assert dst.stat().st_size > 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".bsm-hil-")]


# --- 10: empty, truncated and non-regular inputs -------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["analyze", "recover", "export"])
def test_zero_byte_fifo_directory_and_device_are_one_line_exit_2(tmp_path, cmd):
    (tmp_path / "z.mcap").write_bytes(b"")
    os.mkfifo(tmp_path / "fifo.mcap")
    (tmp_path / "d.mcap").mkdir()
    extra = {"export": ["--format", "log", "-o", str(tmp_path / "x.log")], "recover": ["-o", str(tmp_path / "r.mcap")],
             "analyze": ["--out", str(tmp_path / "an"), "--no-plots", "--quiet"]}[cmd]
    for src, word in ((tmp_path / "z.mcap", "empty"), (tmp_path / "fifo.mcap", "FIFO"),
                      (tmp_path / "d.mcap", "directory"), ("/dev/zero", "device")):
        t0 = time.monotonic()
        rc, _, err = run_cli(cmd, str(src), *extra)
        assert rc == 2 and word in one_line(err), (src, err)
        assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("cmd", ["analyze", "recover", "export"])
def test_truncated_mcap_warns_with_the_count_kept_or_fails_when_nothing_was_read(run_mcap, tmp_path, cmd):
    data = run_mcap.read_bytes()
    part, head = tmp_path / "part.mcap", tmp_path / "head.mcap"
    part.write_bytes(data[:len(data) // 2])
    head.write_bytes(data[:300])
    extra = {"export": ["--format", "log", "-o", str(tmp_path / "x.log")], "recover": ["-o", str(tmp_path / "r.mcap")],
             "analyze": ["--out", str(tmp_path / "an"), "--no-plots", "--quiet"]}[cmd]
    rc, _, err = run_cli(cmd, str(part), *extra)
    assert rc == 0 and "warning" in one_line(err) and "truncated" in err and "kept" in err or "messages read" in err
    rc, _, err = run_cli(cmd, str(head), *extra)
    assert rc == 2 and "nothing readable" in one_line(err)


# --- 4: a chunk's declared size is bounded before anything is decompressed -------------------------------------
def _chunks(data: bytes):
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, ln = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:
            out.append(pos + 9)
        pos += 9 + ln
    return out


def _bomb(run_mcap, tmp_path, declared: int, content: int | None = None):
    """The first chunk declaring `declared` bytes uncompressed; with `content`, its zstd frame replaced by one
    that really inflates to `content` bytes (its header says so)."""
    import zstandard

    data = bytearray(run_mcap.read_bytes())
    body = _chunks(bytes(data))[0]
    struct.pack_into("<Q", data, body + 16, declared)
    if content is not None:
        (clen,) = struct.unpack_from("<I", data, body + 28)
        p = body + 32 + clen
        (n,) = struct.unpack_from("<Q", data, p)
        frame = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * content)
        new = data[:p] + struct.pack("<Q", len(frame)) + frame + data[p + 8 + n:]
        struct.pack_into("<Q", new, body - 8, struct.unpack_from("<Q", data, body - 8)[0] - n + len(frame))
        data = new
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(bytes(data))
    return bomb


@pytest.mark.parametrize("how", ["declared-3GiB", "frame-inflates-past-declared"])
def test_decompression_bomb_is_bounded_in_time_and_memory(run_mcap, tmp_path, how):
    from tools import recording as ml
    from tools.recording.format import MAX_CHUNK_BYTES
    from tools.recording.recovery import recover

    bomb = (_bomb(run_mcap, tmp_path, 3 << 30) if how == "declared-3GiB"
            else _bomb(run_mcap, tmp_path, 256 * 1024, content=MAX_CHUNK_BYTES * 2))
    t0 = time.monotonic()
    log = ml.read_run(bomb)
    assert log.truncated and log.records == 0 and ("limit" in log.stop_reason or "more than" in log.stop_reason)
    res = recover(bomb, tmp_path / "r.mcap")
    assert not res.complete and res.messages == 0
    rc, _, err = run_cli("analyze", str(bomb), "--out", str(tmp_path / "an"), "--no-plots", "--quiet")
    assert rc == 2 and "nothing readable" in one_line(err)
    assert time.monotonic() - t0 < 20


def test_decompression_bomb_peak_memory_in_a_fresh_process(run_mcap, tmp_path):
    bomb = _bomb(run_mcap, tmp_path, 3 << 30)
    code = ("import resource, sys; from tools.cli import main; rc = main(['recover', sys.argv[1], '-o', sys.argv[2]]);"
            "rc2 = main(['analyze', sys.argv[1], '--out', sys.argv[3], '--no-plots', '--quiet']);"
            "print(rc, rc2, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)")
    r = subprocess.run([sys.executable, "-c", code, str(bomb), str(tmp_path / "r.mcap"), str(tmp_path / "an")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    rc, rc2, mb = r.stdout.split()
    assert (rc, rc2) == ("2", "2") and int(mb) < 600, r.stdout + r.stderr


# --- 10: candump .log, a bad line --------------------------------------------------------------------------
def test_candump_bad_line_is_skipped_counted_and_named_by_file_and_line(tmp_path):
    log = tmp_path / "bad.log"
    log.write_text("(1.000000) can0 123#1122334455667788\n\n(1.001000) can0 garbage\n(1.002000) can0 124#00\n"
                   "not a frame at all\n")
    rc, _, err = run_cli("analyze", str(log), "--out", str(tmp_path / "an"), "--no-plots", "--quiet")
    assert rc == 0 and f"{log}:3:" in one_line(err) and "skipped 2 bad lines, kept 2 frames" in err
    (tmp_path / "all.log").write_text("x y\n")
    rc, _, err = run_cli("analyze", str(tmp_path / "all.log"), "--out", str(tmp_path / "an"), "--no-plots")
    assert rc == 2 and "all.log:1:" in one_line(err) and "no frame readable" in err


# --- 9: --out validated before anything starts ------------------------------------------------------------
OUT_CASES = [("", "empty"), ("FILE", "not a directory"), ("/proc/bsm-hil", "under /proc"), ("/sys/x", "under /sys"),
             ("/dev/null", "under /dev"), ("L" * 300, "too long")]


@pytest.mark.parametrize("cmd", ["sim", "run", "sweep", "faults", "analyze"])
@pytest.mark.parametrize("out,word", OUT_CASES)
def test_out_is_checked_before_anything_starts(tmp_path, run_mcap, cmd, out, word, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("keep")
    argv = {"sim": ["sim"], "run": ["run"], "sweep": ["sweep", "--config", str(CONFIG / "paper.yaml")],
            "faults": ["faults"], "analyze": ["analyze", str(run_mcap), "--no-plots"]}[cmd]
    t0 = time.monotonic()
    rc, _, err = run_cli(*argv, "--out", out)
    assert rc == 2 and word in one_line(err), err
    assert time.monotonic() - t0 < 5
    assert (tmp_path / "FILE").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE", "run.mcap"]  # nothing written, no temp dir


@pytest.mark.parametrize("cmd", ["export", "recover", "schema", "record"])
@pytest.mark.parametrize("out,word", [("", "empty"), ("DIR", "is a directory"), ("/proc/x", "under /proc"),
                                      ("FILE/x", "irectory")])
def test_file_out_is_checked(tmp_path, run_mcap, cmd, out, word, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "DIR").mkdir()
    (tmp_path / "FILE").write_text("keep")
    argv = {"export": ["export", str(run_mcap), "--format", "log", "-o"], "recover": ["recover", str(run_mcap), "-o"],
            "schema": ["schema", "--out"], "record": ["record", "--bus", "virtual", "--out"]}[cmd]
    rc, _, err = run_cli(*argv, out)
    assert rc == 2 and word in one_line(err), err


def test_record_never_writes_over_its_config_or_dbc(tmp_path):
    cfg = tmp_path / "c.yaml"
    shutil.copy(CONFIG / "paper.yaml", cfg)
    before = cfg.read_bytes()
    for argv in (["--out", str(cfg), "--config", str(cfg)], ["--out", str(tmp_path / "r.mcap"), "--config", str(cfg),
                                                            "--stats", str(cfg)]):
        rc, _, err = run_cli("record", "--bus", "virtual", *argv)
        assert rc == 2 and "refusing" in one_line(err)
    assert cfg.read_bytes() == before


# --- 4, 10: numbers that scale memory or time ---------------------------------------------------------------
@pytest.mark.parametrize("argv,word", [
    (["--jobs", "1000", "--seeds", "40"], "--jobs"), (["--jobs", "0"], "--jobs"), (["--jobs", "-3"], "--jobs"),
    (["--seeds", "0"], "--seeds"), (["--seeds", "100001"], "--seeds"), (["--seeds", str(10**30)], "--seeds"),
    (["--duration", "1e9"], "--duration"), (["--duration", "nan"], "--duration"), (["--duration", "-1"], "--duration"),
])
def test_sweep_bounds_before_any_process_starts(tmp_path, argv, word):
    t0 = time.monotonic()
    rc, _, err = run_cli("sweep", "--config", str(CONFIG / "paper.yaml"), "--out", str(tmp_path / "s"), *argv)
    assert rc == 2 and word in one_line(err)
    assert time.monotonic() - t0 < 5 and not (tmp_path / "s").exists()


def test_sweep_workers_never_exceed_the_runs(tmp_path, monkeypatch):
    from tools.sim import sweep_exec

    seen = {}

    class Pool:
        def __init__(self, max_workers, initializer=None):
            seen["workers"] = max_workers

        def submit(self, fn, job):
            raise KeyboardInterrupt  # stop before any run: only the pool's size is measured

        def shutdown(self, wait=True, cancel_futures=False):
            pass

    monkeypatch.setattr(sweep_exec, "ProcessPoolExecutor", Pool)
    rc, _, _ = run_cli("sweep", "--config", str(CONFIG / "paper.yaml"), "--seeds", "2", "--jobs", "8",
                       "--out", str(tmp_path / "s"), "--quiet")
    assert rc == 130 and seen["workers"] == 2


@pytest.mark.parametrize("cmd", ["sim", "run"])
@pytest.mark.parametrize("argv", [["--seed", "-1"], ["--seed", str(2**64)], ["--duration", "3601"],
                                  ["--duration", "inf"], ["--ctrl-hz", "0"], ["--ctrl-hz", "1e400"]])
def test_seed_duration_rate_go_through_the_scenario_checks(tmp_path, cmd, argv):
    rc, _, err = run_cli(cmd, "--out", str(tmp_path / "o"), *argv)
    assert rc == 2 and argv[0] in one_line(err)


# --- 7: disk full while recording -----------------------------------------------------------------------------
@contextlib.contextmanager
def _small_disk(tmp_path):
    """A 1 MB tmpfs (root), else a 1 MB RLIMIT_FSIZE on the recorder (EFBIG instead of ENOSPC)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                                                    capture_output=True).returncode == 0
    try:
        yield mnt, (None if mounted else 1 << 20)
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_while_recording_one_line_kept_and_lost_and_the_file_is_readable(tmp_path):
    import random
    import resource
    import socket

    from tools import recording as ml

    with _small_disk(tmp_path) as (mnt, fsize):
        out, tel = mnt / "run.mcap", str(tmp_path / "tel.sock")

        def limit():
            if fsize:
                resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

        p = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--bus", "virtual", "--out", str(out),
                              "--telemetry", tel, "--duration", "5", "--rt-priority", "0"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=limit)
        try:
            assert p.stdout.readline().strip() == "READY"
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            rng = random.Random(0)  # 2000 datagrams of random doubles, more than a chunk's worth: none repeats in one
            pool = [struct.pack("<36d", *(rng.random() for _ in range(36))) for _ in range(2000)]
            t0, i = time.monotonic(), 0
            while time.monotonic() - t0 < 3.5:  # ~0.5 kB of JSON each that compresses ~2x: MBs, past the 1 MB
                try:
                    s.sendto(struct.pack("<cxxxI", b"C", i) + pool[i % 2000], tel)
                except OSError:
                    time.sleep(0.001)
                i += 1
                if i % 200 == 0:
                    time.sleep(0.002)
            _, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        assert p.returncode == 1, err
        line = one_line(err.strip())
        assert ("No space left" in line or "too large" in line) and "kept the first" in line and "lost" in line
        kept = int(line.split("kept the first ")[1].split()[0])
        log = ml.read_run(out)  # cut back to its last whole chunk; finished with its summary when that still fitted
        assert log.records == kept > 0 and log.truncated != ("finished with its summary" in line)


@contextlib.contextmanager
def _tmpfs(tmp_path, size: str):
    """A real tmpfs of `size` (root only); the test is skipped with the reason when it cannot be mounted."""
    mnt = tmp_path / f"tmpfs-{size}"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True,
                       text=True) if os.geteuid() == 0 else None
    if r is None or r.returncode != 0:
        pytest.skip(f"cannot mount a {size} tmpfs: " + ("not root" if r is None else r.stderr.strip()))
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _needs_netns():
    from tools.hil.netns import probe

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")


def test_disk_full_during_a_run_one_line_the_verdict_logs_kept_and_the_recording_finished(tmp_path):
    """issue 23 #3: `bsm-hil run` on a 2 MB tmpfs. The recording stops short of the room kept for the logs the
    verdict comes from; the run says in one line what run.mcap kept, exits 1 without a traceback, and every file
    that fits is there: the processes' logs, hil.json with a verdict, run.mcap finished with its summary."""
    import json

    from tools import recording as ml

    _needs_netns()
    with _tmpfs(tmp_path, "2m") as mnt:
        out = mnt / "o"
        r = _bsm_run("--config", str(CONFIG / "digital-1k.yaml"), "--duration", "3", "--out", str(out), "--no-plots")
        assert r.returncode == 1, r.stdout + r.stderr
        assert "Traceback" not in r.stdout + r.stderr
        line = one_line(r.stderr.strip().splitlines()[-1])
        assert "No space left" in line and "kept the first" in line and "lost" in line, r.stderr
        kept = int(line.split("kept the first ")[1].split()[0])
        for name in ("controller/controller.json", "controller/controller.npy", "emulator/emulator.json",
                     "emulator/emulator.npy", "recorder.json"):
            assert (out / name).stat().st_size > 0, name
        hil = json.loads((out / "hil.json").read_text())
        assert hil["verdict"] in ("HELD", "VIOLATED", "NOT JUDGED") and hil["recording"]["write_error"]
        log = ml.read_run(out / "run.mcap")
        assert log.records == kept > 0
        assert log.truncated != ("finished with its summary" in line)
        # what is not there is named in the line, never left half-written
        for name in ("timeseries.csv", "metrics.json"):
            assert (out / name).exists() or name in line


def _bsm_run(*argv: str) -> subprocess.CompletedProcess:
    """`bsm-hil run` as a user runs it (a subprocess: a realtime run re-executes itself in a network namespace)."""
    return subprocess.run([sys.executable, "-m", "tools.cli", "run", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_a_run_whose_logs_would_not_fit_is_refused_before_it_starts(tmp_path):
    _needs_netns()
    with _tmpfs(tmp_path, "512k") as mnt:
        r = _bsm_run("--config", str(CONFIG / "digital-1k.yaml"), "--duration", "5", "--out", str(mnt / "o"),
                     "--no-plots")
        err = r.stderr.strip()
        assert r.returncode == 2 and "free" in one_line(err) and "--out" in err
        assert not (mnt / "o" / "controller").exists()


def test_a_process_log_is_written_whole_or_not_at_all_on_a_full_disk(tmp_path):
    import numpy as np

    from hil_contracts.process import LogWriteError, write_outputs

    with _tmpfs(tmp_path, "64k") as mnt:
        with pytest.raises(LogWriteError, match=r"controller\.npy.*No space left"):
            write_outputs(mnt / "c", "controller", np.zeros((4000, 8)), tuple("abcdefgh"), {"counters": {}})
        assert (mnt / "c" / "controller.json").exists()   # the small file, from which the counters come, first
        assert not (mnt / "c" / "controller.npy").exists()  # no half file


# --- issue 23 #5: two runs at once ------------------------------------------------------------------------------
@contextlib.contextmanager
def _holder(code: str, env: dict | None = None):
    """Another process (another run's launcher, as far as the locks go) that runs `code`, prints READY and waits."""
    p = subprocess.Popen([sys.executable, "-c", code + "\nprint('READY', flush=True)\nimport time; time.sleep(60)"],
                         cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
    try:
        assert p.stdout.readline().strip() == "READY"
        yield p
    finally:
        p.kill()
        p.wait()


def test_a_second_run_into_the_same_out_is_refused_in_one_line_and_a_dead_runs_lock_is_taken_over(tmp_path):
    from tools.hil.locks import lock_out, release_all

    _needs_netns()
    out = tmp_path / "o"
    out.mkdir()
    with _holder(f"from pathlib import Path; from tools.hil.locks import lock_out; assert lock_out(Path({str(out)!r})) "
                 "is None") as other:
        r = _bsm_run("--config", str(CONFIG / "digital-1k.yaml"), "--duration", "1", "--out", str(out), "--no-plots")
        err = r.stderr.strip()
        assert r.returncode == 2 and f"another run (pid {other.pid}" in one_line(err), r.stdout + err
        assert not (out / "controller").exists()
    # the holder was killed: its flock went with it, and the next run takes the lock
    assert lock_out(out) is None
    release_all()


def test_a_second_realtime_loop_gets_the_other_cpu_or_shares_one_with_a_warning(tmp_path, monkeypatch, capsys):
    import argparse
    import tempfile

    from tools.hil.locks import release_all
    from tools.hil.placement import place_loop

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to place a second loop on")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # this test's own claims, not a real run's
    args = argparse.Namespace(timing="realtime", cpu=None)
    claim = "import sys; from tools.hil.locks import claim_cpu; assert claim_cpu([{}])[0] == {}"
    with _holder(claim.format(cpus[-1], cpus[-1]), {"TMPDIR": str(tmp_path)}) as first:
        p = place_loop(args, "world")
        assert p.cpu == cpus[-2] and p.shared_with == []
        release_all()
        with _holder(claim.format(cpus[-2], cpus[-2]), {"TMPDIR": str(tmp_path)}):
            p = place_loop(argparse.Namespace(timing="realtime", cpu=None), "world")
            if len(cpus) == 2:  # every CPU holds another run's loop: shared, said on stderr and in hil.json
                assert p.cpu == cpus[-1] and len(p.shared_with) == 1 and p.shared_with[0].startswith(f"{first.pid} ")
                err = capsys.readouterr().err
                assert "WARNING" in one_line(err.strip()) and f"CPU {cpus[-1]}" in err
    release_all()


def test_a_starved_controller_is_named_in_the_verdict():
    from tools.hil.placement import scheduling
    from tools.hil.report import _starved_note

    def snaps(wait_ms):
        a = {"on_cpu_ns": 0, "run_queue_wait_ns": 0, "involuntary_switches": 0}
        b = {"on_cpu_ns": 10**9, "run_queue_wait_ns": int(wait_ms * 1e6), "involuntary_switches": 40}
        return {"start": {"controller": a, "steal_ns": 0}, "end": {"controller": b, "steal_ns": 0}}

    starved = scheduling(snaps(400.0), 5.0)["scheduling"]
    quiet = scheduling(snaps(3.0), 5.0)["scheduling"]
    assert starved["controller_starved"] and not quiet["controller_starved"]
    note = _starved_note({"scheduling": starved, "loop_cpu": 1})
    assert note.startswith("the controller was starved") and "400 ms" in note
    assert _starved_note({"scheduling": quiet, "loop_cpu": 1}) == ""
    shared = _starved_note({"scheduling": quiet, "loop_cpu": 1, "shared_with_runs": ["123 2026-12-22 05:00:00"]})
    assert "another realtime run (pid 123" in shared
