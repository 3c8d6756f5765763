"""Host-stall detection from a controller tick log."""

from __future__ import annotations

import numpy as np

from firmware_py.runtime import TICK_COLUMNS
from tools.hil.stalls import find_stalls, stall_line

C = {n: i for i, n in enumerate(TICK_COLUMNS)}


def _log(n: int, period_ns: int = 1_000_000) -> np.ndarray:
    a = np.zeros((n, len(TICK_COLUMNS)))
    a[:, C["k"]] = np.arange(n)
    a[:, C["t"]] = np.arange(n) * period_ns / 1e9
    a[:, C["deadline_ns"]] = np.arange(n) * period_ns
    a[:, C["sample_index"]] = np.arange(n)
    a[:, C["lateness_ns"]] = 100.0
    return a


def test_quiet_run_has_no_stall():
    s = find_stalls(_log(1000), 1e-3)
    assert not s["detected"] and stall_line(s) == "host stalls: none detected"


def test_late_wakeup_skipped_deadlines_and_a_following_fault_are_flagged():
    a = _log(1000)
    a[500, C["lateness_ns"]] = 2.7e6            # woke 2.7 ms late
    a[501:, C["deadline_ns"]] += 2e6             # two deadlines skipped
    a[998, C["sample_index"]] = -1               # a miss just before the end
    s = find_stalls(a, 1e-3, {"samples_skipped": 3}, final_state="FAULT")
    assert s["detected"] and s["late_ticks"] == 1 and s["skipped_deadlines"] == 1 and s["missed_samples"] == 1
    assert s["emulator_samples_skipped"] == 3 and s["episodes_total"] == 2
    assert s["fault_followed_a_stall"]
    line = stall_line(s)
    assert line.startswith("HOST STALL detected") and "t=0.500s" in line and "not the law's" in line


def test_who_stalled_splits_the_emulator_alone_the_controller_alone_and_both():
    from tools.hil.stalls import who_stalled

    emu = [(10.0, 0.030), (20.0, 0.005), (30.0, 0.002)]   # a 30 ms pause, a host stall, a short one
    ctl = [(10.010, 0.001), (20.0005, 0.005), (40.0, 0.004)]  # 1 ms inside the first, the host stall, its own
    s = who_stalled(emu, ctl)
    assert s["emulator_alone"]["n"] == 2 and s["both"]["n"] == 1 and s["controller_alone"]["n"] == 1
    assert s["both"]["longest_ms"] == 5.0 and s["emulator_alone"]["longest_ms"] == 30.0


def test_who_stalled_matches_the_sum_over_every_other_stall():
    """The windowed search counts a stall as shared exactly when the plain sum over all the other process's stalls
    does (long and zero-length stalls, exact and near coincidences, stalls far apart)."""
    import random

    from tools.hil.stalls import who_stalled

    def reference(emulator_pauses, controller_stalls, slack_s=1e-3):
        emu, ctl = sorted(emulator_pauses), sorted(controller_stalls)

        def shared(a, others):
            lo, hi = a[0] - slack_s, a[0] + a[1] + slack_s
            return sum(max(0.0, min(hi, b[0] + b[1]) - max(lo, b[0])) for b in others) >= 0.5 * a[1]

        return ([e for e in emu if shared(e, ctl)], [e for e in emu if not shared(e, ctl)],
                [c for c in ctl if not shared(c, emu)])

    rng = random.Random(3)
    for _ in range(200):
        def stalls(k):
            return [(rng.uniform(0, 1), rng.choice((0.0, 0.001, rng.uniform(0, 0.01), rng.uniform(0, 0.3))))
                    for _ in range(k)]
        emu, ctl = stalls(rng.randint(0, 40)), stalls(rng.randint(0, 40))
        ctl += [(t + rng.choice((0.0, 5e-4, -1e-3, 1e-3)), d) for t, d in emu[:4]]
        both, emu_only, ctl_only = reference(emu, ctl)
        s = who_stalled(emu, ctl)
        assert (s["both"]["n"], s["emulator_alone"]["n"], s["controller_alone"]["n"]) == (
            len(both), len(emu_only), len(ctl_only))
        assert s["both"]["total_ms"] == round(1e3 * sum(d for _, d in both), 3)
