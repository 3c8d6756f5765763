"""The cost of the N-joint loop: a 20 s sim of the 6-DOF arm (config/arm/ur5-1k.yaml: 1 kHz control, 10 kHz
plant, Pinocchio's ABA in the RK4) beside the two-link product loop (config/digital-1k.yaml, the compiled core,
same rates) in the same process, and the tick work of each part: one controller tick, one plant RK4 step, one
`pin.aba` call. Printed, never asserted (docs/benchmarks.md).

Usage: python benchmarks/bench_arm.py [--duration S] [--runs N]   (needs bsm-hil[urdf])
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from hil_contracts.scenario import load_scenario  # noqa: E402
from tools.sim.simulator import simulate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def tick_work(sc) -> dict[str, float]:
    """Microseconds per controller tick, per plant RK4 step and per ABA call of the arm scenario."""
    from firmware_py.core.controller_n import ControllerN
    from plant_emulator.plant_n import DisturbanceN, PlantN
    from tools.sim.simulator_n import models

    nominal, true = models(sc)
    ctrl = ControllerN(sc.controller, sc.joints, nominal)
    q0 = [p.q0 for p in sc.joint_plant]
    ctrl.reset(0.0, q0)
    k = iter(range(10**9))
    tick = _per_call_us(lambda: ctrl.update(next(k) * 1e-3, q0), 2000)
    plant = PlantN(true, DisturbanceN([p.disturbance for p in sc.joint_plant]), sc.plant.rate_hz, q0,
                   [p.dq0 for p in sc.joint_plant], [j.torque_limit for j in sc.joints])
    step = _per_call_us(lambda: plant._rk4(0.0, 1e-4), 5000)
    z = np.zeros(sc.n)
    aba = _per_call_us(lambda: true.accel_array(z, z, z), 20000)
    return {"controller tick": tick, "plant RK4 step": step, "pin.aba": aba}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args()
    from tools.sim.simulator_n import simulate_arm

    arm = load_scenario(ROOT / "config" / "arm" / "ur5-1k.yaml").with_overrides(duration_s=args.duration)
    two = load_scenario(ROOT / "config" / "digital-1k.yaml").with_overrides(duration_s=args.duration)
    walls: dict[str, list[float]] = {"6-DOF arm (ur5-1k)": [], "two-link (digital-1k)": []}
    for _ in range(args.runs):  # interleaved, so that a noisy host weighs on both alike
        walls["6-DOF arm (ur5-1k)"].append(simulate_arm(arm).wall_s)
        walls["two-link (digital-1k)"].append(simulate(two).wall_s)
    print(f"{args.duration:g} s sim, 1 kHz control, 10 kHz plant, median of {args.runs} run(s), same process:")
    med = {k: statistics.median(v) for k, v in walls.items()}
    for name, w in med.items():
        print(f"  {name:<24} {w:8.2f} s wall  ({w / args.duration:.2f} s per simulated second)")
    print(f"  ratio 6-DOF / two-link: {med['6-DOF arm (ur5-1k)'] / med['two-link (digital-1k)']:.1f}x")
    print("tick work of the 6-DOF arm (us):")
    for name, us in tick_work(arm).items():
        print(f"  {name:<16} {us:8.1f}")


if __name__ == "__main__":
    main()
