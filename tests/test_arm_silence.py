"""The N-joint controllers' silence watch (firmware_py.arm_law.SilenceWatch): in realtime, no complete sample for
50 ms observed awake once the law has started is a dead emulator (or dead drives): ENCODER_TIMEOUT, zero torque
with the enabled flag clear. Before it, a sample that never came was never a fault (a miss counts only when the
next sample shows the gap), and only the drives' own watchdogs took the torque off.

The rule is checked on given times (deterministic): a silence observed awake faults, the same silence spent
descheduled (a late wake-up: a host stall, which the world clock treats as a pause) does not, and samples every
period keep it quiet. Then firmware_py.arm_node against a scripted emulator on a virtual bus: 20 samples, then
silence; the outcome asserted (the fault, its zero-torque frame) is one a host stall can delay but not flip.
"""

from __future__ import annotations

import json
import threading
import time
import types
import uuid

import can
import pytest

from firmware_py.arm_law import DEAD_S, SilenceWatch
from tests.helpers import CONFIG


def _feed(watch: SilenceWatch, steps: list[tuple[float, float, bool]]) -> list[bool]:
    """Each step: (timeout, how long the receive really took, a sample completed); t advances by the latter."""
    t, out = 0.0, []
    for timeout, took, fresh in steps:
        out.append(watch.waited(t, timeout, t + took, None, fresh))
        t += took
    return out


def test_a_silence_observed_awake_faults_after_the_bound():
    w = SilenceWatch()
    got = _feed(w, [(0.01, 0.01, False)] * 6)  # 60 ms of empty receives, each on time
    assert got == [False] * 5 + [True] and w.silent_s == pytest.approx(0.06)
    assert "no complete sample for 60.0 ms observed awake" in w.why()


def test_the_same_silence_spent_descheduled_is_not_counted():
    w = SilenceWatch()
    got = _feed(w, [(0.01, 0.01, False), (0.01, 0.050, False), (0.01, 0.01, False)])  # a 40 ms late wake-up
    assert got == [False, False, False] and w.own_stalled_s == pytest.approx(0.04)
    assert w.silent_s == pytest.approx(0.03)


def test_samples_every_period_keep_it_quiet():
    w = SilenceWatch()
    assert not any(_feed(w, [(0.01, 0.002, True), (0.01, 0.002, False)] * 200))  # 0.8 s, a sample each 4 ms


def test_a_frame_that_woke_the_receive_late_is_a_stall_from_its_arrival():
    w = SilenceWatch()
    assert not w.waited(0.0, 0.01, 0.045, 0.002, False)  # arrived at 2 ms, woke at 45 ms: 43 ms descheduled
    assert w.silent_s == pytest.approx(0.002) and w.own_stalled_s == pytest.approx(0.043)


