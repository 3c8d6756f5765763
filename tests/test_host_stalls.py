"""Injected stalls against the real processes on the world clock (docs/hil.md "Host stalls"): the controller alone
stopped faults (the world ran on without it: the drive's watchdog trips); the emulator alone stopped pauses the
world and nothing faults (on the strict wall clock it faults); both stopped at once (a host stall) pauses the
world with the controller, nothing faults. The same three on CiA 402 (the controller's SYNC is the world's clock): the
controller alone stopped -> the drives lose SYNC and zero their torque; the emulator alone stopped -> a world pause
(the master waits for the answers, awake up to the 50 ms dead bound; longer faults it); both at once -> a world
pause, no fault. Outcomes, not timings: the
numbers are printed."""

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


def _run(tmp_path, inject: str, *extra: str) -> tuple[dict, dict, dict, str]:
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail",
                        "--config", "config/digital-1k.yaml", "--duration",
                        "1.0", "--out", str(tmp_path), "--no-plots", "--no-record", "--inject", inject, *extra],
                       capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    ctrl = json.loads((tmp_path / "controller" / "controller.json").read_text())
    emu = json.loads((tmp_path / "emulator" / "emulator.json").read_text())
    return hil, ctrl, emu, p.stdout


def _why(tmp_path, hil: dict, ctrl: dict) -> str:
    """What a verdict other than HELD showed: the worst bound per joint, the stalls and the controller's misses
    (a CI run ended VIOLATED once, with 28 host stalls of both processes beside the injected one; not reproduced
    in 12 runs beside a CPU hog, all HELD at 0.17-0.30 of the bounds)."""
    m = json.loads((tmp_path / "metrics.json").read_text())
    worst = [{k: round(j[k], 3) for k in j if k.startswith("max_abs")} | {"holds": j["holds"]} for j in m["joints"]]
    return json.dumps({"verdict": hil["verdict"], "joints": worst, "host_stalls": hil.get("host_stalls"),
                       "counters": {k: v for k, v in ctrl.get("counters", {}).items() if v},
                       "events": ctrl["events"][:12]})


def _natural_fault_before(ctrl: dict, inj_epoch: float) -> bool:
    return any("-> FAULT" in text and t < inj_epoch for t, text in ctrl["events"])


def _inject_time(tmp_path) -> float:
    ev = json.loads((tmp_path / "injections.json").read_text())["events"]
    return next(t for t, text in ev if "SIGSTOP" in text)


def test_controller_alone_stopped_faults_on_the_drive_watchdog(tmp_path):
    hil, ctrl, emu, out = _run(tmp_path, "pause-controller@0.3:ms=50")
    t_inj = _inject_time(tmp_path)
    if _natural_fault_before(ctrl, t_inj):
        pytest.skip("a natural stall faulted the controller before the injection")
    trip = [t for t, text in emu["events"] if "watchdog tripped" in text and t >= t_inj]
    assert trip, emu["events"]  # the world ran on without the controller: the drive's watchdog tripped
    print(f"watchdog tripped {1e3 * (trip[0] - t_inj):.2f} ms after the SIGSTOP")
    assert ctrl["final_state"] == "FAULT" and hil["verdict"] == "NOT JUDGED"
    assert "NOT JUDGED" in out and "HELD" not in out.split("constraints", 1)[1].split("\n", 1)[0]


def test_emulator_alone_stopped_pauses_the_world_and_nothing_faults(tmp_path):
    hil, ctrl, emu, out = _run(tmp_path, "pause-emulator@0.3:ms=30")
    if _natural_fault_before(ctrl, _inject_time(tmp_path)):
        pytest.skip("a natural stall faulted the controller before the injection")
    w = hil["world"]
    print("world:", {k: v for k, v in w.items() if k != "pause_list"})
    assert w["longest_pause_s"] >= 0.025 and w["stalled"]["emulator_alone"]["n"] >= 1
    silent = [text for _, text in ctrl["events"] if "emulator silent for" in text]
    if ctrl["final_state"] == "FAULT" and silent and float(silent[0].split("silent for ")[1].split()[0]) >= 50.0:
        # the bound (50 ms awake silence) is right; the injected pause was 30 ms: the rest was the host not
        # running the emulator afterwards (seen once with three other jobs on the 2 vCPUs)
        pytest.xfail(f"a host stall lengthened the injected 30 ms emulator pause past the 50 ms bound: {silent[0]}")
    assert ctrl["final_state"] != "FAULT", ctrl["events"]
    assert emu["counters"]["watchdog_trips"] == 0 and emu["counters"]["samples_skipped"] == 0
    assert hil["verdict"] == "HELD" and hil["duration_covered_s"] >= 1.0, _why(tmp_path, hil, ctrl)


