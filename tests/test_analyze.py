"""`bsm-hil analyze` on a synthetic recording whose timeline and faults are known exactly."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from can_dbc import codec
from tests.helpers import ROOT
from tools import analysis as an
from tools import recording as ml
from tools.recording import synth as syn
from tools.recording.export import export

FAULTS = dict(drop_encoder={100, 2000, 2001}, dup_torque={50, 60}, bad_crc_torque={300},
              late={10: 100_000, 20: 300_000, 30: 50_000})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("an")
    clean = syn.write_synthetic_run(d / "clean.mcap", syn.Synthetic(3000))
    faulty = syn.write_synthetic_run(d / "faulty.mcap", syn.Synthetic(3000, **FAULTS))
    return d, clean, faulty


def test_latency_chain_loss_and_bus_load_on_a_known_timeline(runs):
    d, _, s = runs
    rep = an.analyze(an.load(d / "faulty.mcap")).report
    st = rep["latency_chain"]["stages_us"]
    lat = syn.LATENESS_NS / 1e3
    expected_p50 = {"sample_to_bus": 50, "bus_to_ctrl_rx": 5, "ctrl_rx_to_law_start": 500 + lat + 10 - 55,
                    "wake_to_law_start": 10, "law_start_to_done": 20, "law_done_to_torque_bus": 30,
                    "torque_bus_to_applied": 1000 - (500 + lat + 10 + 20 + 30),
                    "encoder_bus_to_torque_bus": 500 + lat + 10 + 20 + 30 - 50, "sample_to_applied": 1000}
    for name, v in expected_p50.items():
        assert st[name]["p50"] == pytest.approx(v, abs=1e-3), name
    assert st["ctrl_rx_to_law_start"]["max"] == pytest.approx(500 + 300 + 10 - 55)  # the 300 us late tick
    assert st["torque_bus_to_applied"]["min"] == pytest.approx(1000 - (500 + 300 + 60))
    # cycles without an Encoder frame have no chain; the corrupted Torque frame's cycle has no torque stages
    assert st["sample_to_bus"]["n"] == s.cycles - len(s.drop_encoder)
    assert st["law_done_to_torque_bus"]["n"] == s.cycles - len(s.drop_encoder) - len(s.bad_crc_torque)
    # every Torque frame answers the newest sample; < 0: it answers Encoder frames the recorder never saw
    # (samples 100 and 2000 are one ahead of the last one on the bus, 2001 two ahead)
    n_tq = s.cycles - len(s.bad_crc_torque) + len(s.dup_torque)
    assert rep["latency_chain"]["loop_delay_samples"] == {"-2": 1, "-1": 2, "0": n_tq - 3}
    assert rep["latency_chain"]["applied_counter_lag_frames"] == {"0": s.cycles // 10}

    per = rep["frames"]["per_id"]
    enc, tq = per[f"0x{codec.ENCODER_ID:03X}"], per[f"0x{codec.TORQUE_ID:03X}"]
    assert (enc["count"], enc["lost"], enc["duplicate"], enc["crc_fail"]) == (s.cycles - 3, 3, 0, 0)
    assert (tq["count"], tq["duplicate"], tq["crc_fail"]) == (s.cycles + 2, 2, 1)
    assert tq["lost"] == 1  # the frame rejected for its CRC leaves a gap in the counter
    assert enc["rate_hz"] == pytest.approx(1000 * (s.cycles - 3) / s.cycles, rel=2e-3)

    loop = rep["loop"]
    assert loop["ticks"] == s.cycles and loop["lateness_us"]["p50"] == lat
    assert loop["lateness_us"]["max"] == 300.0 and loop["work_us"]["p99"] == 20.0
    assert loop["tick_spacing_us"]["p50"] == 1000.0

    bl = rep["bus_load"]
    frames = rep["frames"]["total"]
    assert bl["bits_total"] == 135 * frames  # every frame is a classic DLC 8 frame: 135 bits worst case
    assert bl["load_mean"] == pytest.approx(135 * frames / bl["duration_s"] / 1e6, rel=1e-4)
    assert rep["telemetry"]["controller"]["lost_in_sequence"] == 0


def test_constraints_and_torque_from_state_and_truth(runs, tmp_path):
    d, _, _ = runs
    rep = an.analyze(an.load(d / "clean.mcap")).report
    c = rep["constraints"]
    assert c["bounds"]["kb1"] == list(syn.KB1) and c["bounds_source"] == "metadata"
    j1, j2 = c["joints"]
    # by construction: D1 = -0.002 / +0.001, D2 = +0.02 / -0.01, true D2 = 0
    assert j1["max_abs_delta1"] == pytest.approx(0.002) and j2["max_abs_delta1"] == pytest.approx(0.001)
    assert j1["margin_delta1"] == pytest.approx(0.002 / syn.KB1[0])
    assert j2["margin_delta2"] == pytest.approx(0.01 / syn.KB2[1])
    assert j1["max_abs_delta2_true"] == pytest.approx(0.0, abs=1e-12)
    assert c["all_constraints_held"] and c["all_true_constraints_held"]
    t = np.arange(3000) / 1000.0
    tau1 = np.array([codec.quantize_torque(2.0 * np.sin(7 * x)) for x in t])
    assert rep["torque"]["ctrl"]["joint1"]["total_variation"] == pytest.approx(np.abs(np.diff(tau1)).sum())
    assert rep["torque"]["bus"]["joint1"]["total_variation"] == pytest.approx(np.abs(np.diff(tau1)).sum())
    # bounds from a config file instead of the metadata: tighter ones turn the verdict
    tight = tmp_path / "tight.yaml"
    tight.write_text((ROOT / "config" / "paper.yaml").read_text().replace("kb1: [0.25, 0.15]", "kb1: [0.001, 0.15]"))
    rep2 = an.analyze(an.load(d / "clean.mcap"), config=str(tight)).report
    assert rep2["constraints"]["bounds_source"] == "--config"
    assert rep2["constraints"]["joints"][0]["holds"]["delta1"] is False
    assert rep2["constraints"]["all_constraints_held"] is False


def test_worst_case_frame_length_formula():
    def frames(**kw):
        n = len(kw["length"])
        z = np.zeros(n, dtype=bool)
        return an.Frames(np.arange(n), np.zeros(n, dtype=np.int64), kw.get("ext", z), kw.get("rtr", z),
                         kw.get("err", z), kw.get("fd", z), np.array(kw["length"]), np.array(kw["length"]),
                         np.zeros((n, 8), dtype=np.uint8))
    # docs/bus.md: 47 + 8n + floor((34 + 8n - 1) / 4); Davis et al.: (55 + 10 n) std, (80 + 10 n) extended
    bits = an.worst_case_bits(frames(length=[0, 1, 8]))
    assert bits.tolist() == [55, 65, 135]
    ext = an.worst_case_bits(frames(length=[0, 8], ext=np.array([True, True])))
    assert ext.tolist() == [80, 160]
    rtr = an.worst_case_bits(frames(length=[4], rtr=np.array([True])))
    assert rtr.tolist() == [55]  # a remote frame carries no data bits
    assert an.worst_case_bits(frames(length=[8], err=np.array([True]))).tolist() == [0]


def test_cli_writes_json_plots_and_one_self_contained_html(runs):
    d, _, _ = runs
    out = d / "report_one"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "analyze", str(d / "faulty.mcap"), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "lost 4, duplicated 2, CRC fail 1" in r.stdout and "constraints HELD" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["loop"]["lateness_hist"]["counts"] and sum(rep["loop"]["lateness_hist"]["counts"]) == 3000
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert {"latency_chain.png", "lateness_hist.png", "bus_load.png", "constraint_margins.png"} <= set(pngs)
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(pngs)
    assert not re.search(r"""(src|href)=['"](?!data:)""", page)  # nothing outside the file
    assert "Latency chain" in page and "Bus load" in page and "Constraints" in page


def test_two_runs_side_by_side(runs):
    d, _, _ = runs
    doc = an.run_analysis([str(d / "clean.mcap"), str(d / "faulty.mcap")], d / "cmp", plots=True)
    assert len(doc["runs"]) == 2
    cmp = doc["compare"]
    assert cmp["lateness_max_us"] == [2.0, 300.0]
    assert cmp["all_constraints_held"] == [True, True]
    page = (d / "cmp" / "report.html").read_text()
    assert "A: clean.mcap" in page and "B: faulty.mcap" in page


@pytest.mark.parametrize("fmt", ["log", "asc", "blf"])
def test_frame_logs_recorded_elsewhere_give_the_same_frame_figures(runs, fmt):
    d, _, _ = runs
    path = d / f"faulty.{fmt}"
    export(d / "faulty.mcap", fmt, path)
    a = an.analyze(an.load(d / "faulty.mcap")).report
    b = an.analyze(an.load(path)).report
    assert b["format"] == fmt and b["loop"]["ticks"] == 0
    for fid, fa in a["frames"]["per_id"].items():
        fb = b["frames"]["per_id"][fid]
        assert {k: fb[k] for k in ("count", "lost", "duplicate", "crc_fail", "out_of_window")} == \
               {k: fa[k] for k in ("count", "lost", "duplicate", "crc_fail", "out_of_window")}
    assert b["bus_load"]["bits_total"] == a["bus_load"]["bits_total"]
    assert b["latency_chain"]["stages_us"]["encoder_bus_to_torque_bus"]["p50"] == pytest.approx(
        a["latency_chain"]["stages_us"]["encoder_bus_to_torque_bus"]["p50"], abs=1.0)


def test_a_cut_file_is_analysed_up_to_its_last_chunk(runs, tmp_path):
    d, _, _ = runs
    data = (d / "clean.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rep = an.analyze(an.load(cut)).report
    assert rep["truncated"] and 0 < rep["loop"]["ticks"] < 3000
    assert "recover" in an.summary_text(rep)


def test_columnar_reader_equals_the_mcap_library(runs):
    from mcap.reader import make_reader

    d, _, _ = runs
    log = ml.read_run(d / "faulty.mcap")
    with open(d / "faulty.mcap", "rb") as f:
        seen: dict[str, list] = {}
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            seen.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
    assert {k: len(v) for k, v in seen.items()} == log.counts
    for topic, items in seen.items():
        t = log.table(topic)
        assert t["log_time"].tolist() == [lt for lt, _ in items]
        for key in items[0][1]:
            col = t[key]
            ref = [doc[key] for _, doc in items]
            if key == "bytes":
                assert col.tolist() == ref
            elif isinstance(ref[0], str):
                assert list(col) == ref
            else:
                assert np.array_equal(np.asarray(col, dtype=float), np.array(ref, dtype=float)), (topic, key)


def test_lockstep_bus_load_is_per_control_period_not_per_wall_second(tmp_path):
    """A lockstep run is not real time: its bus load is the bits per tick at the control rate."""
    s = syn.write_synthetic_run(tmp_path / "ls.mcap", syn.Synthetic(500, timing="lockstep"))
    rep = an.analyze(an.load(tmp_path / "ls.mcap")).report
    bl = rep["bus_load"]
    frames, ticks = rep["frames"]["total"], rep["loop"]["ticks"]
    assert bl["lockstep"] and "load_mean" not in bl and ticks == s.cycles
    assert bl["bits_per_period"] == pytest.approx(135 * frames / ticks, abs=0.05)
    assert bl["load_at_control_rate"] == pytest.approx(135 * frames / ticks * s.rate_hz / 1e6, abs=1e-5)


def test_latency_chain_from_the_instants_the_emulator_logs(tmp_path):
    """The realtime emulator logs each sample at its sampling instant and each torque at the instant it takes
    effect (truth applied_index / applied_ns, delay_down after the frame): the chain reads those instants, not
    the next truth row (a known timeline with a 150 us modelled delay_down)."""
    s = syn.write_synthetic_run(tmp_path / "r.mcap", syn.Synthetic(500, applied_delay_ns=150_000))
    st = an.analyze(an.load(tmp_path / "r.mcap")).report["latency_chain"]["stages_us"]
    lat = syn.LATENESS_NS / 1e3
    assert st["torque_bus_to_applied"]["p50"] == pytest.approx(150, abs=1e-3)
    assert st["torque_bus_to_applied"]["max"] == pytest.approx(150, abs=1e-3)
    assert st["sample_to_applied"]["p50"] == pytest.approx(500 + lat + 10 + 20 + 30 + 150, abs=1e-3)
    assert st["sample_to_bus"]["p50"] == pytest.approx(50, abs=1e-3)
    assert st["sample_to_applied"]["n"] == s.cycles - 1  # the last torque has no later truth row to carry it


def test_frame_selection_is_the_eager_one():
    """Frames.select is lazy (rows kept, a column gathered when read): chained boolean masks and index arrays give
    every column exactly as column[mask] steps would, and a mask of the wrong length is refused as numpy does."""
    rng = np.random.default_rng(7)
    n = 500
    cols = [rng.integers(0, 10**12, n), rng.integers(0, 0x800, n), rng.random(n) < 0.1, rng.random(n) < 0.1,
            rng.random(n) < 0.1, rng.random(n) < 0.1, rng.integers(0, 9, n), rng.integers(0, 9, n),
            rng.integers(0, 256, (n, 8)).astype(np.uint8)]
    fr = an.Frames(*cols)
    steps = [cols[1] < 0x400, None, None]
    a = fr.select(steps[0])
    eager = [c[steps[0]] for c in cols]
    assert a.length.tolist() == eager[6].tolist()  # one column read before the next step: the rest stay lazy
    steps[1] = np.argsort(eager[0], kind="stable")
    b = a.select(steps[1])
    eager = [c[steps[1]] for c in eager]
    steps[2] = eager[8][:, 3] > 100
    c = b.select(steps[2])
    eager = [col[steps[2]] for col in eager]
    names = ("t_ns", "id", "is_extended", "is_rtr", "is_error", "is_fd", "length", "dlc", "data")
    assert len(c) == len(eager[0]) > 0
    for name, want in zip(names, eager, strict=True):
        got = getattr(c, name)
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want), name
    assert np.array_equal(fr.select(np.array([3, 1, 3])).t_ns, cols[0][[3, 1, 3]])
    with pytest.raises(IndexError):
        fr.select(np.ones(n + 1, dtype=bool))
    with pytest.raises(IndexError):
        a.select(np.ones(len(a) + 1, dtype=bool))


def test_one_long_run_split_over_two_processes_writes_the_same(runs, tmp_path, monkeypatch):
    """tools.analysis.split (the loop and latency-chain sections and their figures in a forked child) gives the
    report.json, the figures and report.html of the one-process path, byte for byte (timings aside)."""
    from tools.analysis import split
    from tools.sim.forked import parallel_ok

    if not parallel_ok():
        pytest.skip("needs fork and two CPUs")
    d = runs[0]
    out, calls = {}, []
    real = split.analyze_split
    monkeypatch.setattr("tools.analysis.run.analyze_split", lambda *a: calls.append(1) or real(*a))
    for name, floor in (("one", 10**12), ("split", 0)):
        monkeypatch.setattr(split, "SPLIT_MIN_FRAMES", floor)
        an.run_analysis([str(d / "faulty.mcap")], tmp_path / name, plots=True)
        assert len(calls) == (name == "split")
        out[name] = tmp_path / name
    pngs = sorted(p.name for p in out["one"].glob("*.png"))
    assert len(pngs) >= 5 and pngs == sorted(p.name for p in out["split"].glob("*.png"))
    for p in pngs:
        assert (out["one"] / p).read_bytes() == (out["split"] / p).read_bytes(), p
    docs = [json.loads((out[k] / "report.json").read_text()) for k in ("one", "split")]
    for doc in docs:
        doc.pop("timing_s")
    assert list(docs[0]) == list(docs[1]) and docs[0] == docs[1]
    html = [(out[k] / "report.html").read_text() for k in ("one", "split")]
    assert html[0] == html[1]
