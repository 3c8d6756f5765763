"""Issue 23, item 9: report.html as a reader sees it: the verdict first, event times in seconds since the
recording began, and on the world clock the promptness measure that applies there (sample arrival -> law start)
with the sentence why, instead of a wake-up lateness table of zeros."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tools.analysis.load import load
from tools.analysis.run import run_analysis
from tools.recording import synth as syn


def _html(tmp_path, late_ns: int | None, events: bool = True, clock: str | None = None) -> str:
    tmp_path.mkdir(exist_ok=True)
    p = tmp_path / "run.mcap"
    cycles = 400
    syn.write_synthetic_run(p, syn.Synthetic(cycles, late={} if late_ns is None else dict.fromkeys(range(cycles),
                                                                                                    late_ns)))
    rd = load(p)
    if clock is not None:
        rd.run["clock"] = clock
    if events:
        t0 = float(rd.frames.t_ns.min()) / 1e9
        rd.events = [{"log_time": int((t0 + dt) * 1e9), "seq": k, "t": t0 + dt, "source": src, "kind": kind,
                      "text": text, "level": 2}
                     for k, (dt, src, kind, text) in enumerate(((0.25, "controller", "state", "WAITING -> ENABLED"),
                                                                (1.5, "launcher", "note", "stop")), start=1)]
    run_analysis([str(p)], tmp_path / "an", plots=False, loaded=[rd])
    return (tmp_path / "an" / "report.html").read_text()


def test_the_verdict_is_the_first_section_and_event_times_are_seconds_since_the_recording_began(tmp_path):
    doc = _html(tmp_path, None)
    h2 = re.findall(r"<h2>([^<]*)</h2>", doc)
    assert h2[0] == "Verdict", h2
    m = re.search(r"<p class='verdict'[^>]*><b[^>]*>([A-Z ]+)</b>", doc)
    assert m and m.group(1) in ("HELD", "VIOLATED", "NOT JUDGED")
    ev = doc[doc.index("<h2>Events"):]
    assert "t [s since the recording began]" in ev and "epoch" not in ev
    times = [float(x) for x in re.findall(r"<tr><td>([-0-9.e+]+)</td><td>(?:controller|launcher)", ev)]
    assert times == [0.25, 1.5], times  # not 1.798e+09


def test_on_the_world_clock_sample_arrival_to_law_start_replaces_the_zero_lateness_table(tmp_path):
    doc = _html(tmp_path, 0)  # every tick's lateness exactly 0: the tick follows its sample
    assert "<h3>wake-up lateness [us]</h3>" not in doc
    assert "<h3>sample arrival -&gt; law start [us] (world clock)</h3>" in doc
    assert "wake-up lateness is 0 by construction" in doc
    table = doc[doc.index("sample arrival -&gt; law start [us] (world clock)"):]
    n = re.search(r"<td>n</td><td>(\d+)</td>", table)
    assert n and int(n.group(1)) > 300  # measured per cycle, not a placeholder


def test_a_wall_clock_run_keeps_its_lateness_table(tmp_path):
    doc = _html(tmp_path, None, events=False)
    assert "<h3>wake-up lateness [us]</h3>" in doc and "by construction" not in doc
    assert "by construction" in _html(tmp_path / "w", 50_000, events=False, clock="world")  # the recording says so


def test_the_report_renders_in_headless_chromium(tmp_path):
    """Optional: where a Chromium is installed, the report renders with the verdict in its first screen."""
    exe = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if exe is None:
        pytest.skip("no Chromium installed (optional check)")
    _html(tmp_path, 0)
    dump = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                           (tmp_path / "an" / "report.html").as_uri()], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and "class=\"verdict\"" in dump.stdout, dump.stderr[-500:]


def test_the_summary_line_names_the_world_clocks_measure_not_a_zero_lateness(tmp_path):
    import json

    from tools.analysis.report import summary_text

    _html(tmp_path, 0, events=False, clock="world")
    line = summary_text(json.loads((tmp_path / "an" / "report.json").read_text()))
    assert "sample arrival -> law start p99" in line and "lateness p99" not in line, line
    _html(tmp_path / "wall", 50_000, events=False, clock="wall")
    assert "lateness p99 50.0 us" in summary_text(json.loads((tmp_path / "wall" / "an" / "report.json").read_text()))
