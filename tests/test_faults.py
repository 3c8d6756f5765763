"""Fault injection (plant_emulator/injection.py) and the safety table, row by row (`bsm-hil faults`)."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest

from can_dbc import codec
from firmware_py.runtime import BusIO, Counters
from hil_contracts.injection_spec import InjectionError, parse
from plant_emulator.injection import EncoderInjector, flip_bit
from tests.helpers import ROOT
from tools.hil.netns import probe

NETNS_OK, NETNS_WHY = probe()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")


def test_spec_parsing_and_one_line_errors():
    s = parse("drop-burst@0.8:n=3")
    assert (s.kind, s.at, s.params, s.emulator) == ("drop-burst", 0.8, {"n": 3.0}, True)
    assert not parse("pause-controller@1:ms=50").emulator
    for bad, what in (("teleport@1", "unknown kind"), ("drop:rate=2", "rate"), ("delay@x", "not a number"),
                      ("corrupt@1:ms=3", "takes"), ("delay@-1", ">= 0")):
        with pytest.raises(InjectionError, match=what) as e:
            parse(bad)
        assert "\n" not in str(e.value)


def _frames(specs: list[str], n: int = 40, seed: int = 1) -> tuple[list[bytes], list[str]]:
    events: list[str] = []
    inj = EncoderInjector([parse(x) for x in specs], seed, events.append)
    inj.start(0.0)
    out = []
    for k in range(n):
        for c1, c2, idx, bit in inj.frame(100 + k, -k, k, k * 1e-3):
            data = codec.encode_encoder(c1, c2, idx & 0xFF)
            out.append(data if bit < 0 else flip_bit(data, bit))
    return out, events


def _controller_counts(frames: list[bytes]) -> dict[str, int]:
    c = Counters()
    io = BusIO(can.Bus(interface="virtual", channel="test_faults_unit"), c)
    for d in frames:
        io.handle(can.Message(arbitration_id=codec.ENCODER_ID, data=d, is_extended_id=False, timestamp=0.0))
    return c.as_dict()


@pytest.mark.parametrize(("spec", "counter", "n"), [
    ("corrupt@0.01:n=3", "encoder_bad_crc", 3), ("replay@0.02", "encoder_out_of_window", 1),
    ("duplicate@0.01:n=2", "encoder_repeat", 2), ("drop-burst@0.01:n=2", "encoder_lost", 2)])
def test_every_injected_frame_is_detected_by_the_controller_decoder(spec, counter, n):
    frames, events = _frames([spec])
    c = _controller_counts(frames)
    assert c[counter] == n, c
    assert any(e.startswith("inject ") for e in events)


def test_seeded_random_drop_is_reproducible_and_counted():
    a, _ = _frames(["drop:rate=0.2"], n=250, seed=7)
    b, _ = _frames(["drop:rate=0.2"], n=250, seed=7)
    assert a == b and 150 < len(a) < 240
    first, last = (codec.decode_encoder_checked(a[i])[1][2] for i in (0, -1))
    assert _controller_counts(a)["encoder_lost"] == (last - first + 1) - len(a)


def test_stuck_and_noise_keep_frames_valid():
    frames, _ = _frames(["stuck@0.005:ms=10", "noise@0.02:ms=5,counts=50"])
    c = _controller_counts(frames)
    assert c["encoder_ok"] == len(frames) == 40 and c["encoder_bad_crc"] == 0


def test_bad_inject_spec_is_one_line_exit_2():
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", "config/digital-1k.yaml",
                        "--inject", "teleport@1"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "unknown kind" in p.stderr


@needs_netns
def test_bsm_hil_faults_every_row_meets_its_bounds(tmp_path):
    """The whole safety table against the real processes on the default bus (CI-sized: ~60-120 s), the CiA 402
    rows included."""
    p = subprocess.run([sys.executable, "-m", "tools.cli", "faults", "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=900, cwd=ROOT)  # re-runs on a noisy host take time
    assert p.returncode == 0, p.stdout + p.stderr
    rows = json.loads((tmp_path / "faults.json").read_text())
    assert len(rows) >= 17
    assert all(not r["misses"] for r in rows), [(r["row"], r["misses"]) for r in rows if r["misses"]]
    assert "rows met their bounds" in p.stdout
    by = {r["inject"].split("@")[0].split(":")[0]: r for r in rows}
    # judged_ms: on the world clock (the default) the watchdog's time is world time (the world's pauses apart),
    # the controller's is the time it observed awake (its own stalls apart; docs/hil.md)
    assert by["pause-controller"]["judged_ms"] <= 21.0 and by["kill-controller"]["judged_ms"] <= 21.0
    # a gap shows at the next frame (3 periods for 3 lost), a dead emulator after the 50 ms bound observed awake;
    # the wall clock keeps 2 + 1 and 3 + 1 ms (`--clock wall`)
    assert by["drop-burst"]["judged_ms"] <= 4.0 and by["kill-emulator"]["judged_ms"] <= 53.0
    for k in ("corrupt", "replay", "duplicate", "drop", "drop-burst"):
        assert by[k]["detected"] >= by[k]["injected"] > 0
    # valid frames with wrong values: caught by the firmware's plausibility monitor, as the fault they are
    assert by["stuck"]["judged_ms"] <= 31.0 and "model residual" in by["stuck"]["fault_reason"]
    assert by["noise"]["judged_ms"] <= 6.0 and "speed/acceleration" in by["noise"]["fault_reason"]
    # the torque direction: the drive's own checks count every frame; a long loss trips its watchdog, and the
    # controller learns it from EmuStatus and faults
    for k in ("torque-corrupt", "torque-replay", "torque-duplicate"):
        assert by[k]["detected"] >= by[k]["injected"] > 0
    inj = {r["inject"]: r for r in rows}
    assert inj["torque-drop@0.15:n=3"]["detected"] >= 3
    long_loss = inj["torque-drop@0.15:n=40"]
    assert long_loss["judged_ms"] <= 21.0 and "watchdog tripped" in long_loss["fault_reason"]
    # the CiA 402 table (tools/hil/faults_cia402.py, config/cia402-two-axis.yaml on the wall clock)
    cia = {r["inject"].split("@")[0].split(":")[0]: r
           for r in json.loads((tmp_path / "faults_cia402.json").read_text())}
    assert len(cia) == 7 and all(not r["misses"] for r in cia.values()), [r["misses"] for r in cia.values()]
    assert cia["pause-controller"]["detect_ms"] <= 3.0 + 1.0                 # SYNC lost: 3 cycles, torque zero
    assert 100.0 <= cia["cia-heartbeat-stop"]["detect_ms"] <= 152.0        # 3 x 50 ms after the last heartbeat
    assert cia["cia-emcy"]["detect_ms"] <= 3.0 and "EMCY 0x2310" in cia["cia-emcy"]["fault_reason"]
    assert cia["cia-rpdo-short"]["detected"] >= 1 and "EMCY 0x8210" in cia["cia-rpdo-short"]["fault_reason"]
    assert cia["cia-tpdo-short"]["detected"] >= cia["cia-tpdo-short"]["injected"] == 1
    assert cia["cia-sdo-abort"]["rc"] == 1 and "0x6076:0" in cia["cia-sdo-abort"]["fault_reason"]
    assert cia["second-master"]["detected"] >= 8 and cia["second-master"]["fault_reason"] is None


def test_injections_selectable_from_config():
    import yaml

    from hil_contracts.scenario import ConfigError, parse_scenario

    doc = yaml.safe_load((ROOT / "config" / "digital-1k.yaml").read_text())
    doc["run"]["inject"] = ["corrupt@0.5", "pause-controller@1:ms=30"]
    assert parse_scenario(doc).run.inject == ("corrupt@0.5", "pause-controller@1:ms=30")
    doc["run"]["inject"] = ["zap@1"]
    with pytest.raises(ConfigError, match=r"run\.inject\[0\]: 'zap@1': unknown kind"):
        parse_scenario(doc)


@pytest.mark.parametrize("recheck", [False, True])
def test_a_tick_stalled_after_its_age_check_sends_no_torque_from_old_data(paper, recheck):
    """A SIGSTOP that lands mid-tick (after the age check, before the send) must not put a torque computed from a
    sample older than max_age_s on the bus (realtime re-checks the age just before sending)."""
    import time

    from firmware_py.runtime import ENABLED, Firmware, FirmwareConfig

    fw_bus = can.Bus(interface="virtual", channel=f"stall-{recheck}")
    peer = can.Bus(interface="virtual", channel=f"stall-{recheck}")
    fw = Firmware(paper.controller, paper.sensors.encoder_cpr, fw_bus, FirmwareConfig())
    fw.recheck_age = recheck
    fw.state = ENABLED
    fw.ctrl.reset(0.0, 0.0, 0.0)
    io = fw.io
    io.counts, io.last_counter, io.sample_index, io.fresh = (0, 0), 5, 5, True
    io.rx_time = time.time() - 0.05  # the sample arrived 50 ms ago (the tick was stopped since)...
    fw.tick(time.monotonic_ns(), 0, io.rx_time + 0.0005)  # ...but it was 0.5 ms old at the tick's age check
    sent = []
    while (m := peer.recv(0.0)) is not None:
        if m.arbitration_id == codec.TORQUE_ID:
            sent.append(codec.decode_torque_checked(m.data)[1])
    fw_bus.shutdown()
    peer.shutdown()
    enabled = [v for v in sent if v[4] & codec.FLAG_ENABLED]
    if recheck:
        assert enabled == [] and fw.counters.encoder_stale == 1 and fw.missed_in_row == 1
    else:
        assert len(enabled) == 1  # lockstep / the old behaviour: sent (lockstep is immune to host stalls)


def test_torque_injector_kinds_counted_by_the_emulator_checks():
    """Torque-direction injections into the emulator's own classifier: every frame counted as what it is."""
    from hil_contracts.scenario import load_scenario
    from plant_emulator.injection import TorqueInjector
    from plant_emulator.process import EmulatorProcess

    sc = load_scenario(ROOT / "config" / "digital-1k.yaml")
    bus = can.Bus(interface="virtual", channel="torque-inj-unit")
    try:
        emu = EmulatorProcess(sc, bus)
        events: list[str] = []
        specs = [parse(x) for x in ("torque-drop@0.003:n=2", "torque-corrupt@0.01:n=1", "torque-replay@0.02",
                                    "torque-duplicate@0.03:n=1")]
        emu.torque_injector = TorqueInjector(specs, 0, events.append)
        emu.torque_injector.start(0.0)
        for k in range(40):
            data = codec.encode_torque(0.5, -0.25, k & 0xFF, k & 0xFF, codec.FLAG_ENABLED)
            emu.profile.classify_received(can.Message(arbitration_id=codec.TORQUE_ID, data=data, is_extended_id=False),
                                  k * 1e-3)
        c = emu.c
        assert (c.torque_lost, c.torque_bad_crc, c.torque_out_of_window, c.torque_repeat) == (2 + 1, 1, 1, 1)
        assert emu.injected == {"torque-drop": 2, "torque-corrupt": 1, "torque-replay": 1, "torque-duplicate": 1}
        assert sum(e.startswith("inject torque-") for e in events) == 4
    finally:
        bus.shutdown()


def test_random_drop_window_ends():
    """`drop:rate=R,ms=D` stops after D ms, so every drop is followed by frames that reveal the gap."""
    frames, _ = _frames(["drop@0.002:rate=1,ms=5"], n=20)
    idx = [codec.decode_encoder_checked(f)[1][2] for f in frames]
    assert idx == [0, 1, *range(7, 20)]  # t = 2..6 ms dropped (rate 1), then none
    assert _controller_counts(frames)["encoder_lost"] == 5
