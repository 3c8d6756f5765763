"""canopen's BaseNode402, a CiA 402 master this project did not write, against the real emulator process
(`python -m plant_emulator --config config/cia402-two-axis.yaml --bus udp-netns --timing realtime`) on the bus a
user's client joins (`can.Bus(interface="udp_netns")`: no echo of its own frames, as on SocketCAN), inside a
private network namespace of the test's own: each node is an independent drive (issue 22 items 1-2)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_udp_bus import netns_python

pytest.importorskip("canopen")
ROOT = Path(__file__).resolve().parents[1]

MASTER = """
import json, subprocess, sys, time
import canopen, yaml
from can_dbc import cia402 as co

out = sys.argv[1]
d = yaml.safe_load(open("config/cia402-two-axis.yaml"))
# no gravity, no disturbance, at rest: a joint moves only under the torque its own node applies
d["model"]["g"] = 0.0
d["plant"].update(dq0=[0.0, 0.0], disturbance={"joint1": [], "joint2": []})
d["bus"]["sync_loss_cycles"] = 20   # canopen's SYNC thread shares a loaded host: a 30 ms gap is not a lost master
open(out + "/scenario.yaml", "w").write(yaml.safe_dump(d))
emu = subprocess.Popen([sys.executable, "-m", "plant_emulator", "--config", out + "/scenario.yaml", "--bus",
                        "udp-netns", "--timing", "realtime", "--out", out + "/emulator", "--duration", "60"],
                       stdout=subprocess.PIPE, text=True)
for line in emu.stdout:
    if line.strip() == "READY":
        break
res = {}
net = canopen.Network()
net.connect(interface="udp_netns", channel="239.74.163.2")

def bring_up(nid):
    node = canopen.BaseNode402(nid, str(co.EDS_PATH))
    net.add_node(node)
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x1017].raw = 50
    node.sdo[0x1006].raw = 10_000
    node.setup_402_state_machine()
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.nmt.state = "OPERATIONAL"
    return node

def enable(node):
    node.state = "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    return node.state

def positions(node, seconds):
    end, out = time.monotonic() + seconds, []
    while time.monotonic() < end:
        node.tpdo[1].wait_for_reception(0.5)
        out.append(node.tpdo[1]["Position actual value"].raw)
    return out

try:
    a = bring_up(2)
    net.sync.start(0.01)
    res["alone_state"] = enable(a)                        # node 3 never brought up: still PRE-OPERATIONAL
    a.rpdo[1]["Target torque"].raw = 300                  # 0.3 N m on joint 1
    a.rpdo[1].transmit()
    res["alone_pos"] = positions(a, 0.6)
    b = bring_up(3)
    res["both_state"] = [a.state, enable(b)]
    a.rpdo[1]["Target torque"].raw = -200
    a.rpdo[1].transmit()
    b.rpdo[1]["Target torque"].raw = 150
    b.rpdo[1].transmit()
    res["both_pos"] = [positions(b, 0.6)]
    res["both_pos"].append(positions(a, 0.05))
    a.state = "SWITCH ON DISABLED"                        # node 2 off: node 3 keeps its torque
    a.rpdo[1].transmit()
    time.sleep(0.3)
    res["last_state"] = [a.state, b.state]
finally:
    net.sync.stop()
    net.disconnect()
    emu.terminate()
    res["emulator_rc"] = emu.wait(30)
print(json.dumps(res))
"""


@pytest.mark.integration
def test_canopen_base_node_402_enables_one_node_alone_then_both_on_the_emulator_process(tmp_path):
    """One node brought up and enabled alone (the other never leaves PRE-OPERATIONAL): OPERATION ENABLED in CST,
    its target torque over RPDO1 acts on its joint alone (the plant's applied torque, from the emulator's truth
    log) and its position over TPDO1 moves the way the torque pushes; then the second node too, both torques
    acting; then the first disabled, the second's torque kept. The emulator counts none of its own frames."""
    import json

    r = netns_python(MASTER.replace("sys.argv[1]", repr(str(tmp_path))), timeout=120)
    assert r["alone_state"] == "OPERATION ENABLED"
    assert r["both_state"] == ["OPERATION ENABLED", "OPERATION ENABLED"]
    assert r["last_state"] == ["SWITCH ON DISABLED", "OPERATION ENABLED"]
    assert r["emulator_rc"] == 0
    pos = r["alone_pos"]
    assert pos[-1] - pos[0] > 500, pos[::10]  # joint 1 accelerates under +0.3 N m (thousands of increments)
    emu = json.loads((tmp_path / "emulator" / "emulator.json").read_text())
    truth = np.load(tmp_path / "emulator" / "emulator.npy")
    cols = emu["columns"]
    tau = truth[:, [cols.index("tau1"), cols.index("tau2")]]
    counts = truth[:, [cols.index("counts1"), cols.index("counts2")]]
    seen = {tuple(np.round(t, 6)) for t in tau}
    assert (0.3, 0.0) in seen                  # node 2 alone: its joint's torque, none on the other
    assert (-0.2, 0.15) in seen                # both nodes
    assert tau[-1, 0] == 0.0 and tau[-1, 1] == pytest.approx(0.15)  # node 2 disabled, node 3 kept its torque
    assert set(pos) <= set(counts[:, 0].astype(int))    # TPDO1 carried the plant's own samples
    assert set(r["both_pos"][0]) <= set(counts[:, 1].astype(int))
    assert emu["counters"]["ignored"] == 0 and emu["bus_rx"]["malformed"] == 0  # not its own start-up heartbeats
    assert [n["state"] for n in emu["nodes"]] == ["SWITCH ON DISABLED", "OPERATION ENABLED"]


@pytest.mark.integration
def test_emulator_with_a_duration_stops_by_itself_in_realtime(tmp_path):
    """`python -m plant_emulator --duration 1` in realtime, with no launcher: it ends by itself (exit 0, its logs
    written, the event saying why) instead of running until a signal."""
    import json

    from tools.hil.netns import HOST_NETNS_ENV, current_netns, probe, unshare_command

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    env = dict(os.environ, **{HOST_NETNS_ENV: current_netns()})
    p = subprocess.run([*unshare_command(), sys.executable, "-m", "tools.hil.netns", sys.executable, "-m",
                        "plant_emulator", "--config", str(ROOT / "config" / "cia402-two-axis.yaml"), "--bus",
                        "udp-netns", "--timing", "realtime", "--duration", "1", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    emu = json.loads((tmp_path / "emulator.json").read_text())
    assert any("--duration 1 s reached: stopping" in t for _, t in emu["events"]), emu["events"]