def test_emulator_alone_stopped_faults_on_the_strict_wall_clock(tmp_path):
    hil, ctrl, emu, _ = _run(tmp_path, "pause-emulator@0.3:ms=30", "--clock", "wall")
    assert hil["clock"] == "wall" and "world" not in hil or not hil["world"]["pauses"]
    assert ctrl["final_state"] == "FAULT" and "ENCODER_TIMEOUT" in hil["controller"]["fault_bits"]
    assert emu["counters"]["samples_skipped"] >= 20
    assert hil["verdict"] == "NOT JUDGED"


NATURAL_STALLS = 5  # host stalls of both processes besides the injected one that make a run a noisy host's


def test_both_stopped_at_once_pause_the_world_and_nothing_faults(tmp_path):
    first = tmp_path / "a"
    hil, ctrl, emu, _ = _run(first, "pause-all@0.3:ms=50")
    tmp_path = first
    if hil["verdict"] != "HELD" and hil["world"]["stalled"]["both"]["n"] > NATURAL_STALLS:
        # once in CI: VIOLATED among 28 natural stalls of both processes (the host itself); run it once more,
        # and show the first
        print("first run, on a noisy host:", _why(first, hil, ctrl))
        tmp_path = tmp_path.parent / "b"
        hil, ctrl, emu, _ = _run(tmp_path, "pause-all@0.3:ms=50")
    if _natural_fault_before(ctrl, _inject_time(tmp_path)):
        pytest.skip("a natural stall faulted the controller before the injection")
    w = hil["world"]
    print("world:", {k: v for k, v in w.items() if k != "pause_list"})
    assert w["longest_pause_s"] >= 0.04 and w["stalled"]["both"]["n"] >= 1
    assert ctrl["final_state"] != "FAULT", ctrl["events"]
    assert emu["counters"]["watchdog_trips"] == 0
    assert hil["verdict"] == "HELD" and hil["duration_covered_s"] >= 1.0, _why(tmp_path, hil, ctrl)


# --- CiA 402 (the controller's SYNC is the cycle: the world advances one period per SYNC the drives receive) ---

def _run_cia(tmp_path, inject: str) -> tuple[dict, dict, dict, str]:
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail",
                        "--config", "config/cia402-two-axis.yaml", "--duration", "0.6", "--out", str(tmp_path),
                        "--no-plots", "--no-record", "--inject", inject],
                       capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    hil = json.loads((tmp_path / "hil.json").read_text())
    ctrl = json.loads((tmp_path / "controller" / "controller.json").read_text())
    emu = json.loads((tmp_path / "emulator" / "emulator.json").read_text())
    assert hil["clock"] == "world" and ctrl["clock"] == "world"
    return hil, ctrl, emu, p.stdout


def _cia_natural_fault(ctrl: dict, hil: dict, t_inj: float) -> None:
    """A host stall that faulted the controller before the injection: XFAIL with what was measured."""
    early = [text for t, text in ctrl["events"] if "-> FAULT" in text and t < t_inj]
    if early:
        s = hil.get("world", {}).get("stalled", {})
        pytest.xfail(f"a one-process stall faulted the controller before the injection ({early[0]}); world: "
                     + ", ".join(f"{k} {v['n']} (longest {v['longest_ms']} ms)" for k, v in s.items()))


def test_cia402_controller_alone_stopped_the_drives_lose_sync_and_zero_torque(tmp_path):
    hil, ctrl, emu, _ = _run_cia(tmp_path, "pause-controller@0.12:ms=50")
    t_inj = _inject_time(tmp_path)
    _cia_natural_fault(ctrl, hil, t_inj)
    lost = [(t, text) for t, text in emu["events"] if "fault 0x8700 (SYNC lost)" in text and t >= t_inj]
    assert {text.split(":")[0] for _, text in lost} == {"node 2", "node 3"}, emu["events"]
    assert all("torque zero" in text for _, text in lost)  # the world ran on awake: the drives saw the SYNC stop
    print(f"SYNC loss {1e3 * (max(t for t, _ in lost) - t_inj):.2f} ms after the SIGSTOP")
    assert ctrl["final_state"] == "FAULT" and any("0x8700" in text for _, text in ctrl["events"])
    assert hil["verdict"] == "NOT JUDGED"


