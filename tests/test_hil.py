"""The two-process loop over a real bus transport (udp_multicast in a private namespace)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from can_dbc.transport import BusSpecError, open_bus, parse_bus_spec
from tests.helpers import CONFIG, ROOT
from tools.hil.netns import probe

NETNS_OK, NETNS_WHY = probe()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")


def bsm(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_multicast_refused_in_the_host_namespace():
    with pytest.raises(BusSpecError, match="refusing to send multicast"):
        open_bus("udp-netns")


def test_bus_spec_parsing():
    assert str(parse_bus_spec("socketcan:can0")) == "socketcan:can0"
    assert parse_bus_spec("udp-netns").kind == "udp-netns"
    with pytest.raises(BusSpecError, match="unknown bus"):
        parse_bus_spec("carrier-pigeon")


@needs_netns
def test_lockstep_over_the_bus_is_bit_identical_to_the_in_process_sim(tmp_path, paper):
    from firmware_py.runtime import TICK_COLUMNS  # noqa: F401  (documented columns)
    from tools.hil.launcher import join_logs
    from tools.sim.simulator import simulate

    r = bsm("run", "--no-fail",
            "--bus", "udp-netns", "--timing", "lockstep", "--duration", "0.4", "--out", str(tmp_path),
            "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    sc = paper.with_overrides(duration_s=0.4)
    ctrl = np.load(tmp_path / "controller" / "controller.npy")
    truth = np.load(tmp_path / "emulator" / "emulator.npy")
    over_bus = join_logs(sc, ctrl, truth)
    in_process = simulate(sc).series
    assert over_bus.shape == in_process.shape == (4001, 13)
    assert np.array_equal(over_bus, in_process)  # bit for bit, every column, every tick
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["bus"].startswith("udp-netns")
    assert hil["encoder_frames"]["lost"] == 0 and hil["torque_frames"]["lost"] == 0
    assert hil["controller"]["fault_bits"] == []
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["all_constraints_held"]


@needs_netns
def test_realtime_run_mechanics(tmp_path):
    r = bsm("run", "--no-fail", "--bus", "udp-netns", "--timing", "realtime", "--ctrl-hz", "1000", "--duration", "1.5",
            "--out", str(tmp_path), "--no-plots")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "wake-up lateness" in r.stdout and "SCHED_FIFO" in r.stdout  # RT setup outcome printed
    hil = json.loads((tmp_path / "hil.json").read_text())
    e, t = hil["encoder_frames"], hil["torque_frames"]
    # mechanics, not timing: frames flow both ways for the whole run (the controller keeps sending zero
    # torque even if a host stall faulted it, which this loaded VM can do; the report then says so)
    assert e["accepted"] > 1000 and e["bad_crc"] == 0 and e["repeat"] == 0
    assert t["sent"] > 1000 and t["accepted_enabled"] > 0 and t["bad_crc"] == 0
    if hil["controller"]["final_state"] == "FAULT":
        print("controller faulted (host stall?):", hil.get("host_stalls"))
    # every frame is accounted for: accepted ones were sent; a counter gap is a loss or a sample the
    # emulator skipped in a host stall (never sent), so accepted + lost covers what was sent
    assert e["accepted"] <= e["sent"] and e["accepted"] + e["lost"] >= e["sent"] - 5
    assert hil["wake_lateness_us"]["p50"] >= 0.0
    print("lateness [us]", hil["wake_lateness_us"], "work [us]", hil["work_us"])


@needs_netns
def test_sigint_stops_everything_and_keeps_the_logs(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail",
                          "--bus", "udp-netns", "--ctrl-hz", "1000",
                          "--duration", "30", "--out", str(tmp_path), "--no-plots", "--quiet"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not (tmp_path / "run.mcap").exists() and time.monotonic() < deadline:  # the recorder is up
        time.sleep(0.1)
    time.sleep(4.0)  # controller and emulator started and enabled, well before the 30 s run ends
    os.kill(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, out + err
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["interrupted"] and hil["ticks_with_law"] > 0
    assert (tmp_path / "timeseries.csv").exists()
    assert "Traceback" not in err


def test_bad_config_stops_before_any_process(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((CONFIG / "paper.yaml").read_text().replace("m1: 0.2", "m1: -0.2"))
    r = bsm("run", "--config", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "model.m1: must be >= 0.001" in r.stderr and not (tmp_path / "o").exists()


@needs_netns
def test_digital_law_lockstep_over_the_bus_matches_the_sim_with_delays_and_jitter(tmp_path):
    """digital-1k has transport delays, jitter and 17-bit encoders: still bit-identical in lockstep."""
    from hil_contracts.scenario import load_scenario
    from tools.hil.launcher import join_logs
    from tools.sim.simulator import simulate

    cfg = CONFIG / "digital-1k.yaml"
    r = bsm("run", "--no-fail", "--config", str(cfg), "--bus", "udp-netns", "--timing", "lockstep", "--duration", "1.0",
            "--seed", "5", "--out", str(tmp_path), "--no-plots", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    sc = load_scenario(cfg).with_overrides(duration_s=1.0, seed=5)
    over_bus = join_logs(sc, np.load(tmp_path / "controller" / "controller.npy"),
                         np.load(tmp_path / "emulator" / "emulator.npy"))
    assert np.array_equal(over_bus, simulate(sc).series)


EXTERNAL_DRIVE_SCRIPT = """
import signal, subprocess, sys, time
cfg, out = sys.argv[1], sys.argv[2]
# the "real drive": the emulator, started by someone else, already on the bus
drive = subprocess.Popen([sys.executable, "-m", "plant_emulator", "--config", cfg, "--bus", "udp-netns",
                          "--timing", "realtime", "--out", out + "/drive"], stdout=subprocess.PIPE, text=True)