def test_the_arm_controller_faults_when_its_emulator_falls_silent(tmp_path, monkeypatch):
    pytest.importorskip("pinocchio")
    from can_dbc import arm_frames, codec
    from firmware_py import arm_law, arm_node
    from hil_contracts.scenario import load_scenario

    monkeypatch.setattr("hil_contracts.rt.setup_realtime", lambda *a, **k: [])  # no SCHED_FIFO in a test process
    monkeypatch.setattr(arm_law, "MAX_AGE_S", 10.0)  # one GIL for both sides: a late sample is not under test
    monkeypatch.setattr("firmware_py.core.plausibility_n.monitor_for", lambda *a, **k: None)  # (a scripted arm)
    stop = types.SimpleNamespace(flag=False)
    monkeypatch.setattr(arm_node, "Stop", lambda: stop)
    cfg = CONFIG / "arm" / "puma560-3dof-1k.yaml"
    sc = load_scenario(cfg)
    lay = arm_frames.layout(sc.n, arm_frames.GROUPS)
    channel = f"silence-{uuid.uuid4().hex[:8]}"
    emu = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    counts = [round(j.ref_offset / (6.283185307179586 / sc.sensors.encoder_cpr)) for j in sc.joints]
    got: list[can.Message] = []

    def emulator() -> None:
        time.sleep(0.3)
        emu.send(can.Message(arbitration_id=codec.ENABLE_ID, data=codec.encode_enable(codec.REQUEST_ENABLE, 0),
                             is_extended_id=False))
        for k in range(20):  # 20 samples a period apart, then nothing: the emulator died
            for fid, data in lay.encode_samples(counts, k & 0xFF):
                emu.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            time.sleep(1.0 / sc.controller.rate_hz)
        t_end = time.monotonic() + 1.5  # the controller's answers, and what it sends after the silence
        while time.monotonic() < t_end:
            m = emu.recv(0.05)
            if m is not None:
                got.append(m)
        stop.flag = True

    th = threading.Thread(target=emulator, daemon=True)
    th.start()
    rc = arm_node.main(["--config", str(cfg), "--bus", f"virtual:{channel}", "--timing", "realtime",
                        "--out", str(tmp_path), "--duration", "30"])
    th.join(10.0)
    emu.shutdown()
    assert rc == 0
    info = json.loads((tmp_path / "controller.json").read_text())
    assert info["fault"] is not None and info["fault"].startswith("ENCODER_TIMEOUT: no complete sample for"), info
    assert f"bound is {DEAD_S * 1e3:g} ms" in info["fault"]
    torques = [lay.decode_torque(m.arbitration_id, bytes(m.data), sc.controller.torque_lsb) for m in got
               if m.arbitration_id in lay.torque_ids()]
    last = [t for t in torques if t is not None][-lay.parts():]
    assert last and all(t[4] & arm_frames.FLAG_ENABLED == 0 and not any(t[1]) for t in last)  # zero, disabled


def _needs_netns(f):  # noqa: ANN001, ANN202
    from tests.test_arm_bus import needs_netns

    return pytest.mark.integration(needs_netns(f))


@_needs_netns
def test_run_inject_pause_emulator_faults_the_arm_controller_on_its_silence(tmp_path):
    """`bsm-hil run --inject pause-emulator` of an N-joint arm (the launcher's injection, tools/hil/arm_inject.py):
    the emulator stopped 150 ms, observed awake by the controller: ENCODER_TIMEOUT by the silence watch. Only a
    host stall of the controller itself over most of the pause (it is not counted, and reported) or a fault of
    another kind before the injection can change that: those xfail with the run's own figures."""
    import re

    from tests.test_arm_bus import ARM, bsm

    r = bsm("run", "--no-fail", "--config", str(ARM / "puma560-3dof-1k.yaml"), "--bus", "udp-netns", "--timing",
            "realtime", "--ctrl-hz", "500", "--duration", "1.0", "--out", str(tmp_path), "--no-plots", "--no-record",
            "--quiet", "--inject", "pause-emulator@0.3:ms=150")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "hil.json").exists(), r.stdout + r.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    c = hil["controller"]
    events = [t for _, t in hil["injections"]["events"]]
    assert any(t.startswith("inject pause-emulator: SIGSTOP to emulator") for t in events), events
    fault = c["fault"] or ""
    stop_epoch = hil["injections"]["events"][0][0]
    if not fault.startswith("ENCODER_TIMEOUT: no complete sample"):
        if (c.get("law_started_epoch") or 0.0) > stop_epoch:  # (the injection's time is the launcher's Enable's)
            pytest.xfail(f"the pause fell before the law's first sample: a slow start ({c.get('law_started_epoch')})")
        tick = re.search(r"at tick (\d+)", fault)
        if tick and int(tick.group(1)) < 150:
            pytest.xfail(f"the controller faulted before the injection (a host stall): {fault}")
        if not fault and c["silence_watch"]["own_stalled_s"] >= 0.1:
            pytest.xfail(f"the controller itself was descheduled through the pause: {c['silence_watch']}")
    assert fault.startswith("ENCODER_TIMEOUT: no complete sample for"), (
        fault, c["silence_watch"], {k: c.get(k) for k in ("misses", "lost", "stale", "torque_sent")}, events,
        r.stdout[-600:], r.stderr[-600:])
    assert hil["verdict"] == "NOT HELD"
