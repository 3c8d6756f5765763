"""Analysis speed on a large recording: ~7 million MCAP records, or one hour (issue 25: `bsm-hil analyze` <= 60 s).

Generates a synthetic run with the recorder's conventions (tools/mcap_synth.py: per 1 kHz cycle an
Encoder and a Torque frame raw and decoded, /ctrl/loop, /ctrl/state, /plant/truth; status frames at
100 Hz: ~7.4 records per cycle), cached under the temp directory, then times `bsm-hil analyze`'s
steps. Figures only, never an assertion.

--file RUN.mcap (one hour: benchmarks/synth_hour.py, README command 1's topic mix, 30.2 M records) times
instead, side by side: the chunks read by one process (read_run) and by all CPUs (tools.recording.parallel, what
analyze does), their ratio, and `bsm-hil analyze RUN.mcap` as a user runs it, the whole command.

--file RUN.mcap --against /work/main times `bsm-hil analyze RUN.mcap` of that tree (its .venv/bin/bsm-hil) and of
this one, interleaved (--repeat N pairs), each the whole command: wall time and CPU-s (user + sys of the command
and the processes it forks; a fair measure on a loaded host, where wall time is not), their ratios, and whether
the two report.json are the same figure for figure (their own timings, timing_s, aside).

Usage: python benchmarks/bench_analyze.py [--records 7000000] [--keep] [--no-plots]
       python benchmarks/bench_analyze.py --file /tmp/bsm-hour.mcap [--no-serial]
       python benchmarks/bench_analyze.py --file /tmp/bsm-hour.mcap --against /work/main [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools import analysis as an  # noqa: E402
from tools import recording as ml  # noqa: E402
from tools.recording.parallel import read_run_parallel  # noqa: E402
from tools.recording.synth import Synthetic, write_synthetic_run  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RECORDS_PER_CYCLE = 7.4
REFERENCE = "target: ~7 million records (one hour at 1 kHz of frames) analysed in <= 60 s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=7_000_000)
    ap.add_argument("--keep", action="store_true", help="keep the generated file for the next run")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--file", help="time this recording: serial vs parallel read, and bsm-hil analyze end to end")
    ap.add_argument("--no-serial", action="store_true", help="with --file: skip the one-process read")
    ap.add_argument("--against", metavar="TREE", help="with --file: time TREE's bsm-hil analyze beside this tree's")
    ap.add_argument("--repeat", type=int, default=1, help="with --against: pairs of runs, interleaved")
    args = ap.parse_args()
    if args.file and args.against:
        return side_by_side(Path(args.file), Path(args.against), args.repeat, args.no_plots)
    if args.file:
        return one_hour(Path(args.file), args.no_serial, args.no_plots)
    cycles = math.ceil(args.records / RECORDS_PER_CYCLE)
    path = Path(tempfile.gettempdir()) / f"bsm-bench-analyze-{cycles}.mcap"
    print(f"bench_analyze: Python {platform.python_version()}, {os.cpu_count()} CPUs; {REFERENCE}")
    if not path.exists():
        t0 = time.perf_counter()
        syn = write_synthetic_run(path, Synthetic(cycles, drop_encoder={10, 1000}, dup_torque={20},
                                                   late={5: 200_000}))
        print(f"generated {syn.messages} records ({cycles} cycles = {cycles / 1000 / 60:.1f} min at 1 kHz) in "
              f"{time.perf_counter() - t0:.1f} s: {path.stat().st_size / 1e6:.0f} MB")
    else:
        print(f"using cached {path} ({path.stat().st_size / 1e6:.0f} MB)")
    t0 = time.perf_counter()
    rd = an.load(path)
    t_load = time.perf_counter() - t0
    total = sum(rd.counts.values())
    t0 = time.perf_counter()
    a = an.analyze(rd)
    t_an = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        images = [] if args.no_plots else an.write_plots(Path(d), [a])
        an.write_html(Path(d), [a], images)
        t_out = time.perf_counter() - t0
    read = len(rd.frames) + len(rd.state or ()) + len(rd.truth or ())
    t_all = t_load + t_an + t_out
    print(f"records in file {total}; parsed (/can/rx, /ctrl/state, /plant/truth) {read}")
    print(f"  read + columns {t_load:6.1f} s  ({total / t_load / 1e6:.2f} M records/s through the file, "
          f"{read / t_load / 1e6:.2f} M parsed/s)")
    print(f"  analysis       {t_an:6.1f} s")
    print(f"  plots + HTML   {t_out:6.1f} s")
    print(f"  total          {t_all:6.1f} s   (target <= 60 s for ~7 M records)")
    hour = 3_600_000 * RECORDS_PER_CYCLE
    print(f"  extrapolated to one hour of the full topic set ({hour / 1e6:.1f} M records): "
          f"~{t_all * hour / total:.0f} s")
    r = a.report
    print(f"  check: frames lost {sum(v.get('lost', 0) for v in r['frames']['per_id'].values())} (2 injected), "
          f"duplicates {sum(v.get('duplicate', 0) for v in r['frames']['per_id'].values())} (1 injected), "
          f"lateness max {r['loop']['lateness_us']['max']} us (200 injected)")
    if not args.keep:
        path.unlink()


def one_hour(path: Path, no_serial: bool, no_plots: bool) -> None:
    topics = {ml.TOPIC_RAW, ml.TOPIC_STATE, ml.TOPIC_TRUTH, ml.TOPIC_EVENTS}  # what analyze reads
    print(f"bench_analyze: Python {platform.python_version()}, {len(os.sched_getaffinity(0))} CPUs; {path} "
          f"({path.stat().st_size / 1e6:.0f} MB); load average {os.getloadavg()[0]:.1f}")
    print("target (issue 25 item 5): one hour of README command 1's recording analysed in <= 60 s")
    t0 = time.perf_counter()
    par = read_run_parallel(path, topics)
    t_par = time.perf_counter() - t0
    print(f"  chunks read by all CPUs   {t_par:6.1f} s  ({par.records / 1e6:.1f} M records)")
    del par
    if not no_serial:
        t0 = time.perf_counter()
        ser = ml.read_run(path, topics)
        t_ser = time.perf_counter() - t0
        print(f"  chunks read by one process {t_ser:5.1f} s  (parallel / serial = {t_par / t_ser:.2f})")
        del ser
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "tools.cli", "analyze", str(path), "--out", d, "--quiet"]
        cmd += ["--no-plots"] if no_plots else []
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=Path(__file__).resolve().parent.parent).returncode
        t_cli = time.perf_counter() - t0
    print(f"  bsm-hil analyze (the whole command{', no plots' if no_plots else ''}) {t_cli:.1f} s, exit {rc} "
          f"(target <= 60 s); load average after {os.getloadavg()[0]:.1f}")



def _analyze(bsm_hil: str, path: Path, out: Path, no_plots: bool) -> tuple[float, float, int]:
    """One `bsm-hil analyze` as a user runs it: (wall s, CPU-s of it and its forked readers, exit code)."""
    cmd = [bsm_hil, "analyze", str(path), "--out", str(out), "--quiet"] + (["--no-plots"] if no_plots else [])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, stdout=subprocess.DEVNULL).returncode
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), rc


def _figures(out: Path) -> dict:
    r = json.loads((out / "report.json").read_text())
    for run in r.get("runs", [r]):
        run.pop("timing_s", None)
    return r


def side_by_side(path: Path, other: Path, repeat: int, no_plots: bool) -> None:
    ours = str(Path(sys.executable).with_name("bsm-hil"))
    theirs = str(other / ".venv" / "bin" / "bsm-hil")
    print(f"bench_analyze: {len(os.sched_getaffinity(0))} CPUs; {path} ({path.stat().st_size / 1e6:.0f} MB); "
          f"load average {os.getloadavg()[0]:.1f}; target (issue 25 item 5): one hour analysed in <= 60 s")
    rows: dict[str, list[tuple[float, float, int]]] = {"theirs": [], "ours": []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeat):
            for name, exe in (("theirs", theirs), ("ours", ours)):
                out = Path(d) / f"{name}{i}"
                rows[name].append(_analyze(exe, path, out, no_plots))
                wall, cpu, rc = rows[name][-1]
                label = f"{other} (before)" if name == "theirs" else f"{ROOT} (this tree)"
                print(f"  run {i + 1}: {label:40s} {wall:7.1f} s wall, {cpu:7.1f} CPU-s, exit {rc}; "
                      f"load average {os.getloadavg()[0]:.1f}", flush=True)
        same = _figures(Path(d) / "theirs0") == _figures(Path(d) / "ours0") if rows["ours"][0][2] == 0 else False
    for k, (a, b) in enumerate(zip(rows["ours"], rows["theirs"], strict=True)):
        print(f"  pair {k + 1}: this tree / before = {a[0] / b[0]:.2f} in wall time, {a[1] / b[1]:.2f} in CPU-s")
    print(f"  report.json figure for figure the same as before's (timing_s aside): {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
