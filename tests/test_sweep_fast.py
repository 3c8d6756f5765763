"""The sweep's cuts (issue 25 item 4) change no result: the compiled loop's own LSB quantiser is the bus codec's
bit for bit, and a sweep's rows are those of the single-run path (parse, override, perturb, simulate, metrics)
for the same seed and factors."""

from __future__ import annotations

import math
import random
import struct

from can_dbc import codec, lsb


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def test_the_loops_lsb_quantiser_is_the_bus_paths_bit_for_bit():
    """can_dbc.lsb (compiled with the core, called natively by the simulator's loop) against decode(encode()),
    the frame's own arithmetic, on the ties, the saturation edges and random torques."""
    rng = random.Random(25)
    edges = [0.0, -0.0, 0.0005, -0.0005, 0.0015, 0.0025, -0.0025, 0.0035, 32.767, -32.767, 32.7674, 32.7675,
             -32.7676, 40.0, -40.0, 1e300, -1e300, math.inf, -math.inf, 1e-320, 12.0, -5.0]
    ties = [(k + 0.5) * 0.001 for k in range(-2000, 2000)]  # quotients at or next to an exact .5
    draws = [rng.choice((rng.uniform(-50.0, 50.0), rng.gauss(0.0, 1e-3), rng.uniform(-12.0, 12.0)))
             for _ in range(20_000)]
    for tau in edges + ties + draws:
        bus = codec.decode_torque(codec.encode_torque(tau, 0.0, 0, 0, 0))[0]
        assert _bits(lsb.quantize_torque(tau)) == _bits(bus) == _bits(codec.quantize_torque(tau)), tau


def _flat(metrics: dict) -> dict:
    """metrics.json's judged figures flattened as a sweep row names them (j1_margin_delta1, j2_holds_s, ...)."""
    out = {k: metrics[k] for k in ("all_constraints_held", "all_true_constraints_held", "controller_faults")}
    for j, jm in enumerate(metrics["joints"], start=1):
        for key, val in jm.items():
            for k2, v2 in (val.items() if isinstance(val, dict) else ((None, val),)):
                out[f"j{j}_{key}" + (f"_{k2}" if k2 else "")] = v2
    pl = metrics.get("plausibility")
    if pl is not None:
        out["plausibility_would_fault_at_s"] = pl["would_fault_at_s"]
        out["plausibility_residual_margin_max"] = max(pl["residual_margin"])
    return out


def test_a_sweeps_rows_are_the_single_run_sims_of_the_same_seed_and_plant(tmp_path):
    """The sweep's path (warm forked workers, the scenario parsed once per worker, factors applied to the parsed
    plant, rows through the pool and rows.jsonl) against `bsm-hil sim` of a config that spells each run's
    perturbed plant out, with the run's seed: the same figures, bit for bit (JSON keeps doubles exactly)."""
    import json

    import yaml

    from tests.helpers import CONFIG, run_cli

    seeds, dur = (3, 6), "0.4"
    rc, out, err = run_cli("sweep", "--config", str(CONFIG / "digital-1k.yaml"), "--seeds", f"{seeds[0]}:{seeds[1]}",
                           "--perturb", "m1=±20%,m2=±20%,dist=±30%", "--duration", dur, "--jobs", "2", "--quiet",
                           "--out", str(tmp_path / "sweep"))
    assert rc == 0, err
    rows = [json.loads(line) for line in (tmp_path / "sweep" / "rows.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == list(range(*seeds))
    base = yaml.safe_load((CONFIG / "digital-1k.yaml").read_text())
    for row in rows:
        doc = yaml.safe_load(yaml.safe_dump(base))
        doc["plant"]["perturb"] = {"m1": row["perturb_m1"], "m2": row["perturb_m2"]}
        for joint in doc["plant"]["disturbance"].values():
            for term in joint:
                term["amp"] = term["amp"] * row["perturb_dist"]
        cfg = tmp_path / f"seed{row['seed']}.yaml"
        cfg.write_text(yaml.safe_dump(doc))
        one = tmp_path / f"sim{row['seed']}"
        rc, _, err = run_cli("sim", "--config", str(cfg), "--seed", str(row["seed"]), "--duration", dur,
                             "--no-compare", "--no-plots", "--quiet", "--out", str(one))
        assert rc == 0, err
        expected = _flat(json.loads((one / "metrics.json").read_text()))
        got = {k: row[k] for k in expected}
        assert got == expected, row["seed"]
        assert len(expected) > 40  # every joint's figures were compared, not an empty set
