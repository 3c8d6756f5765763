"""The N-joint arm over the bus: the bsm-hil arm profile's frames (can_dbc.arm_frames) and the two processes
(firmware_py.arm_node, plant_emulator.arm_node) in lockstep, bit-identical to `bsm-hil sim`."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from can_dbc import arm_frames, codec
from tests.helpers import CONFIG, ROOT
from tools.hil.netns import probe

pytest.importorskip("pinocchio")
NETNS_OK, NETNS_WHY = probe()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")
ARM = CONFIG / "arm"


def bsm(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_groups_round_trip_and_an_odd_joint_pads_its_group():
    counts = [8388607, -8388608, 12345, -1, 0]
    frames = arm_frames.encode_samples(counts, 300)
    assert [f for f, _ in frames] == [0x120, 0x121, 0x122]
    got = [arm_frames.decode_sample_group(f, d) for f, d in frames]
    assert [x for g in got for x in g[1:3]] == [*counts, 0]
    assert {g[3] for g in got} == {300 & 0xFF}
    tau = [150.0, -149.995, 0.005, 27.3]
    tq = arm_frames.encode_torques(tau, 0.005, 7, 9, arm_frames.FLAG_ENABLED)
    dec = [arm_frames.decode_torque_group(f, d, 0.005) for f, d in tq]
    assert [x for g in dec for x in g[1:3]] == [round(x / 0.005) * 0.005 for x in tau]
    assert all(g[3:] == (7, 9, arm_frames.FLAG_ENABLED) for g in dec)


def test_a_frame_of_one_group_does_not_pass_as_another_and_a_bit_flip_is_rejected():
    (fid, data), _ = arm_frames.encode_samples([1, 2, 3, 4], 0)
    assert arm_frames.decode_sample_group(fid + 1, data) is None  # the id is in the CRC
    flipped = bytes([data[0] ^ 0x10]) + data[1:]
    assert arm_frames.decode_sample_group(fid, flipped) is None
    assert arm_frames.decode_sample_group(fid, data[:7]) is None
    assert arm_frames.decode_torque_group(0x130, data, 0.001) is None
    two_link = codec.encode_encoder(1, 2, 0)  # the two-link frame is not a group frame
    assert arm_frames.decode_sample_group(0x120, two_link) is None


def test_a_torque_limit_the_int16_field_cannot_carry_is_named():
    why = arm_frames.torque_range_problem(["a", "shoulder"], [20.0, 150.0], 0.001)
    assert why is not None and why.startswith("joints.shoulder.torque_limit") and "0.00458" in why
    assert arm_frames.torque_range_problem(["a", "shoulder"], [20.0, 150.0], 0.005) is None
    assert arm_frames.bus_load(6, 1000.0) == pytest.approx(6 * 135 * 1000 / 1e6)


def test_run_refuses_a_scenario_whose_torques_do_not_fit_the_bus(tmp_path):
    raw = yaml.safe_load((ARM / "ur5-1k.yaml").read_text())
    raw["controller"]["torque_lsb"] = 0.001
    raw["model"]["urdf"] = str(ARM / "urdf" / "ur5_like.urdf")
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(raw))
    r = bsm("run", "--config", str(f), "--timing", "lockstep", "--bus", "virtual", "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("bsm-hil: joints.shoulder_pan.torque_limit: 150 N m")


def test_the_can_fd_layout_round_trips_and_rejects_a_wrong_length_or_crc():
    lay = arm_frames.layout(6, arm_frames.FD)
    counts = [8388607, -8388608, 3, -4, 0, 77]
    ((fid, data),) = lay.encode_samples(counts, 513)
    assert fid == 0x128 and len(data) == 20  # 6 x 3 + counter + CRC -> the FD length 20
    assert lay.decode_sample(fid, data) == (0, counts, 513 & 0xFF)
    assert lay.decode_sample(fid, data[:-1] + bytes([data[-1] ^ 1])) is None
    assert lay.decode_sample(fid, data + bytes(4)) is None
    assert lay.decode_sample(0x138, data) is None
    ((tid, tdata),) = lay.encode_torques([150.0, -0.005, 1.0, 2.0, -28.0, 0.0], 0.005, 1, 2, arm_frames.FLAG_ENABLED)
    assert tid == 0x138 and len(tdata) == 16
    assert lay.decode_torque(tid, tdata, 0.005) == (0, [30000 * 0.005, -1 * 0.005, 200 * 0.005, 400 * 0.005,
                                                        -5600 * 0.005, 0.0], 1, 2, arm_frames.FLAG_ENABLED)
    assert lay.bus_load(1000.0) < arm_frames.layout(6).bus_load(1000.0) / 4


def lockstep_and_sim(tmp_path, name: str, n: int, duration: float, seed: int, *extra: str):  # noqa: ANN001, ANN201
    """`bsm-hil run --timing lockstep` of config/arm/NAME.yaml joined as the sim's series, and `sim`'s own."""
    from hil_contracts.scenario import load_scenario
    from tools.hil.arm_run import series
    from tools.sim.simulator_n import simulate_arm

    r = bsm("run", "--config", str(ARM / f"{name}.yaml"), "--bus", "udp-netns", "--timing", "lockstep",
            "--duration", f"{duration:g}", "--seed", str(seed), "--out", str(tmp_path), "--no-plots", "--quiet",
            *extra)
    assert r.returncode == 0, r.stdout + r.stderr
    over_bus = series(n, np.load(tmp_path / "controller" / "controller.npy"),
                      np.load(tmp_path / "emulator" / "emulator.npy"))
    sc = load_scenario(ARM / f"{name}.yaml").with_overrides(duration_s=duration, seed=seed)
    return over_bus, simulate_arm(sc).series


def test_realtime_refuses_a_rate_the_groups_do_not_fit_and_names_the_ways_out(tmp_path):
    r = bsm("run", "--config", str(ARM / "ur5-1k.yaml"), "--timing", "realtime", "--bus", "udp-netns",
            "--out", str(tmp_path))
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "81% of a 1 Mbit/s bus" in line and "lower the rate, or --can-fd" in line


@needs_netns
@pytest.mark.parametrize("name,n,fd", [("ur5-1k", 6, False), ("puma560-3dof-1k", 3, False), ("ur5-1k", 6, True)])
def test_the_arm_in_lockstep_over_the_bus_is_bit_identical_to_the_sim(tmp_path, name, n, fd):
    """The 6-DOF arm, a 3-DOF one whose last group carries one joint, and the 6-DOF arm over CAN FD."""
    over_bus, in_process = lockstep_and_sim(tmp_path, name, n, 0.3, 3, *(["--can-fd"] if fd else []))
    assert over_bus.shape == in_process.shape == (301, 1 + 6 * n)
    assert np.array_equal(over_bus, in_process)  # bit for bit, every column, every tick
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["frame_groups"] == (1 if fd else (n + 1) // 2)
    assert hil["controller"]["lost"] == 0 and hil["controller"]["fault"] is None
    assert hil["controller"]["samples"] == 301 and hil["emulator"]["answers"] == 301
    assert json.loads((tmp_path / "metrics.json").read_text())["all_constraints_held"]


@needs_netns
def test_realtime_run_mechanics(tmp_path):
    """The realtime path end to end (its verdict depends on the host: benchmarks/bench_arm_realtime.py)."""
    r = bsm("run", "--no-fail", "--config", str(ARM / "puma560-3dof-1k.yaml"), "--bus", "udp-netns",
            "--timing", "realtime", "--ctrl-hz", "500", "--duration", "0.5", "--out", str(tmp_path), "--no-plots",
            "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    assert hil["timing"] == "realtime" and hil["frame_groups"] == 2
    assert hil["emulator"]["samples_sent"] == hil["samples"] >= 250  # the whole 0.5 s of world time
    assert hil["controller"]["samples"] + hil["controller"]["lost"] <= hil["emulator"]["samples_sent"]
    assert hil["verdict"] in ("HELD", "NOT HELD")
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "timeseries.csv").exists()


def test_operator_stop_frames_are_recognised_and_a_corrupt_one_is_not():
    import can

    from hil_contracts.arm_nodes import operator_stop

    def m(fid: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    estop = codec.encode_estop(codec.Source.OPERATOR, 0, 3)
    assert operator_stop(m(codec.ESTOP_ID, estop)) == "ESTOP"
    assert operator_stop(m(codec.ESTOP_ID, estop[:7] + bytes([estop[7] ^ 0xFF]))) is None
    assert operator_stop(m(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1))) == "DISABLED"
    assert operator_stop(m(codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_ENABLE, 1))) is None
    assert operator_stop(m(0x120, estop)) is None


_DRY_RUN_DRIVE = """
import json, subprocess, sys, time
import can
from can_dbc import arm_frames
from can_dbc.transport import open_bus
out, cfg = sys.argv[1], sys.argv[2]
p = subprocess.Popen([sys.executable, "-m", "firmware_py.arm_node", "--config", cfg, "--bus", "udp-netns",
                      "--timing", "lockstep", "--out", out, "--dry-run", "--duration", "0.05"],
                     stdout=subprocess.PIPE, text=True)
