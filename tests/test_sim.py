"""The paper's claims in the reading that reproduces them (issue 2 'must show')."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hil_contracts.scenario import load_scenario
from tests.helpers import CONFIG, ROOT
from tools.sim.metrics import compute_metrics
from tools.sim.simulator import simulate


@pytest.fixture(scope="module")
def paper_runs(paper):
    return {law: compute_metrics(simulate(paper.with_overrides(law=law))) for law in ("bsm", "smc")}


def test_bsm_holds_every_constraint_for_the_whole_run(paper_runs):
    m = paper_runs["bsm"]
    assert m["all_constraints_held"], m
    assert m["all_true_constraints_held"], m  # on the plant's velocity too (observer constants of paper.yaml)
    for j in m["joints"]:
        assert j["holds"] == {"delta1": True, "delta2": True, "s": True}
        assert j["barrier_hits"] == 0
    assert m["controller_faults"] == 0


def test_smc_violates_joint1_and_keeps_joint2_position(paper_runs):
    j1, j2 = paper_runs["smc"]["joints"]
    assert not j1["holds"]["delta1"]
    assert j2["holds"]["delta1"]


def test_printed_law_runs_and_reports(tmp_path):
    sc = load_scenario(CONFIG / "paper-printed.yaml").with_overrides(duration_s=2.0)
    res = simulate(sc)
    assert np.all(np.isfinite(res.series))
    m = compute_metrics(res)
    # As documented in docs/readings.md: applied through G^-1 the printed gains cannot hold.
    assert not m["all_constraints_held"]
    assert max(abs(x) for x in res.column("tau1")) <= sc.controller.torque_limit[0]


def _cli_sim(out, *extra):
    return subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--out", str(out), "--quiet", *extra],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_same_config_and_seed_give_byte_identical_metrics(tmp_path):
    cfg = tmp_path / "noisy.yaml"
    text = (CONFIG / "paper.yaml").read_text()
    text = text.replace("delay_up_s: 0.0", "delay_up_s: 0.00015").replace("jitter_s: 0.0", "jitter_s: 0.00003")
    text = text.replace("encoder_cpr: 4194304", "encoder_cpr: 131072").replace("rate_hz: 10000\n  rho",
                                                                                  "rate_hz: 5000\n  rho")
    cfg.write_text(text)
    args = ("--config", str(cfg), "--duration", "1.5", "--no-plots", "--no-compare")
    runs = [_cli_sim(tmp_path / f"r{i}", *args, "--seed", "3") for i in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr
    a, b = ((tmp_path / f"r{i}" / "metrics.json").read_bytes() for i in range(2))
    assert a == b
    other = _cli_sim(tmp_path / "r2", *args, "--seed", "4")
    assert other.returncode == 0
    assert (tmp_path / "r2" / "metrics.json").read_bytes() != a  # the seed does matter


def test_cli_writes_outputs(tmp_path):
    r = _cli_sim(tmp_path, "--duration", "0.5")
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "timeseries.csv").exists()  # the text form only on request (--csv)
    with np.load(tmp_path / "timeseries.npz") as z:
        assert list(z.files) == "t,q1,q2,dq1,dq2,qd1,qd2,dq1_hat,dq2_hat,s1,s2,tau1,tau2".split(",")
        cols = {k: z[k] for k in z.files}
    assert all(v.shape == (5001,) for v in cols.values())
    np.testing.assert_allclose(np.diff(cols["t"]), 1e-4, rtol=1e-6)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["joints"][0]) >= {"max_abs_delta1", "max_abs_delta2", "max_abs_s", "rms_delta1", "peak_torque",
                                   "rms_torque", "torque_total_variation", "barrier_hits",
                                   "observer_rms_error", "holds"}
    assert "smc" in m["comparison"]
    for name in ("fig3_velocity_estimate", "fig4_tracking", "fig5_sliding_surface", "fig6_delta1", "fig7_delta2"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000


def test_csv_on_request_holds_the_same_series_as_the_npz(tmp_path):
    r = _cli_sim(tmp_path, "--duration", "0.3", "--csv", "--no-plots", "--no-compare")
    assert r.returncode == 0, r.stderr
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0]
    assert header == "t,q1,q2,dq1,dq2,qd1,qd2,dq1_hat,dq2_hat,s1,s2,tau1,tau2"
    rows = np.loadtxt(tmp_path / "timeseries.csv", delimiter=",", skiprows=1)
    with np.load(tmp_path / "timeseries.npz") as z:
        np.testing.assert_allclose(rows, np.column_stack([z[k] for k in header.split(",")]), rtol=1e-9, atol=1e-12)


def test_laws_side_by_side_give_the_outputs_of_one_after_the_other(tmp_path, monkeypatch):
    """The comparison law in a forked child (two CPUs) and in this process (one CPU): the same metrics.json."""
    import tools.sim.report as rep

    sc = load_scenario(CONFIG / "digital-1k.yaml").with_overrides(duration_s=0.5)
    for side in (True, False):
        monkeypatch.setattr(rep, "parallel_ok", lambda side=side: side)
        rep.simulate_and_write(tmp_path / str(side), sc, ["bsm", "smc"], plots=False)
    a, b = ((tmp_path / str(s) / "metrics.json").read_bytes() for s in (True, False))
    assert a == b and b'"comparison"' in a


def test_a_failing_comparison_run_raises_its_error_in_the_parent(monkeypatch):
    from tools.sim.forked import Forked

    def boom(x):
        raise ValueError(f"bad law {x}")

    with pytest.raises(ValueError, match="bad law 3"):
        Forked(boom, 3).result()
    with pytest.raises(RuntimeError, match="died"):
        Forked(__import__("os")._exit, 9).result()


def test_envelope_keeps_every_peak_in_about_2000_points():
    from tools.sim.plots import MAX_POINTS, envelope

    t = np.arange(200_001) * 1e-4
    y = np.sin(t)
    y[[7, 123_457, 200_000]] = (5.0, -6.0, 7.0)  # single-sample spikes, one in the last partial bucket
    tt, yy = envelope(t, y)
    assert len(tt) <= MAX_POINTS + 2 and len(tt) >= MAX_POINTS // 2
    assert {5.0, -6.0, 7.0} <= set(yy.tolist()) and np.all(np.diff(tt) >= 0)


def test_a_prewarmed_child_runs_one_call_later_or_none():
    import math

    from tools.sim.forked import Prewarmed

    w = Prewarmed(("json",))
    assert w.proc is not None and w.call(math.hypot, 3.0, 4.0) == 5.0
    idle = Prewarmed(("json",))
    idle.stop()  # stopped without a call: no child left
    assert not idle.proc.is_alive()
    with pytest.raises(ZeroDivisionError):
        Prewarmed(()).call(divmod, 1, 0)


def test_figures_drawn_by_the_drawer_and_its_fork_are_the_figures_drawn_here(tmp_path, monkeypatch):
    """bsm-hil sim's drawer (a child importing matplotlib from the start, forking a second drawer for two of the
    five figures) writes the same bytes as the figures drawn in this process after the series."""
    pytest.importorskip("matplotlib")
    import tools.sim.forked
    import tools.sim.report as rep

    monkeypatch.setattr(tools.sim.forked, "parallel_ok", lambda: True)
    monkeypatch.setattr(rep, "parallel_ok", lambda: True)
    sc = load_scenario(CONFIG / "digital-1k.yaml").with_overrides(duration_s=0.3)
    from tools.sim.plots import figures_drawer

    drawer = figures_drawer()
    try:
        rep.simulate_and_write(tmp_path / "drawer", sc, ["bsm", "smc"], drawer=drawer)
    finally:
        drawer.stop()
    assert not drawer.proc.is_alive()
    rep.simulate_and_write(tmp_path / "here", sc, ["bsm", "smc"])
    names = sorted(p.name for p in (tmp_path / "here").iterdir())
    assert sorted(p.name for p in (tmp_path / "drawer").iterdir()) == names and len(names) == 7
    for name in names:
        assert (tmp_path / "drawer" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name


def test_a_forked_child_forks_children_of_its_own():
    """The drawer forks its second drawer: a forked child may fork (multiprocessing refuses a daemonic one)."""
    from tools.sim.forked import Forked

    def inner(x):
        return Forked(pow, x, 2).result() + 1

    assert Forked(inner, 7).result() == 50


def test_a_forked_childs_own_child_ends_with_it(tmp_path):
    """Ctrl-C stops the figure drawer with SIGKILL: the drawer it forked must not outlive it (Linux)."""
    import time
    from pathlib import Path

    from tools.sim.forked import Forked

    if not Path("/proc/self/stat").exists():
        pytest.skip("needs Linux /proc")
    pid_file = tmp_path / "grandchild"

    def child():
        g = Forked(time.sleep, 60)
        pid_file.write_text(str(g.proc.pid))
        time.sleep(60)

    f = Forked(child)
    for _ in range(500):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.02)
    grandchild = int(pid_file.read_text())
    f.stop()

    def gone() -> bool:
        try:
            return Path(f"/proc/{grandchild}/stat").read_text().rsplit(")", 1)[1].split()[0] in "ZX"
        except FileNotFoundError:
            return True

    for _ in range(500):
        if gone():
            break
        time.sleep(0.02)
    assert gone()
