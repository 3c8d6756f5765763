"""The N-joint arm's figure: one panel per joint, each constraint's |x| / bound over time (|D1|/Kb1, |D2|/Kb2 on
the observer's velocity, |s|/Ks, and the true |D2|/Kb2), with the bound at 1. Why normalised and not the paper's
figures 3-7: those are two panels for two joints in physical units; six joints with bounds of their own read
better side by side on one scale, where a margin above 1 is a violation whatever the joint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.sim.plots import envelope  # noqa: E402


def write_arm_plots(out: Path, res: Any) -> list[Path]:
    n, rho, kb1, kb2, ks, ref_v = res.joint_bounds()
    t = res.column("t")
    f, axes = plt.subplots(n, 1, figsize=(9, 1.6 * n + 1), sharex=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        k = str(j + 1)
        d1 = res.column("q" + k) - res.column("qd" + k)
        curves = {"|D1|/Kb1": np.abs(d1) / kb1[j],
                  "|D2|/Kb2": np.abs(res.column(f"dq{k}_hat") - ref_v[:, j]) / kb2[j],
                  "|s|/Ks": np.abs(res.column("s" + k)) / ks[j]}
        if res.ground_truth:
            curves["true |D2|/Kb2"] = np.abs(res.column("dq" + k) - ref_v[:, j]) / kb2[j]
        for label, y in curves.items():
            ax.plot(*envelope(t, y), lw=0.7, label=label)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_ylabel(res.scenario.joints[j].name, fontsize=8)
        ax.set_ylim(0, max(1.1, float(max(np.max(y) for y in curves.values())) * 1.05))
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[0, 0].set_title(f"{res.scenario.name}: |x| / bound per joint (1 = the bound)")
    axes[-1, 0].set_xlabel("t [s]")
    f.tight_layout()
    path = out / "joints.png"
    f.savefig(path, dpi=110)
    plt.close(f)
    return [path]