assert p.stdout.readline().strip() == "ready"
bus = open_bus("udp-netns")
lay = arm_frames.layout(3)
heard = 0
for m in range(300):  # a drive that only sends samples: no Enable
    for fid, data in lay.encode_samples([20 * m, -5 * m, 10], m):
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    t = time.monotonic() + 0.003
    while time.monotonic() < t:
        msg = bus.recv(0.001)
        heard += msg is not None and msg.arbitration_id in lay.torque_ids()
    if p.poll() is not None:
        break
p.wait(timeout=30)
print(json.dumps({"heard": heard, "rc": p.returncode}))
"""


@needs_netns
def test_a_dry_run_runs_the_law_without_an_enable_and_never_transmits(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tools.hil.netns", sys.executable, "-c", _DRY_RUN_DRIVE,
                        str(tmp_path), str(ARM / "puma560-3dof-1k.yaml")], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"heard": 0, "rc": 0}  # no torque frame on the bus, and it ended by itself after --duration
    ctl = np.load(tmp_path / "controller.npy")
    info = json.loads((tmp_path / "controller.json").read_text())
    assert ctl.shape == (51, 4 * 3 + 3)
    tau = ctl[:, 1 + 9: 1 + 12]
    assert np.all(np.isfinite(tau)) and np.any(tau != 0.0)  # the torque it would have sent, logged
    assert info["dry_run"]["frames_not_sent"] == 51 * 2 and info["fault"] is None


@pytest.mark.parametrize("extra,flag", [(["--drive", "external"], "--drive external"),
                                        (["--inject", "drop-burst@0.1:n=3"], "--inject drop-burst@0.1:n=3"),
                                        (["--inject", "pause-all@0.1:ms=5", "--inject", "torque-drop@0.2:n=2"],
                                         "--inject torque-drop@0.2:n=2")])
def test_what_the_n_joint_run_does_not_do_yet_is_refused_in_one_line(tmp_path, extra, flag):
    """Refused before anything starts, in one line naming what (an injection by its spec: the launcher's kill-* /
    pause-* run, the emulator's frame injections do not for N joints)."""
    r = bsm("run", "--config", str(ARM / "ur5-1k.yaml"), "--timing", "lockstep", "--out", str(tmp_path), *extra)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.strip().startswith(f"bsm-hil: {flag}: not available for an N-joint arm")
