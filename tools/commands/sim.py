"""`bsm-hil sim`: the deterministic in-process closed-loop simulation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tools.commands.common import add_scenario_arguments, out_problem, refuse, scenario
from tools.progress import Fraction


def add_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("sim", help="deterministic in-process closed-loop simulation")
    add_scenario_arguments(s)
    s.add_argument("--out", default="out/sim", help="output directory (default: out/sim)")
    s.add_argument("--no-compare", dest="compare", action="store_false",
                   help="do not also run the other law for the comparison figures")
    s.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    s.add_argument("--csv", action="store_true",
                   help="also write timeseries.csv (text; timeseries.npz, one array per column, is always written)")
    s.add_argument("--check", action="store_true",
                   help="exit 1 unless all constraints held, on the estimate and on the true velocity")
    s.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    s.add_argument("--progress", action="store_true", help="show the progress bar (stderr) even when not a terminal")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if (rc := refuse("sim", out_problem(args.out, "dir"))) is not None:
        return rc
    from tools.sim.plots import figures_drawer  # numpy, and nothing the drawer would import twice

    # matplotlib's import (most of a figure's price) starts now in a child, beside the scenario and the loops
    drawer = None if args.no_plots else figures_drawer()
    try:
        from tools.sim.report import simulate_and_write

        sc = scenario(args)
        out = Path(args.out)

        def bar(law: str) -> Fraction:
            return Fraction(f"sim {sc.name} {law}", args.quiet, args.progress)

        laws = [sc.controller.law] + (["smc" if sc.controller.law == "bsm" else "bsm"] if args.compare else [])
        summary = simulate_and_write(out, sc, laws, plots=not args.no_plots, csv=args.csv, progress=bar,
                                     drawer=drawer)
    finally:
        if drawer is not None:
            drawer.stop()
    if not args.quiet:
        print(summary)
    primary = json.loads((out / "metrics.json").read_text())
    if args.check and not (primary["all_constraints_held"] and primary["all_true_constraints_held"] is not False):
        return 1  # the simulator knows the true velocity: a held estimate alone is not a pass
    return 0
