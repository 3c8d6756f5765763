"""Issue 25 item 5: the compiled walker (tools/recording/_jsoncols.c via fastcols) gives exactly the generic path's
columns: on a short real recording (a lockstep `bsm-hil run`) and on the synthetic run, the same tables (values,
dtypes, column order) and the same analyze report; on a file whose JSON another writer formatted (spaces, another
key order) it declines every batch and the generic path gives the same figures; and batch by batch, on the values
it must read exactly (17-digit floats, -0, large integers, null) and the ones it must leave to the generic path."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import orjson
import pytest

from tests.helpers import ROOT, same_column
from tests.helpers import assert_same_runlog as _assert_same
from tools import analysis as an
from tools.hil.netns import probe
from tools.recording import fastcols, parallel, reader
from tools.recording.synth import Synthetic, write_synthetic_run
from tools.recording.writer import McapSink

pytestmark = pytest.mark.skipif(not fastcols.available(), reason="the reader's C walker is not built (setup.py)")
NETNS_OK, NETNS_WHY = probe()
TOPICS = {"/can/rx", "/ctrl/state", "/plant/truth", "/events"}


class _Counting:
    """Wraps the reader's fast hooks: how many batches and chunks they took, and a switch to decline all."""

    def __init__(self, monkeypatch, enabled: bool = True) -> None:
        self.cols = self.walks = self.declined = 0
        self.declined_first: list[bytes] = []  # the first message of each batch it declined
        cols, walk = reader.fast_columns, reader.fast_walk_chunk

        def fast_columns(*a):
            got = cols(*a) if enabled else None
            self.cols += got is not None
            self.declined += got is None
            if got is None and len(a[1]):
                self.declined_first.append(bytes(a[0][int(a[1][0]):int(a[2][0])]))
            return got

        def fast_walk(*a):
            got = walk(*a) if enabled else None
            self.walks += got is not None
            return got

        monkeypatch.setattr(reader, "fast_columns", fast_columns)
        monkeypatch.setattr(reader, "fast_walk_chunk", fast_walk)
        if not enabled:
            monkeypatch.setattr(reader, "fast_u64_at", lambda *a: None)


def _generic(monkeypatch, fn, *args):
    with monkeypatch.context() as m:
        _Counting(m, enabled=False)
        return fn(*args)


def _report(path) -> str:
    """analyze's report.json, without its own timings (timing_s: how long it took to load and analyse)."""
    r = an.analyze(an.load(path)).report
    r.pop("timing_s", None)
    r.pop("file", None)
    return json.dumps(r, sort_keys=True, default=str)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    path = tmp_path_factory.mktemp("fast") / "run.mcap"
    write_synthetic_run(path, Synthetic(1200, margins=True, drop_encoder={10, 1000}, dup_torque={20},
                                        late={5: 200_000}, bad_crc_torque={30}), chunk_size=16 * 1024)
    return path


def test_the_synthetic_run_reads_the_same_through_the_walker(synthetic, monkeypatch):
    fast = _Counting(monkeypatch)
    got = reader.read_run(synthetic, TOPICS)
    assert fast.cols > 0 and fast.walks > 0 and fast.declined == 0  # our writer's files: every batch fast
    _assert_same(_generic(monkeypatch, reader.read_run, synthetic, TOPICS), got)
    _assert_same(_generic(monkeypatch, reader.read_run, synthetic, None), reader.read_run(synthetic, None))
    monkeypatch.setattr(parallel, "PARALLEL_MIN_BYTES", 0)
    _assert_same(got, parallel.read_run_parallel(synthetic, TOPICS, processes=2))
    assert _report(synthetic) == _generic(monkeypatch, _report, synthetic)


@pytest.mark.skipif(not NETNS_OK, reason=f"no private network namespace here: {NETNS_WHY}")
def test_a_real_recording_reads_the_same_through_the_walker(tmp_path, monkeypatch):
    r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--bus", "udp-netns", "--timing",
                        "lockstep", "--duration", "0.3", "--out", str(tmp_path), "--no-plots", "--quiet"],
                       capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    path = tmp_path / "run.mcap"
    fast = _Counting(monkeypatch)
    got = reader.read_run(path, None)
    assert fast.cols > 0 and len(got.table("/can/rx")) > 0
    # only /events (foxglove.Log: its timestamp is an object) is left to the generic path
    assert all(b.startswith(b'{"timestamp":{') for b in fast.declined_first), fast.declined_first
    _assert_same(_generic(monkeypatch, reader.read_run, path, None), got)
    assert _report(path) == _generic(monkeypatch, _report, path)


def _reformatted(path, dst, reorder: bool):
    """The synthetic run written again with every message as another writer might format it."""
    orig = McapSink.write

    def write(self, channel_id, log_time, data, publish_time=None, sequence=0):
        doc = json.loads(data)
        if reorder and isinstance(doc, dict):
            doc = dict(reversed(doc.items()))
        return orig(self, channel_id, log_time, json.dumps(doc, separators=(", ", ": ")).encode(), publish_time,
                    sequence)

    McapSink.write = write
    try:
        write_synthetic_run(dst, Synthetic(1200, margins=True, drop_encoder={10, 1000}, dup_torque={20},
                                           late={5: 200_000}, bad_crc_torque={30}), chunk_size=16 * 1024)
    finally:
        McapSink.write = orig
    return dst


