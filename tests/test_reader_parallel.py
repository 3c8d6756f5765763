"""Issue 25 item 5: the chunks of a long recording read by several processes (tools.recording.parallel) give
exactly what the one-process walk gives: the same tables (values, dtypes, column order), counts, metadata,
truncation and stop reason, the same decompression-cap error; and analyze's report is the same."""

from __future__ import annotations

import os
import shutil

import pytest

from tests.helpers import assert_same_runlog as _assert_same
from tools import analysis as an
from tools.recording import parallel, reader
from tools.recording.synth import Synthetic, write_synthetic_run
from tools.sim.forked import parallel_ok

TOPICS = {"/can/rx", "/ctrl/state", "/plant/truth", "/events"}


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("par") / "run.mcap"
    write_synthetic_run(path, Synthetic(3000, margins=True, drop_encoder={10, 1000}, dup_torque={20},
                                        late={5: 200_000}), chunk_size=16 * 1024)
    return path


@pytest.fixture(autouse=True)
def _any_size(monkeypatch):
    monkeypatch.setattr(parallel, "PARALLEL_MIN_BYTES", 0)  # split even a small file


def test_the_plan_cuts_whole_chunks_in_order(run_file):
    spans = parallel.plan(run_file, 3)
    assert spans is not None and len(spans) == 3
    assert spans[0].start == 0 and spans[-1].stop is None
    assert all(a.stop == b.start for a, b in zip(spans, spans[1:], strict=False))
    assert spans[1].chunks_before > 0 and spans[2].decompressed_before > spans[1].decompressed_before
    assert spans[1].channels  # the recorder declares its channels before the first chunk


@pytest.mark.parametrize("processes", [2, 3, 5])
@pytest.mark.parametrize("topics", [TOPICS, None])
def test_parallel_read_equals_the_serial_read(run_file, processes, topics):
    if not parallel_ok():
        pytest.skip("no fork or one CPU: read_run_parallel is read_run")
    _assert_same(reader.read_run(run_file, topics), parallel.read_run_parallel(run_file, topics, processes=processes))


@pytest.mark.parametrize("shared", [True, False])
def test_the_children_columns_through_shared_memory_or_the_pipe(run_file, monkeypatch, shared):
    """A child's numeric columns come back through /dev/shm (mapped copy-on-write: writable here) or, without it,
    pickled through the pipe: the same tables either way."""
    if not parallel_ok():
        pytest.skip("no fork or one CPU: read_run_parallel is read_run")
    if shared and not os.path.isdir("/dev/shm"):
        pytest.skip("no /dev/shm here")
    used = []
    real = parallel._shared_file

    def shared_file():
        f = real() if shared else None
        used.append(f is not None)
        return f

    monkeypatch.setattr(parallel, "_shared_file", shared_file)
    got = parallel.read_run_parallel(run_file, TOPICS, processes=3)
    assert used == [shared, shared]  # one file per child span (3 processes: 2 children)
    _assert_same(reader.read_run(run_file, TOPICS), got)
    col = got.tables["/plant/truth"]["mono_ns"]
    col[:1] = col[:1]  # a column is writable whichever way it came


def test_a_cut_file_and_a_damaged_chunk_stop_where_the_serial_read_stops(run_file, tmp_path):
    data = run_file.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    damaged = tmp_path / "damaged.mcap"
    spans = parallel.plan(run_file, 2)
    hit = spans[1].start + 40 + (len(data) - spans[1].start) // 4  # inside a chunk of the second span
    damaged.write_bytes(data[:hit] + bytes([data[hit] ^ 0xFF]) + data[hit + 1:])
    first = tmp_path / "first.mcap"  # a damaged chunk in the first span: the second span's read is dropped
    hit = len(data) // 5
    first.write_bytes(data[:hit] + bytes([data[hit] ^ 0xFF]) + data[hit + 1:])
    for path in (cut, damaged, first):
        a = reader.read_run(path, TOPICS)
        assert a.truncated and a.stop_reason
        _assert_same(a, parallel.read_run_parallel(path, TOPICS, processes=2))


def test_the_decompression_cap_is_the_same_error(run_file):
    with pytest.raises(reader.DecompressionLimit) as serial:
        reader.read_run(run_file, TOPICS, max_decompressed=200_000)
    with pytest.raises(reader.DecompressionLimit) as par:
        parallel.read_run_parallel(run_file, TOPICS, max_decompressed=200_000, processes=2)
    assert str(serial.value) == str(par.value) and "chunk" in str(par.value)


def test_a_small_file_or_one_process_reads_serially(run_file, monkeypatch):
    assert parallel.plan(run_file, 1) is None
    monkeypatch.setattr(parallel, "PARALLEL_MIN_BYTES", run_file.stat().st_size + 1)
    assert parallel.plan(run_file, 2) is None


def test_channels_declared_inside_chunks_fall_back_to_the_serial_read(tmp_path):
    mcap_writer = pytest.importorskip("mcap.writer")
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = mcap_writer.Writer(f, chunk_size=4096)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/ctrl/state", "json", sid)
        for i in range(3000):
            w.add_message(cid, i * 1000, b'{"k":%d,"t":%r}' % (i, i / 7), i * 1000, sequence=i)
        w.finish()
    _assert_same(reader.read_run(path, TOPICS), parallel.read_run_parallel(path, TOPICS, processes=2))


def test_analyze_reports_the_same_from_the_parallel_read(run_file, tmp_path, monkeypatch):
    one = tmp_path / "one.mcap"
    shutil.copy(run_file, one)
    a = an.analyze(an.load(run_file)).report
    monkeypatch.setattr(parallel, "PARALLEL_MIN_BYTES", 1 << 62)  # the serial read
    b = an.analyze(an.load(one)).report
    for r in (a, b):
        r.pop("file"), r.pop("timing_s")
    assert a == b
