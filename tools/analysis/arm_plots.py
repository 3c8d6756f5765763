"""The figures of an N-joint arm recording (`bsm-hil analyze`): one panel per joint of what the bus shows,
|D1|/Kb1 from the encoder counts and |tau|/limit from the torque frames over time (1 = the bound), and the
sample -> answer chain's histogram. Why apart from tools/analysis/report.py: those figures are the two-link
telemetry's; here only the frames are (tools/analysis/arm.py gives the series)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def write_arm_plots(out: Path, series: dict[str, Any], report: dict[str, Any]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[Path] = []
    joints = report["arm"]["joints"]
    t, tt = series["t_s"], series["t_tau_s"]
    if len(t):
        f, axes = plt.subplots(len(joints), 1, figsize=(9, 1.6 * len(joints) + 0.6), sharex=True, squeeze=False)
        for j, (ax, name) in enumerate(zip(axes[:, 0], joints, strict=True)):
            ax.plot(t, series["d1_ratio"][:, j], lw=0.8, label="|D1|/Kb1 (positions on the bus)")
            if "d2_ratio" in series:  # a drive that reports its velocity (ODrive's estimates)
                ax.plot(t, series["d2_ratio"][:, j], lw=0.8, label="|D2|/Kb2 (the drive's velocity)")
            if len(tt):
                ax.plot(tt, series["tau_ratio"][:, j], lw=0.8, label="|tau|/limit (torque frames)")
            ax.axhline(1.0, color="k", lw=0.6, ls="--")
            ax.set_ylabel(name, fontsize=8)
            top = max(float(np.nanmax(series[k][:, j])) for k in ("d1_ratio", "d2_ratio") if k in series)
            ax.set_ylim(0, max(1.1, top * 1.05))
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("t = k T [s]")
        f.suptitle("per joint, from the bus" + ("" if "d2_ratio" in series else " (D2 and s are not on the bus)"),
                   fontsize=9)
        files.append(_save(plt, f, out / "arm_joints_bus.png"))
    chain = series["chain_us"]
    if len(chain):
        f, ax = plt.subplots(figsize=(7, 3))
        ax.hist(chain, bins=60)
        ax.set_xlabel("complete sample on the bus -> complete torque answer on the bus [us]")
        ax.set_ylabel("ticks")
        files.append(_save(plt, f, out / "arm_latency_chain.png"))
    return files


def _save(plt: Any, f: Any, p: Path) -> Path:
    f.tight_layout()
    f.savefig(p, dpi=100)
    plt.close(f)
    return p
