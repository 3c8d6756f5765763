"""Summary statistics of timing columns: percentiles and log-spaced histograms."""

from __future__ import annotations

import numpy as np

PERCENTILES = (50, 90, 99, 99.9)


def stats(x: np.ndarray, scale: float = 1.0) -> dict[str, float]:
    """n, mean, min, p50..p99.9, max of the finite values of x * scale."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)] * scale
    if len(x) == 0:
        return {"n": 0}
    q = np.percentile(x, PERCENTILES)
    out = {"n": int(len(x)), "mean": float(x.mean()), "min": float(x.min())}
    out.update({f"p{p:g}": float(v) for p, v in zip(PERCENTILES, q, strict=True)})
    out["max"] = float(x.max())
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()}


def log_histogram(x_us: np.ndarray, lo: float = 0.1) -> dict[str, list[float]]:
    """Counts in log-spaced bins (values below `lo` go into the first bin), for heavy-tailed timing."""
    x = np.asarray(x_us, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"edges_us": [], "counts": []}
    hi = max(float(x.max()), lo * 10)
    edges = np.concatenate([[0.0], np.geomspace(lo, hi * 1.0001, 41)])
    counts, _ = np.histogram(np.clip(x, 0, None), bins=edges)
    return {"edges_us": [round(float(e), 4) for e in edges], "counts": counts.astype(int).tolist()}


def distinct(a: np.ndarray) -> np.ndarray:
    """np.unique of an integer array (sorted distinct values, same dtype), by one sort: numpy 2.4's np.unique
    hashes, ~100x slower when most values differ (3.6 M sequence numbers of an hour: 6.5 s against 0.06 s)."""
    s = np.sort(a, kind="stable")
    return s[np.concatenate([[True], s[1:] != s[:-1]])] if len(s) else s