@pytest.mark.parametrize("reorder", [False, True], ids=["spaced", "spaced-and-reordered"])
def test_json_formatted_by_another_writer_takes_the_generic_path_with_the_same_figures(synthetic, tmp_path,
                                                                                         monkeypatch, reorder):
    other = _reformatted(synthetic, tmp_path / "other.mcap", reorder)
    fast = _Counting(monkeypatch)
    log = reader.read_run(other, TOPICS)
    assert fast.cols == 0 and fast.declined > 0  # not our writer's exact form: every batch generic
    ours = reader.read_run(synthetic, TOPICS)
    for topic, t in ours.tables.items():
        o = log.tables[topic]
        cols = list(t.columns) if not reorder else sorted(t.columns)
        assert (list(o.columns) if not reorder else sorted(o.columns)) == cols, topic
        for c in cols:
            assert same_column(t[c], o[c]), (topic, c)
    assert _report(other) == _report(synthetic)


def _batch(bodies: list[bytes]):
    buf = b"".join(bodies)
    ends = np.cumsum([len(b) for b in bodies]).astype(np.int64)
    return buf, ends - np.array([len(b) for b in bodies]), ends


def _generic_cols(bodies: list[bytes]):
    return reader._generic_columns(orjson.loads(b"[" + b",".join(bodies) + b"]"))


FLOATS = [0.1, -0.016507648209025293, 1e-300, 5e-324, 1.7976931348623157e308, -0.0, 123456789012345.67,
          2.2250738585072014e-308, 0.30000000000000004, 1e22, 1e23, 9007199254740993.0, 4.35e-5]


@pytest.mark.parametrize("seed", [1, 2])
def test_numbers_read_bit_for_bit_as_orjson_reads_them(seed):
    rng = np.random.default_rng(seed)
    vals = list(rng.standard_normal(4000) * 10.0 ** rng.integers(-30, 30, 4000)) + list(rng.random(2000)) + FLOATS
    bodies = [orjson.dumps({"seq": i, "x": float(v), "n": None if i % 7 == 0 else int(rng.integers(-2**62, 2**62)),
                            "big": 2**60 + i, "z": 0 if i % 2 else -0.0})
              for i, v in enumerate(vals)]
    bodies += [b'{"seq":1,"x":1E+5,"n":-0,"big":18446744073709551616,"z":1e5}']  # literals orjson never writes
    # halfway cases of the 128-bit division path (ties to even) and its edges (10**-21, 10**-22, 19 digits)
    bodies += [b'{"seq":%d,"x":%s,"n":0,"big":0,"z":0}' % (i, x) for i, x in enumerate((
        b"18014398509481986.0", b"18014398509481990.0", b"18014398509481986.5", b"9007199254740993.0",
        b"9007199254740995.0", b"0.1000000000000000055511151231257827", b"9999999999999999999e-21",
        b"1234567890123456789e-22", b"0.000000000000000000001", b"-0.016507648209025293"))]
    got = fastcols.columns(*_batch(bodies))
    assert got is not None
    want = _generic_cols(bodies)
    assert list(got) == list(want)
    assert all(same_column(got[k], np.ascontiguousarray(want[k])) for k in want)


def _raw(**kw) -> bytes:
    d = {"seq": 1, "t_rx_ns": 1700000000000000000, "channel": "can0", "id": 272, "is_fd": False, "len": 2,
         "data": "AQI=", "bytes": [1, 2]}
    d.update(kw)
    return orjson.dumps(d)


def test_mixed_columns_read_as_the_generic_path_builds_them():
    bodies = [_raw(), _raw(seq=2, bytes=[], len=0), _raw(seq=3, channel="vcän", bytes=list(range(64)), len=64)]
    got, want = fastcols.columns(*_batch(bodies)), _generic_cols(bodies)
    assert got is not None and list(got) == list(want)
    assert all(same_column(got[k], want[k]) for k in want)
    assert got["bytes"].shape == (3, 64) and got["channel"][2] == "vcän"


@pytest.mark.parametrize("second", [
    b'{"seq":2,"x":01}', b'{"seq":2,"x":1.}', b'{"seq":2,"x":.5}', b'{"seq":2,"x":+1}', b'{"seq":2,"x":NaN}',
    b'{"seq":2,"x":1e400}', b'{"seq":2, "x":1.5}', b'{"x":1.5,"seq":2}', b'{"seq":2,"x":1.5,"y":1}',
    b'{"seq":2,"x":"1.5"}', b'{"seq":2,"x":true}', b'{"seq":2,"x":[1]}', b'{"seq":2}', b'{"seq":2,"x":1.5} ',
    b'{"seq":2,"x":1.5}{"seq":3,"x":1}', b'{"seq":2,"x":' + b"1" * 50 + b".5}"])
def test_what_it_cannot_read_exactly_is_left_to_the_generic_path(second):
    assert fastcols.columns(*_batch([b'{"seq":1,"x":0.5}', second])) is None


@pytest.mark.parametrize("second", [
    _raw(channel="a\\"), _raw(channel="a\\u00e9"), _raw(seq=1.5), _raw(is_fd=1), _raw(bytes=[256]), _raw(bytes=[-1]),
    _raw(bytes=list(range(65))), _raw(bytes=[1.0]), _raw(t_rx_ns=2**63), b'{"seq":1}', _raw()[:-1]])
def test_mixed_rows_it_cannot_read_exactly_are_left_to_the_generic_path(second):
    assert fastcols.columns(*_batch([_raw(), second])) is None
