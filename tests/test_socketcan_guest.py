"""Tests that need a real SocketCAN vcan0 (docs/vcan.md).

Where vcan0 comes from is decided once in tests/socketcan_tier.py: the host's kernel when it has CAN (a
vcan0 in a private network namespace per command), else the project's User-Mode Linux guest
(scripts/vcan-guest.sh, installed from the Debian mirror on first use). With neither, every test in this
module is skipped with the reason (shown by `pytest -rs`). Nothing here passes silently.

The guest maps every read fault on never-written anonymous memory as its own host mapping, and
the host's vm.max_map_count (65530) caps that at ~250 MB per process. The project's logs are sized
from the run and written once when allocated (firmware_py/runtime.py), so no workaround is needed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.socketcan_tier import tier

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "paper.yaml"

SUBPROCESS_TIMEOUT_S = 180     # a bit more than the guest's own limit (120 s)
RUN_ENV: dict[str, str] = {}


def on_vcan(cmd: list[str], *, cwd: Path, rw: list[Path] = (), env: dict[str, str] | None = None,
            timeout: float = SUBPROCESS_TIMEOUT_S) -> subprocess.CompletedProcess:
    """Run cmd where vcan0 is (host namespace or guest; in the guest cwd and rw dirs are writable)."""
    return tier().run(cmd, cwd=cwd, rw=rw, env=env, timeout=timeout)


@pytest.fixture(autouse=True)
def _need_vcan0() -> None:
    if not tier().ok:
        pytest.skip(f"no SocketCAN vcan0: {tier().reason}")


def _cli_run(tmp_path: Path, out: Path, timing: str, duration: float, *extra: str,
             config: Path = CONFIG) -> subprocess.CompletedProcess:
    cwd = tmp_path / "guest-cwd"
    cwd.mkdir(exist_ok=True)
    cmd = [sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", str(config), "--bus", "socketcan:vcan0",
           "--timing", timing, "--duration", str(duration), "--out", str(out), "--no-plots", "--quiet", *extra]
    return on_vcan(cmd, cwd=cwd, rw=[tmp_path], env=RUN_ENV)


def _explain(r: subprocess.CompletedProcess) -> str:
    return f"exit {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"


ROUND_TRIP = textwrap.dedent("""
    import json, time
    import can
    frames = [
        (0x010, False, bytes([2, 1, 0, 0, 0, 0, 7, 0xA5])),
        (0x100, False, bytes(range(8))),
        (0x110, False, b"\\xff\\x00\\x80\\x7f\\x01\\xfe\\x01\\x5a"),
        (0x7FF, False, b""),
        (0x1ABCDE0F, True, b"\\x11\\x22\\x33"),
    ]
    tx = can.Bus(interface="socketcan", channel="vcan0")
    rx = can.Bus(interface="socketcan", channel="vcan0")
    t_before = time.time()
    for fid, ext, data in frames:
        tx.send(can.Message(arbitration_id=fid, is_extended_id=ext, data=data), timeout=1.0)
    got = []
    for _ in frames:
        m = rx.recv(timeout=5.0)
        if m is None:
            break
        got.append({"id": m.arbitration_id, "ext": m.is_extended_id, "data": m.data.hex(), "dlc": m.dlc,
                    "ts": m.timestamp, "channel": m.channel, "error": m.is_error_frame})
    extra = rx.recv(timeout=0.2)
    t_after = time.time()
    info = rx.channel_info
    tx.shutdown(); rx.shutdown()
    print(json.dumps({"sent": [[f, e, d.hex()] for f, e, d in frames], "got": got, "extra": extra is not None,
                      "t_before": t_before, "t_after": t_after, "channel_info": info}))