for line in drive.stdout:
    if line.strip() == "READY":
        break
r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", cfg, "--bus", "udp-netns",
                    "--drive", "external", "--duration", "1.0", "--out", out + "/run", "--no-plots"],
                   capture_output=True, text=True, timeout=120)
drive.send_signal(signal.SIGTERM)
drive.wait(timeout=30)
print(r.stdout)
print(r.stderr, file=sys.stderr)
sys.exit(r.returncode)
"""


@needs_netns
@pytest.mark.parametrize("config", ["digital-1k.yaml", "cia402-two-axis.yaml"])
def test_external_drive_mode_runs_only_the_controller_and_reports_without_truth(tmp_path, config):
    """`bsm-hil run --drive external` (a real drive on the bus): no emulator started, the controller enabled,
    supervised and stopped, a report on measured positions and the observer's velocity. The 'real drive' here
    is an emulator someone else started in the same private namespace (on cia402: two CiA 402 nodes, which the
    controller brings up over SDO/NMT and clocks with its SYNC)."""
    from tools.hil.netns import HOST_NETNS_ENV, current_netns, unshare_command

    script = tmp_path / "drive.py"
    script.write_text(EXTERNAL_DRIVE_SCRIPT)
    env = dict(os.environ, **{HOST_NETNS_ENV: current_netns()})
    cmd = [*unshare_command(), sys.executable, "-m", "tools.hil.netns", sys.executable, str(script),
           str(ROOT / "config" / config), str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    run = tmp_path / "run"
    assert not (run / "emulator").exists()  # the launcher started no emulator
    assert "EXTERNAL drive" in p.stdout and "no ground truth" in p.stdout
    hil = json.loads((run / "hil.json").read_text())
    m = json.loads((run / "metrics.json").read_text())
    assert hil["drive"] == "external" and hil["torque_frames"]["accepted_enabled"] is None
    # mechanics, not timing: a host stall may fault the controller early (then it sends zero torque to the end);
    # a real drive cannot pause, so this mode stays on the wall clock and any stall faults it, by design
    c = hil["controller"]
    stall_fault = bool(set(c["fault_bits"]) & {"ENCODER_TIMEOUT", "OVERRUN_LIMIT"}
                       or any("SYNC lost" in t for _, t in c["events"]))
    if hil["ticks_with_law"] <= 20 and stall_fault:
        pytest.xfail(f"a host stall faulted the wall-clock external-drive run after {hil['ticks_with_law']} ticks "
                     f"({c['fault_bits']}, {hil.get('host_stalls')})")
    assert hil["ticks_with_law"] > 20, (hil["controller"], hil.get("host_stalls"))
    if stall_fault and (hil.get("host_stalls") or {}).get("detected"):
        # faulted by a stall the run's own detector saw, after the law ran: a torque went out on every law tick up
        # to the fault (a clean-clone CI run: ENCODER_TIMEOUT after 199 ticks, 5 samples missed in a stall)
        assert hil["torque_frames"]["sent"] >= hil["ticks_with_law"], (hil["controller"], hil.get("host_stalls"))
    else:
        assert hil["torque_frames"]["sent"] > 300, (hil["controller"], hil.get("host_stalls"))
    assert m["ground_truth"] is False and m["all_true_constraints_held"] is None
    assert "margin_delta1" in m["joints"][0] and "margin_delta2_true" not in m["joints"][0]
    drive = json.loads((tmp_path / "drive" / "emulator.json").read_text())
    assert drive["counters"]["torque_ok"] > 20  # the drive really got enabled torque from this controller
    if config.startswith("cia402"):
        assert all(n["sync"] > 20 and n["nmt"] == "PRE-OPERATIONAL" for n in drive["nodes"])  # clocked, then stopped


@pytest.mark.parametrize(("extra", "what"), [
    (["--timing", "lockstep"], "lockstep needs the emulator"),
    (["--bus", "udp-netns"], "private network namespace of its own"),
    (["--bus", "virtual"], "in-process only"),
])
def test_external_drive_mode_refuses_what_cannot_work(extra, what):
    r = bsm("run", "--drive", "external", *extra, "--duration", "0.5", "--out", "/tmp/bsm-hil-ext-refused")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and what in r.stderr, r.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_or_sighup_of_the_launcher_stops_like_ctrl_c(tmp_path, sig):
    """kill -TERM (or the terminal closing) of `bsm-hil run`: E-stop and Disable go on the bus, the torque that
    follows is zero and disabled within 2 periods, the report is written, exit 128 + signal."""
    import re
    import time

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail",
                          "--config", str(CONFIG / "digital-1k.yaml"),
                          "--duration", "30", "--out", str(out), "--no-plots", "--quiet"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # well into the enabled run: the recording holds a few seconds of the law's telemetry (~0.9 MB/s), however
    # long a loaded host took to start (a fixed 3 s once fell before the first enabled tick at load 12)
    deadline = time.monotonic() + 90
    rec = out / "run.mcap"
    while not (rec.exists() and rec.stat().st_size > 2_000_000) and time.monotonic() < deadline:
        time.sleep(0.05)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 128 + sig, err
    assert (out / "hil.json").is_file() and json.loads((out / "hil.json").read_text())["interrupted"]
    log = tmp_path / "bus.log"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "export", str(out / "run.mcap"), "--format", "log",
                        "-o", str(log)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    frames = re.findall(r"\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#([0-9A-F]*)", log.read_text())
    disable = next(i for i, (_, fid, data) in enumerate(frames) if fid == "020" and data[:2] == "00")
    assert any(fid == "010" for _, fid, _ in frames[:disable + 1])   # the E-stop came first (or with it)
    torques = [data for _, fid, data in frames[disable:] if fid == "110"]
    assert torques, "no torque frame after the Disable"
    # Torque frame: Torque1 int16, Torque2 int16 (bytes 0-3), then counter, echo, flags (byte 6)
    first_zero = next(i for i, d in enumerate(torques) if d[:8] == "00000000" and int(d[12:14], 16) & 1 == 0)
    assert first_zero <= 2, torques[:4]
    assert all(d[:8] == "00000000" for d in torques[first_zero:])


def test_a_run_whose_controller_faulted_exits_1_unless_no_fail(tmp_path):
    """A run that did not hold (the controller faulted, or a constraint was violated) exits 1 with one line saying
    why; --no-fail keeps exit 0 (the fault suite and the benchmarks fault on purpose)."""
    args = ["--config", str(CONFIG / "digital-1k.yaml"), "--bus", "udp-netns", "--timing", "realtime",
            "--duration", "1.0", "--no-plots", "--quiet", "--inject", "drop-burst@0.3:n=6"]
    r = bsm("run", *args, "--out", str(tmp_path / "a"))
    hil = json.loads((tmp_path / "a" / "hil.json").read_text())
    assert hil["controller"]["fault_bits"], hil["controller"]   # the burst faulted it (ENCODER_TIMEOUT)
    assert r.returncode == 1 and "exit 1: controller FAULT" in r.stderr, r.stderr
    r = bsm("run", "--no-fail", *args, "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr


def test_join_logs_takes_the_last_truth_row_of_a_sample_and_skips_samples_without_one(paper):
    """The tick log joined to the truth by sample index: a tick whose sample the emulator never logged has no row, a
    sample logged twice joins its last row, the ticks that did not run the law (index -1) none."""
    from firmware_py.runtime import TICK_COLUMNS
    from plant_emulator.process import TRUTH_COLUMNS
    from tools.hil.launcher import join_logs
    from tools.sim.simulator import COLUMNS

    ci, ti = TICK_COLUMNS.index, TRUTH_COLUMNS.index
    ctrl = np.arange(6 * len(TICK_COLUMNS), dtype=float).reshape(6, -1)
    ctrl[:, ci("sample_index")] = [3, -1, 7, 5, 3, 9]
    truth = np.arange(4 * len(TRUTH_COLUMNS), dtype=float).reshape(4, -1) + 0.5
    truth[:, ti("index")] = [5, 3, 7, 3]  # sample 3 twice (the later row wins), sample 9 never
    rows = join_logs(paper, ctrl, truth)
    assert rows.shape == (4, len(COLUMNS))
    assert list(rows[:, COLUMNS.index("t")]) == list(ctrl[[0, 2, 3, 4], ci("t")])
    assert list(rows[:, COLUMNS.index("q1")]) == list(truth[[3, 2, 0, 3], ti("q1")])
    assert list(rows[:, COLUMNS.index("s2")]) == list(ctrl[[0, 2, 3, 4], ci("s2")])


@pytest.mark.parametrize("interrupted", [True, False])
def test_a_run_whose_law_never_ran_still_writes_hil_json_not_judged(tmp_path, capsys, interrupted):
    """A signal during a loaded host's start-up (or a fault before the first enabled tick): the processes' logs
    hold no enabled tick. The report still writes hil.json, NOT JUDGED with the controller's events, and exits
    130 when a signal stopped it (the launcher maps that to 128 + the signal), 1 otherwise."""
    from types import SimpleNamespace

    from firmware_py.runtime import TICK_COLUMNS
    from hil_contracts.scenario import load_scenario
    from plant_emulator.process import TRUTH_COLUMNS
    from tools.hil.report import report

    sc = load_scenario(CONFIG / "digital-1k.yaml")
    for name, cols, info in (
            ("controller", TICK_COLUMNS, {"counters": {}, "final_state": "DISABLED", "fault_bits": 0,
                                          "events": [[1.0, "DISABLED -> ENABLED"]], "overruns": 0}),
            ("emulator", TRUTH_COLUMNS, {"counters": {}, "events": [], "completed": False})):
        d = tmp_path / name
        d.mkdir()
        (d / f"{name}.json").write_text(json.dumps(info))
        np.save(d / f"{name}.npy", np.zeros((0, len(cols))))
    args = SimpleNamespace(timing="realtime", check=False, no_fail=False)
    rc = report(tmp_path, sc, args, parse_bus_spec("udp-netns"), interrupted)
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert rc == (130 if interrupted else 1)
    assert hil["verdict"] == "NOT JUDGED" and hil["ticks_with_law"] == 0 and hil["interrupted"] is interrupted
    assert hil["controller"]["events"] == [[1.0, "DISABLED -> ENABLED"]]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "never ran the law" in err
