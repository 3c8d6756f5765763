"""The ODrive profile on the world clock in emulation (issue 22 item 4), against the real processes: the
emulator stopped alone, or both processes at once (a host stall), pause the world and nothing faults, as on the
other profiles; `--clock wall` keeps the strict clock (the emulator skips what the stall took) and
`--drive external` stays on the wall clock. CAN Simple's estimates carry no counter: on the world clock the
controller counts the estimate pairs (the emulator skips none), docs/hil.md."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.helpers import ROOT
from tools.hil.netns import probe

NETNS_OK, NETNS_WHY = probe()
pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")]


def _run(tmp_path, *extra: str) -> tuple[dict, dict, dict]:
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config",
                        "config/odrive-two-axis.yaml", "--duration", "1.0", "--out", str(tmp_path), "--no-plots",
                        "--no-record", *extra], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    ctrl = json.loads((tmp_path / "controller" / "controller.json").read_text())
    emu = json.loads((tmp_path / "emulator" / "emulator.json").read_text())
    return hil, ctrl, emu


def _stop_time(tmp_path) -> float:
    ev = json.loads((tmp_path / "injections.json").read_text())["events"]
    return next(t for t, text in ev if "SIGSTOP" in text)


@pytest.mark.parametrize(("inject", "who", "least_s"), [("pause-emulator@0.3:ms=30", "emulator_alone", 0.025),
                                                       ("pause-all@0.3:ms=50", "both", 0.04)])
def test_odrive_stalls_pause_the_world_and_nothing_faults(tmp_path, inject, who, least_s):
    hil, ctrl, emu = _run(tmp_path, "--inject", inject)
    assert hil["clock"] == "world" and ctrl["clock"] == "world"
    if any("-> FAULT" in text and t < _stop_time(tmp_path) for t, text in ctrl["events"]):
        pytest.skip("a natural stall faulted the controller before the injection")
    w = hil["world"]
    print("world:", {k: v for k, v in w.items() if k != "pause_list"})
    assert w["longest_pause_s"] >= least_s and w["stalled"][who]["n"] >= 1
    assert ctrl["final_state"] != "FAULT", ctrl["events"]
    assert emu["counters"]["watchdog_trips"] == 0 and emu["counters"]["samples_skipped"] == 0
    assert hil["verdict"] == "HELD" and hil["duration_covered_s"] >= 1.0


def test_odrive_emulator_stopped_faults_on_the_strict_wall_clock(tmp_path):
    hil, ctrl, emu = _run(tmp_path, "--inject", "pause-emulator@0.3:ms=30", "--clock", "wall")
    assert hil["clock"] == "wall" and ctrl["clock"] == "wall"
    assert ctrl["final_state"] == "FAULT" and "ENCODER_TIMEOUT" in hil["controller"]["fault_bits"]
    assert emu["counters"]["samples_skipped"] >= 20
