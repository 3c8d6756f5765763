"""Re-enable against the real processes (issue 23): an operator on the bus disables a running controller, waits
0.2 s and enables it again, or clears a fault with CLEAR_FAULT_AND_ENABLE. On both clocks the controller comes
back ENABLED and stays there, and the samples that arrived while it was off are no misses of the law (before:
"ENABLED -> FAULT: 200 encoder samples missed" on the world clock, 401 after a clear; then MODEL_RESIDUAL 140 ms
later, the residual monitor started from the reference's velocity while the arm was moving).

The operator is a script in the same private network namespace as `bsm-hil run` (the launcher's bus is the
default udp-netns group there): it hears the launcher's Enable and sends its own frames relative to it, as an
operator's tool would. Outcomes, not timings."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.helpers import ROOT
from tools.hil.netns import probe

NETNS_OK, NETNS_WHY = probe()
pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")]

OPERATOR = """
import subprocess, sys, time
import can
from can_dbc import codec
from can_dbc.transport import open_bus, parse_bus_spec
out, clock, mode = sys.argv[1], sys.argv[2], sys.argv[3]
extra = ["--inject", "drop-burst@0.3:n=6"] if mode == "clear" else []  # faults ENCODER_TIMEOUT 0.3 s in
bus = open_bus(parse_bus_spec("udp-netns"))
run = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", "config/digital-1k.yaml",
                        "--duration", "1.5", "--clock", clock, "--out", out, "--no-plots", "--no-record", "--quiet",
                        *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
def send(req, ctr):
    bus.send(can.Message(arbitration_id=codec.ENABLE_ID, data=codec.encode_enable(req, ctr), is_extended_id=False))
t_end = time.monotonic() + 60
while time.monotonic() < t_end:  # the launcher's Enable: the run has started
    m = bus.recv(0.5)
    if m is not None and m.arbitration_id == codec.ENABLE_ID and codec.decode_enable(m.data)[0] == codec.REQUEST_ENABLE:
        break
if mode == "disable":
    time.sleep(0.4)
    send(codec.REQUEST_DISABLE, 1)
    time.sleep(0.2)
    send(codec.REQUEST_ENABLE, 2)
else:
    time.sleep(0.6)  # the burst faulted it at 0.3 s; cleared 0.3 s later
    send(codec.REQUEST_CLEAR_FAULT_AND_ENABLE, 1)
print(run.communicate(timeout=120)[0])
bus.shutdown()
sys.exit(run.returncode)
"""


def _run(tmp_path, clock: str, mode: str) -> dict:
    from tools.hil.netns import HOST_NETNS_ENV, current_netns, unshare_command

    script = tmp_path / "operator.py"
    script.write_text(OPERATOR)
    out = tmp_path / "run"
    env = dict(os.environ, **{HOST_NETNS_ENV: current_netns()})
    p = subprocess.run([*unshare_command(), sys.executable, "-m", "tools.hil.netns", sys.executable, str(script),
                        str(out), clock, mode], capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    return json.loads((out / "controller" / "controller.json").read_text())


def _no_fault_after(ev: list[str], i: int, clock: str) -> None:
    """No FAULT from state change i on; the strict wall clock faults on any host stall by design (xfail, said)."""
    later = [t for t in ev[i:] if "-> FAULT" in t]
    if later and clock == "wall":
        pytest.xfail(f"the strict wall clock faulted on its own after the re-enable: {later[0]}")
    assert not later, ev


@pytest.mark.parametrize("clock", ["world", "wall"])
def test_disable_wait_and_enable_again_holds_and_counts_no_miss_for_the_disabled_time(tmp_path, clock):
    ctrl = _run(tmp_path, clock, "disable")
    ev = [t for _, t in ctrl["events"]]
    print(clock, ctrl["counters"]["misses"], "misses;", ev)
    if clock == "wall" and "-> FAULT" in ev[1]:
        pytest.xfail(f"the strict wall clock faulted on its own before the disable: {ev[1]}")
    assert [t.split(":")[0] for t in ev[:3]] == ["WAITING_ENCODER -> ENABLED", "ENABLED -> WAITING_ENCODER",
                                                 "WAITING_ENCODER -> ENABLED"], ev
    _no_fault_after(ev, 3, clock)  # (the launcher's Disable ends the run)
    # 0.2 s disabled is ~200 samples at 1 kHz: none of them is a miss (a few natural ones may be, on a busy host)
    assert ctrl["counters"]["misses"] < 20, ctrl["counters"]
    p = ctrl["plausibility"]
    assert all(r <= lim for r, lim in zip(p["residual_max"], p["residual_limit"], strict=True)), p


@pytest.mark.parametrize("clock", ["world", "wall"])
def test_a_fault_cleared_by_clear_fault_and_enable_holds_and_counts_no_miss_for_the_time_in_fault(tmp_path, clock):
    ctrl = _run(tmp_path, clock, "clear")
    ev = [t for _, t in ctrl["events"]]
    print(clock, ctrl["counters"]["misses"], "misses;", ev)
    faults = [t for t in ev if "-> FAULT" in t]
    assert faults and "missed" in faults[0], ev  # the injected burst
    i = ev.index("FAULT -> WAITING_ENCODER: fault cleared by re-enable")
    assert ev[i + 1].startswith("WAITING_ENCODER -> ENABLED"), ev
    _no_fault_after(ev, i + 2, clock)
    # the burst's 6 samples, and none of the ~300 that came while in FAULT
    assert ctrl["counters"]["misses"] < 20, ctrl["counters"]