def test_cia402_emulator_alone_stopped_pauses_the_world_and_nothing_faults(tmp_path):
    """As on the project's bus: the SYNC master waits for the answers (counting only its awake time, up to the
    50 ms dead bound); the emulator's stall is its world's pause, and ours, since no SYNC goes out meanwhile."""
    hil, ctrl, emu, _ = _run_cia(tmp_path, "pause-emulator@0.12:ms=30")
    t_inj = _inject_time(tmp_path)
    _cia_natural_fault(ctrl, hil, t_inj)
    w = hil["world"]
    print("world:", {k: v for k, v in w.items() if "list" not in k})
    assert w["stalled"]["emulator_alone"]["longest_ms"] >= 25  # its own stall: a pause of its world
    assert not [text for t, text in ctrl["events"] if "-> FAULT" in text and t >= t_inj], ctrl["events"]
    assert not [text for _, text in emu["events"] if "fault 0x" in text]
    assert hil["verdict"] == "HELD" and hil["duration_covered_s"] >= 0.6


def test_cia402_emulator_stopped_past_the_dead_bound_faults_the_controller(tmp_path):
    hil, ctrl, emu, _ = _run_cia(tmp_path, "pause-emulator@0.12:ms=150")
    t_inj = _inject_time(tmp_path)
    _cia_natural_fault(ctrl, hil, t_inj)
    fault = [text for t, text in ctrl["events"] if "-> FAULT" in text and t >= t_inj]
    assert fault and any(s in fault[0] for s in ("encoder periods missed", "heartbeat lost")), ctrl["events"]
    assert any("no answer to SYNC for 50 ms observed awake" in text for _, text in ctrl["events"]), ctrl["events"]
    assert hil["verdict"] == "NOT JUDGED"


def _stagger_ms(ctrl: dict, emu: dict, t_inj: float) -> float | None:
    """How much later the emulator's pause began than the controller's own stall at the injection (measured)."""
    c = [t for t, d in ctrl["own_stalls"] if t >= t_inj - 0.002 and d > 0.02]
    e = [t for t, d in emu["world_clock"]["pause_list"] if t >= t_inj - 0.002 and d > 0.02]
    return 1e3 * (e[0] - c[0]) if c and e else None


def test_cia402_both_stopped_at_once_pause_the_world_and_nothing_faults(tmp_path):
    hil, ctrl, emu, _ = _run_cia(tmp_path, "pause-all@0.12:ms=50")
    t_inj = _inject_time(tmp_path)
    _cia_natural_fault(ctrl, hil, t_inj)
    w = hil["world"]
    print("world:", {k: v for k, v in w.items() if "list" not in k})
    late = [t for t, text in ctrl["events"] if "-> FAULT" in text and t > t_inj + 0.07]
    if late:
        from tests.test_cia402 import host_stall_evidence
        if evidence := host_stall_evidence(hil, tmp_path):
            pytest.xfail(f"the pause was absorbed; {late[0] - t_inj:.3f} s after it a one-process stall faulted the "
                         f"controller ({'; '.join(evidence)})")
    stagger = _stagger_ms(ctrl, emu, t_inj)
    lost = [text for t, text in emu["events"] if "SYNC lost" in text and t >= t_inj]
    if lost and stagger is not None and stagger > 1.0:
        # the two SIGSTOPs leave the launcher microseconds apart (its event says how far), but on this VM the
        # emulator has been measured running on up to 2.6 ms after its own: awake, it saw the SYNC stop
        pytest.xfail(f"the emulator's pause began {stagger:.2f} ms after the controller's stall (measured): it "
                     f"observed that silence awake, {lost[0]}")
    assert w["longest_pause_s"] >= 0.04 and w["stalled"]["both"]["longest_ms"] >= 40
    assert ctrl["final_state"] != "FAULT", ctrl["events"]
    assert not [text for _, text in emu["events"] if "fault 0x" in text]
    assert hil["verdict"] == "HELD" and hil["duration_covered_s"] >= 0.6
