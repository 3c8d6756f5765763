"""A deterministic start (issue 22 item 3): the start of a realtime run does not depend on how the Enable's timing
falls. `bsm-hil run --config config/digital-1k.yaml --seed 7 --duration 2` VIOLATED in 4 of 21 runs: the emulator
drew its seeded sampling jitter per sample from its own start, so the realization after the plant's start depended
on how many samples it had sent (the plant held still) before the first enabled torque frame: 44, 45 or 50 in the
runs measured, each a different jitter sequence from the start on. Now every sample before the start takes the
stream's first draw and the start sample's successors take the draws from the second on.

The emulator's realtime loop runs in-process on a virtual bus, with a stand-in controller that answers every
sample with an enabled torque frame from the n-th on; the plant's sample instants (truth `t`, pure functions of
the jitter draws and the period, whatever the loop's latency) must be the same for every n. The firmware side: the
law starts on the same sample state whichever way the Enable and a sample meet."""

from __future__ import annotations

import re
import threading

import can
import numpy as np
import pytest

from can_dbc import codec
from tests.helpers import CONFIG, firmware_on_virtual_bus, virtual_bus_pair


@pytest.fixture(scope="module")
def sc():
    from hil_contracts.scenario import load_scenario

    return load_scenario(CONFIG / "digital-1k.yaml").with_overrides(seed=7)


def _instants_after_start(sc, pre: int, n: int = 30, late: int = 0, events: list | None = None) -> np.ndarray:
    """The plant time of the n samples after the start, with `pre` samples sent before the first torque frame;
    `late`: that first torque (answering sample pre + 1) comes only after `late` more samples went out."""
    from plant_emulator.process import TRUTH_COLUMNS, make_emulator

    with virtual_bus_pair("start") as (emu_bus, host):
        emu = make_emulator(sc, emu_bus, max_rows=4000, world_clock=True)
        th = threading.Thread(target=emu.run_realtime, kwargs={"duration_s": 0.02 + (pre + n) * 1e-3}, daemon=True)
        th.start()
        seen = sent = 0
        first = None
        while th.is_alive():
            m = host.recv(0.02)
            if m is None or m.arbitration_id != codec.ENCODER_ID:
                continue
            seen += 1
            if seen > pre:  # the controller answers from the (pre + 1)-th sample on
                counter = codec.decode_encoder_checked(m.data)[1][2]
                if seen == pre + 1:
                    first = counter
                if seen <= pre + 1 + late:
                    if seen < pre + 1 + late:
                        continue
                    counter = first  # the first answer, late: it echoes the sample it answers
                host.send(can.Message(arbitration_id=codec.TORQUE_ID, is_extended_id=False,
                                      data=codec.encode_torque(0.5, 0.2, sent & 0xFF, counter, 1)))
                sent += 1
        th.join(5.0)
    rows = np.frombuffer(emu.truth, dtype=float, count=emu.rows * len(TRUTH_COLUMNS)).reshape(emu.rows, -1)
    t = rows[:, TRUTH_COLUMNS.index("t")]
    assert any("plant started" in text for _, text in emu.events), emu.events
    if events is not None:
        events.extend(text for _, text in emu.events)
    after = t[t > 0.0]
    assert len(after) >= n, (pre, len(after))
    return after[:n]


def _aligned(a: np.ndarray, b: np.ndarray) -> bool:
    """a and b are the same instants from where both have them (to rounding: (m + 1) T - origin of a different
    m). A stand-in answer that came late (a loaded host: 8 samples in a CI-like run) leaves the samples sent
    before it at rest (t = 0): the first instants after the start are then that many samples into the same
    sequence, never a different one."""
    if a[0] > b[0]:
        a, b = b, a
    i = int(np.argmin(np.abs(a - b[0])))
    k = min(len(a) - i, len(b))
    return k >= 10 and np.allclose(a[i:i + k], b[:k], rtol=0, atol=1e-12)


def test_the_plant_start_is_the_same_however_many_samples_came_before_the_first_torque(sc):
    a, b, c = (_instants_after_start(sc, pre) for pre in (2, 9, 16))
    # jittered (not on the bare period grid), and the same jitter sequence from the start in every case
    assert np.ptp(np.diff(a)) > 1e-6
    assert _aligned(a, b) and _aligned(a, c), np.column_stack([a, b, c])[:6]


