"""The firmware's hardware interface and state machine on python-can's in-process virtual bus."""

from __future__ import annotations

import time

import can
import pytest

from can_dbc import codec
from firmware_py.runtime import ENABLED, ESTOPPED, FAULT, WAITING_ENCODER
from tests.helpers import firmware_on_virtual_bus


@pytest.fixture
def rig(paper):
    """(firmware, peer bus, step) with the firmware on its own virtual channel."""
    with firmware_on_virtual_bus(paper.controller, paper.sensors.encoder_cpr) as r:
        yield r


def send(bus: can.BusABC, fid: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def encoder(peer, counter: int, c1: int = 1000, c2: int = 500) -> None:
    send(peer, codec.ENCODER_ID, codec.encode_encoder(c1, c2, counter))


def torques(msgs: list[can.Message]) -> list[tuple]:
    return [codec.decode_torque(m.data) for m in msgs if m.arbitration_id == codec.TORQUE_ID]


def enable(peer, request: int = codec.REQUEST_ENABLE) -> None:
    send(peer, codec.ENABLE_ID, codec.encode_enable(request, 0))


def test_waits_for_encoder_and_enable_sends_zero_until_then(rig):
    fw, peer, step = rig
    assert step() == [] and fw.state == WAITING_ENCODER  # nothing seen yet: silent
    encoder(peer, 0)
    (t,) = torques(step())
    assert t[:2] == (0.0, 0.0) and not t[4] & codec.FLAG_ENABLED and fw.state == WAITING_ENCODER
    enable(peer)
    encoder(peer, 1)
    (t,) = torques(step())
    assert fw.state == ENABLED and t[4] & codec.FLAG_ENABLED and t[3] == 1  # echo of the sample used
    assert t[:2] != (0.0, 0.0)


def test_encoder_silence_faults_after_two_periods_and_needs_explicit_reenable(rig):
    fw, peer, step = rig
    enable(peer)
    encoder(peer, 0)
    step()
    assert fw.state == ENABLED
    assert torques(step()) == []           # 1st miss: nothing new sent, the drive holds
    (t,) = torques(step())                 # 2nd miss: fault, zero torque
    assert fw.state == FAULT and t[:2] == (0.0, 0.0) and not t[4] & codec.FLAG_ENABLED
    assert fw.fault_bits & codec.FAULT_ENCODER_TIMEOUT
    encoder(peer, 1)
    enable(peer)                            # a plain ENABLE does not leave FAULT
    step()
    assert fw.state == FAULT
    enable(peer, codec.REQUEST_CLEAR_FAULT_AND_ENABLE)
    encoder(peer, 2)
    (t,) = torques(step())
    assert fw.state == ENABLED and fw.fault_bits == 0  # cleared and enabled on that fresh sample
    assert t[4] & codec.FLAG_ENABLED
    assert any("fault cleared" in e for _, e in fw.events)


def test_corrupt_replayed_and_foreign_frames_are_counted_and_never_used(rig):
    fw, peer, step = rig
    enable(peer)
    encoder(peer, 10)
    step()
    good = codec.encode_encoder(2000, 600, 11)
    bad = bytes([good[0] ^ 0x04]) + good[1:]          # a bit flip: CRC catches it
    send(peer, codec.ENCODER_ID, bad)
    send(peer, codec.ENCODER_ID, good[:7])            # wrong length
    send(peer, 0x7FF, b"\x00" * 8)                     # an ID we do not own
    send(peer, codec.ENCODER_ID, codec.encode_encoder(9, 9, 10))   # valid CRC, repeated counter
    send(peer, codec.ENCODER_ID, codec.encode_encoder(9, 9, 200))  # valid CRC, far out of sequence
    msgs = step()
    c = fw.counters
    assert (c.encoder_bad_crc, c.encoder_bad_length, c.unknown_id, c.encoder_repeat, c.encoder_out_of_window) == (
        1, 1, 1, 1, 1)
    assert torques(msgs) == [] and fw.state == ENABLED  # none was fresh: a miss, not a new torque
    encoder(peer, 13)                                   # 11, 12 lost
    step()
    assert c.encoder_lost == 2 and c.encoder_ok == 2 and fw.io.sample_index == 13


def test_stale_frame_is_not_used(rig):
    fw, peer, step = rig
    enable(peer)
    encoder(peer, 0)
    fw.io.drain()
    fw.tick(time.monotonic_ns(), 0, time.time() + 1.0)  # a second later: the frame is too old
    assert fw.counters.encoder_stale == 1 and fw.state == WAITING_ENCODER


def test_estop_is_final(rig):
    fw, peer, step = rig
    enable(peer)
    encoder(peer, 0)
    step()
    send(peer, codec.ESTOP_ID, codec.encode_estop(codec.SOURCE_OPERATOR, 0, 0))
    encoder(peer, 1)
    (t,) = torques(step())
    assert fw.state == ESTOPPED and t[:2] == (0.0, 0.0)
    enable(peer, codec.REQUEST_CLEAR_FAULT_AND_ENABLE)
    encoder(peer, 2)
    step()
    assert fw.state == ESTOPPED


def test_status_frame_reports_state_and_faults(rig):
    fw, peer, step = rig
    statuses = []
    for k in range(25):
        encoder(peer, k)
        statuses += [codec.decode_ctrl_status(m.data) for m in step() if m.arbitration_id == codec.CTRL_STATUS_ID]
    assert len(statuses) == 2 and statuses[-1][0] == WAITING_ENCODER


def test_counter_resyncs_after_a_long_outage_but_a_single_replay_stays_rejected(rig):
    """A jump > 8 is a replay and rejected; 3 in-sequence frames out of the old window are a new stream after an
    outage (emulator restarted): the counter restarts, and re-enabling works without waiting for the wrap."""
    fw, peer, step = rig
    enable(peer)
    for k in range(6):
        encoder(peer, k)
        step()
    assert fw.state == ENABLED
    encoder(peer, 200)  # one far-off frame: a replay
    step()
    encoder(peer, 6)
    step()
    assert fw.counters.encoder_out_of_window == 1 and fw.state == ENABLED and fw.counters.encoder_resync == 0
    for k in range(100, 110):  # outage: the stream comes back 94 frames later
        encoder(peer, k)
        step()
    assert fw.counters.encoder_resync == 1 and fw.counters.encoder_out_of_window == 1 + 2
    assert fw.state == FAULT  # two ticks without an accepted sample (and the resync itself) fault
    enable(peer, codec.REQUEST_CLEAR_FAULT_AND_ENABLE)
    encoder(peer, 110)
    step()
    encoder(peer, 111)
    (t,) = torques(step())
    assert fw.state == ENABLED and t[4] & codec.FLAG_ENABLED and t[3] == 111


def test_resync_while_enabled_faults(rig):
    fw, peer, step = rig
    enable(peer)
    encoder(peer, 0)
    step()
    for k in (50, 51):  # two rejected frames in one tick each would fault by timeout first: send them together
        encoder(peer, k)
    encoder(peer, 52)
    step()
    assert fw.counters.encoder_resync == 1 and fw.state == FAULT
    assert fw.fault_bits & codec.FAULT_ENCODER_COUNTER


@pytest.mark.parametrize(("flag", "value"), [("--max-skipped", "0"), ("--max-missed", "-1"), ("--max-age-ms", "0")])
def test_firmware_limit_flags_are_validated_in_one_line(flag, value):
    import subprocess
    import sys

    from tests.helpers import ROOT

    p = subprocess.run([sys.executable, "-m", "firmware_py", "--config", "config/digital-1k.yaml", "--bus", "virtual",
                        "--out", "/nonexistent", flag, value], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and flag in p.stderr


def test_the_firmware_leaves_a_disabled_zero_torque_on_exit(paper):
    """Whatever ends the loop (end of run, SIGTERM, an exception), the last frame it sends is a disabled zero
    torque, so a drive is not left holding the last enabled torque until its watchdog fires."""
    from can_dbc import codec
    from tests.helpers import firmware_on_virtual_bus

    with firmware_on_virtual_bus(paper.controller, paper.sensors.encoder_cpr) as (fw, peer, step):
        fw.send_final_zero()
        frames = [m for m in iter(lambda: peer.recv(0.0), None) if m.arbitration_id == codec.TORQUE_ID]
    assert frames, "no torque frame on exit"
    tau1, tau2, _, _, flags = codec.decode_torque(bytes(frames[-1].data))
    assert tau1 == 0.0 and tau2 == 0.0 and not flags & codec.FLAG_ENABLED


def test_world_clock_samples_while_disabled_or_in_fault_are_no_misses_of_the_law():
    """Issue 23: on the world clock misses are counted from the samples' counters; the ~200 samples of a 0.2 s
    disable (or the time in FAULT before a clear, or a flood of forged Enables) are not the law's misses: the
    re-enable holds and counts none. The residual monitor starts on the arm's motion seen while disabled."""
    from hil_contracts.scenario import load_scenario
    from tests.helpers import CONFIG, firmware_on_virtual_bus

    sc = load_scenario(CONFIG / "digital-1k.yaml")
    with firmware_on_virtual_bus(sc.controller, sc.sensors.encoder_cpr) as (fw, peer, step):
        fw.world = True
        enable(peer)
        n = 0
        for _ in range(5):
            encoder(peer, n & 0xFF)
            step()
            n += 1
        assert fw.state == ENABLED
        send(peer, codec.ENABLE_ID, codec.encode_enable(codec.REQUEST_DISABLE, 1))
        for _ in range(200):  # disabled, the arm moving 3 counts a sample on joint 1, -2 on joint 2
            encoder(peer, n & 0xFF, 1000 + 3 * n, 500 - 2 * n)
            step()
            n += 1
        assert fw.state == WAITING_ENCODER
        r = fw.enc_rad_per_count
        v = r / fw.period  # one count a period [rad/s]
        # the monitor starts on the arm's motion seen while disabled, not on the reference's velocity
        assert fw._start_velocity(fw.io.sample_index + 1, (1000 + 3 * n) * r, (500 - 2 * n) * r) == pytest.approx(
            (3 * v, -2 * v))
        for _ in range(50):  # a flood of forged Enables while ENABLED changes nothing
            enable(peer)
            encoder(peer, n & 0xFF, 1000 + 3 * n, 500 - 2 * n)
            step()
            n += 1
            assert fw.state == ENABLED, fw.events[-1]
        assert fw.counters.misses == 0, fw.counters.as_dict()
        # into FAULT: a gap of 5 samples (world clock: counted from the counters)
        n += 5
        encoder(peer, n & 0xFF)
        step()
        assert fw.state == FAULT and fw.counters.misses == 5
        for _ in range(300):
            encoder(peer, n & 0xFF)
            step()
            n += 1
        enable(peer, codec.REQUEST_CLEAR_FAULT_AND_ENABLE)
        encoder(peer, n & 0xFF)
        step()
        encoder(peer, (n + 1) & 0xFF)
        step()
        assert fw.state == ENABLED and fw.counters.misses == 5, (fw.events[-1], fw.counters.as_dict())