""")


def test_python_can_round_trip_on_vcan0(tmp_path):
    r = on_vcan([sys.executable, "-c", ROUND_TRIP], cwd=tmp_path)
    assert r.returncode == 0, _explain(r)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    sent, got = res["sent"], res["got"]
    assert len(got) == len(sent), res
    for (fid, ext, data), m in zip(sent, got, strict=True):
        assert (m["id"], m["ext"], m["data"], m["dlc"]) == (fid, ext, data, len(data) // 2), m
        assert not m["error"]
        assert m["channel"] == "vcan0"
    # Kernel receive timestamps (SO_TIMESTAMPNS): real wall-clock times taken between send and receive,
    # in order. A sanity check of where they come from, not a latency bound.
    ts = [m["ts"] for m in got]
    assert all(res["t_before"] <= t <= res["t_after"] for t in ts), (res["t_before"], ts, res["t_after"])
    assert ts == sorted(ts)
    assert not res["extra"], "a frame arrived that was not sent"


def test_lockstep_over_vcan0_is_bit_identical_to_sim(tmp_path):
    hil = tmp_path / "hil"
    r = _cli_run(tmp_path, hil, "lockstep", 0.3)
    assert r.returncode == 0, _explain(r)
    for f in ("timeseries.csv", "metrics.json", "hil.json", "controller/controller.npy", "emulator/emulator.npy"):
        assert (hil / f).is_file(), f"bsm-hil run wrote no {f}\n{_explain(r)}"

    sim = tmp_path / "sim"
    s = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(CONFIG), "--duration", "0.3",
                        "--out", str(sim), "--no-plots", "--no-compare", "--quiet", "--csv"],
                       cwd=ROOT, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert s.returncode == 0, _explain(s)

    a, b = (hil / "timeseries.csv").read_bytes(), (sim / "timeseries.csv").read_bytes()
    assert len(a.splitlines()) > 1, "empty timeseries from the bus run"
    assert a == b, "lockstep over socketcan:vcan0 differs from the in-process sim"

    info = json.loads((hil / "hil.json").read_text())
    assert info["bus"] == "socketcan:vcan0"
    assert info["timing"] == "lockstep"
    assert info["encoder_frames"]["lost"] == 0, info["encoder_frames"]
    assert info["torque_frames"]["lost"] == 0, info["torque_frames"]


def test_realtime_over_vcan0_mechanics(tmp_path):
    """1 kHz realtime over vcan0: frames flow both ways. Timing is printed, never asserted.

    With one (slow, UML) CPU shared by controller, plant, launcher and recorder, the controller can
    miss two encoder periods in a row and latch ENCODER_TIMEOUT (firmware max_missed=2), or (seen with the paper's
    10 kHz law run at 1 kHz, before this test used digital-1k) missed periods can drive the arm past the monitor's
    max_speed (ENCODER_IMPLAUSIBLE); after that it sends only disabled torque, so `accepted_enabled` stays small.
    Under load this can happen on the very first enabled tick, before any enabled torque reaches the plant.
    That outcome (a timing fault, whatever came through before it) is reported as XFAIL
    with the numbers (never a silent pass); BSM_HIL_VCAN_STRICT=1 makes it a failure.
    """
    out = tmp_path / "rt"
    r = _cli_run(tmp_path, out, "realtime", 1.0, config=ROOT / "config" / "digital-1k.yaml")  # the 1 kHz product loop
    assert r.returncode == 0, _explain(r)
    assert (out / "hil.json").is_file(), _explain(r)
    info = json.loads((out / "hil.json").read_text())
    enc, tq, lat = info["encoder_frames"], info["torque_frames"], info["wake_lateness_us"]
    ctrl = info["controller"]
    summary = (f"vcan0 ({tier().name}) realtime 1 kHz, 1 s: wake lateness [us] "
               + "  ".join(f"{k} {v:.1f}" for k, v in lat.items())
               + f" (over {info['ticks_with_law']} logged ticks); overruns {info['overruns']}; "
               f"encoder sent {enc['sent']} accepted {enc['accepted']} lost {enc['lost']} stale {enc['stale']}; "
               f"torque sent {tq['sent']} applied {tq['accepted_enabled']} lost {tq['lost']}; "
               f"controller {ctrl['final_state']} {ctrl['fault_bits']}")
    print("\n" + summary)
    assert info["bus"] == "socketcan:vcan0"
    assert info["timing"] == "realtime"
    assert enc["accepted"] > 500, (enc, ctrl)
    assert tq["sent"] > 500, (tq, ctrl)
    # faults the one-CPU guest's timing causes: missed periods (ENCODER_TIMEOUT), a stall (OVERRUN_LIMIT), or the
    # paper's 10 kHz law at 1 kHz with missed periods driving the arm past max_speed (ENCODER_IMPLAUSIBLE: seen,
    # joint 2 at 12.8 rad/s in the emulator's truth)
    timing_fault = ctrl["final_state"] == "FAULT" and set(ctrl["fault_bits"]) <= {
        "ENCODER_TIMEOUT", "OVERRUN_LIMIT", "ENCODER_IMPLAUSIBLE"}
    if tq["accepted_enabled"] <= 500 and timing_fault and not os.environ.get("BSM_HIL_VCAN_STRICT"):
        why = next((text for _, text in reversed(ctrl["events"]) if "-> FAULT" in text), "?")
        pytest.xfail(f"controller latched a fault on the one-CPU guest ({why}); " + summary)
    assert tq["accepted_enabled"] > 500, (tq, ctrl)   # enabled torque really reached the plant