def test_a_late_first_torque_starts_the_plant_at_the_newest_sample_sent_at_rest(sc):
    """The first torque answers sample m0 but comes after 3 more samples went out at rest (a stall of the controller
    at the start): the plant starts at the newest of them, so the stream the controller sees has no jump (from m0,
    the next sample would have moved by four periods at once: a CI run's digital-1k rejected it as implausible and
    ended VIOLATED); the instants after the start are the same sequence as an answer in time."""
    ev: list[str] = []
    late = _instants_after_start(sc, 4, late=3, events=ev)
    start = next(t for t in ev if "plant started" in t)
    got = re.search(r"(\d+) later sample\(s\) went out at rest", start)
    assert got and int(got.group(1)) >= 3, start  # (more on a loaded host: the stand-in itself was late)
    assert _aligned(late, _instants_after_start(sc, 4)), late[:4]


def test_the_law_starts_on_the_same_state_whether_the_enable_comes_between_samples_or_with_one(sc):
    """The Enable alone in one tick, the sample in the next; or both in the same drain: the first torques and the
    observer's state after them are the same."""
    out = []
    for order in ("apart", "together"):
        with firmware_on_virtual_bus(sc.controller, sc.sensors.encoder_cpr) as (fw, peer, step):
            fw.world = True
            for k in range(3):
                peer.send(can.Message(arbitration_id=codec.ENCODER_ID, is_extended_id=False,
                                      data=codec.encode_encoder(626, 313, k)))
                step()
            peer.send(can.Message(arbitration_id=codec.ENABLE_ID, is_extended_id=False,
                                  data=codec.encode_enable(codec.REQUEST_ENABLE, 0)))
            if order == "apart":
                step()
            taus = []
            for k in range(3, 8):
                peer.send(can.Message(arbitration_id=codec.ENCODER_ID, is_extended_id=False,
                                      data=codec.encode_encoder(626 + 19 * (k - 3), 313 + 21 * (k - 3), k)))
                taus += [codec.decode_torque(m.data)[:2] for m in step() if m.arbitration_id == codec.TORQUE_ID]
            out.append((taus, tuple(fw.ctrl.obs.x2), fw.k, fw.counters.misses))
    assert out[0] == out[1] and out[0][2] == 5 and out[0][3] == 0, out
    assert len(out[0][0]) == 5 and out[0][0][0] != (0.0, 0.0)  # the law ran on each of the five samples


def test_a_sample_repeating_the_start_sample_restarts_the_law_on_the_world_clock_only(sc):
    """The controller's side of a late first torque (bsm-hil profile): the next sample repeats the start sample bit
    for bit (the plant had not started). On the world clock (emulation) the law restarts on it (k = 0 again: the
    same first torque), as the plant now starts there; at most twice, never once the arm moves. On the strict
    wall clock (a real drive) nothing is restarted."""
    def enc(c1: int, c2: int, k: int) -> can.Message:
        return can.Message(arbitration_id=codec.ENCODER_ID, is_extended_id=False, data=codec.encode_encoder(c1, c2, k))

    for world in (True, False):
        with firmware_on_virtual_bus(sc.controller, sc.sensors.encoder_cpr) as (fw, peer, step):
            fw.world = world
            peer.send(can.Message(arbitration_id=codec.ENABLE_ID, is_extended_id=False,
                                  data=codec.encode_enable(codec.REQUEST_ENABLE, 0)))
            step()
            taus = []
            for k, (c1, c2) in enumerate([(626, 313), (626, 313), (626, 313), (626, 313), (645, 334), (645, 334)]):
                peer.send(enc(c1, c2, k))
                taus += [codec.decode_torque(m.data)[:2] for m in step() if m.arbitration_id == codec.TORQUE_ID]
            restarts = sum("the law restarted" in t for _, t in fw.events)
            assert restarts == (2 if world else 0), fw.events   # twice at most, and not on a repeat after motion
            assert (taus[1] == taus[0] and taus[2] == taus[0]) == world, taus
