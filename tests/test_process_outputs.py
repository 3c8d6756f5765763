"""The controller's and the emulator's row logs written without numpy (hil_contracts.process.LogRows): the same
bytes as np.save of the same rows, so every reader of controller.npy / emulator.npy sees what it saw."""

from __future__ import annotations

import io
from array import array

import numpy as np
import pytest

from hil_contracts.process import LogRows, write_outputs


@pytest.mark.parametrize("rows,cols", [(0, 13), (1, 13), (7, 1), (999, 9), (1000, 9), (20022, 22), (123457, 13)])
def test_log_rows_are_the_bytes_np_save_writes(rows, cols):
    rng = np.random.default_rng(rows)
    values = rng.standard_normal(rows * cols) * 10.0 ** rng.integers(-300, 300, rows * cols)
    buf = array("d", values.tolist()) + array("d", [1.5, -2.5] * cols)  # a log longer than its rows (capacity)
    ref = io.BytesIO()
    np.save(ref, np.frombuffer(buf, dtype=float, count=rows * cols).reshape(rows, cols).copy())
    assert LogRows(buf, rows, cols).npy() == ref.getvalue()


def test_write_outputs_of_log_rows_loads_back_as_the_rows(tmp_path):
    buf = array("d", [float(i) for i in range(30)])
    write_outputs(tmp_path, "controller", LogRows(buf, 2, 13), tuple("abcdefghijklm"), {"counters": {}})
    got = np.load(tmp_path / "controller.npy")
    assert got.shape == (2, 13) and got.dtype == np.float64 and list(got.ravel()) == list(buf[:26])


def test_log_rows_past_the_log_are_refused():
    with pytest.raises(ValueError, match="3 x 13 rows, but the log holds 26"):
        LogRows(array("d", [0.0] * 26), 3, 13).npy()
