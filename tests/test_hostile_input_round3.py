"""Issue 23, items 7 and 8: hostile input that passed the parsers last round (docs/safety.md, hostile input).
Each case runs the CLI in-process (or the loader) and checks the exit code, one line on stderr, the field named
and that nothing ran or was written over."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import pytest
import yaml

from hil_contracts.scenario import ConfigError, parse_scenario
from tests.helpers import CONFIG, ROOT, run_cli


def one_line(err: str) -> str:
    assert err and "\n" not in err and "Traceback" not in err, err
    return err


def cli(*argv: str) -> tuple[int, str, str]:
    """`bsm-hil ARGV` in a child process (`run` re-executes itself in a network namespace: never in pytest's)."""
    if argv[0] != "run":
        return run_cli(*argv)
    p = subprocess.run([sys.executable, "-m", "tools.cli", *argv], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    return p.returncode, p.stdout, p.stderr.strip()


# --- 7: a mass or length factor of zero is refused at parse time, not a ZeroDivisionError in every worker -------
@pytest.mark.parametrize("perturb,word", [("m2=x0", "a mass factor must be >= 0.001"),
                                          ("l2=x0", "a length factor must be >= 0.001"),
                                          ("m1=x0.0000001", "a mass factor"),
                                          ("m1=±20%,m1=5%", "'m1' given twice"),
                                          ("payload=0.1,payload=0.2", "'payload' given twice")])
def test_a_zero_mass_or_length_factor_or_a_twice_named_perturbation_is_refused_before_any_run(tmp_path, perturb,
                                                                                            word):
    rc, _, err = run_cli("sweep", "--config", str(CONFIG / "paper.yaml"), "--seeds", "1", "--duration", "0.01",
                         "--quiet", "--perturb", perturb, "--out", str(tmp_path / "s"))
    assert rc == 2 and word in one_line(err) and "--perturb" in err, err
    assert not (tmp_path / "s").exists()


def test_zero_gravity_and_zero_disturbance_factors_are_still_plants():
    from tools.sim.sweep import parse_perturb

    assert parse_perturb("g=x0,dist=x0") == {"g": (0.0, 0.0), "dist": (0.0, 0.0)}


# --- 8: duplicate keys in an injection spec ------------------------------------------------------------------------
@pytest.mark.parametrize("spec", ["noise@1:ms=5,ms=10", "drop-burst@0.5:n=3,n=5"])
def test_a_key_given_twice_in_an_inject_spec_is_one_line_exit_2_not_the_last_one_wins(tmp_path, spec):
    rc, _, err = cli("run", "--config", str(CONFIG / "digital-1k.yaml"), "--duration", "0.5", "--inject", spec,
                         "--out", str(tmp_path / "r"))
    assert rc == 2 and "given twice" in one_line(err) and spec in err, err
    assert not (tmp_path / "r" / "hil.json").exists()


# --- 8: a run too short for one tick has no verdict --------------------------------------------------------------
@pytest.mark.parametrize("cmd", ["sim", "run", "sweep"])
def test_a_duration_shorter_than_one_control_period_is_refused_not_judged_held(tmp_path, cmd):
    """`sim --duration 1e-9` said "1/1 runs held" for a run in which no tick ran."""
    extra = ["--seeds", "1", "--quiet"] if cmd == "sweep" else []
    rc, out, err = cli(cmd, "--config", str(CONFIG / "digital-1k.yaml"), "--duration", "1e-9", *extra,
                           "--out", str(tmp_path / "o"))
    assert rc == 2 and "--duration" in one_line(err) and "no tick would run" in err, err
    assert "held" not in out and not (tmp_path / "o" / "metrics.json").exists()


def test_a_duration_of_one_control_period_runs_and_is_judged_on_its_tick(tmp_path):
    rc, _, err = run_cli("sim", "--config", str(CONFIG / "digital-1k.yaml"), "--duration", "0.001", "--no-compare",
                         "--out", str(tmp_path / "o"))
    assert rc == 0, err
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["all_constraints_held"] in (True, False)


# --- 8: `schema --out` never writes over a file it did not write -------------------------------------------------
def test_schema_out_refuses_to_overwrite_a_scenario_and_rewrites_its_own_schema(tmp_path):
    from hil_contracts.scenario import scenario_json_schema
    from tools.commands.schema import TITLE

    assert scenario_json_schema()["title"] == TITLE  # the mark the refusal reads
    sc = tmp_path / "copy-of-a-scenario.yaml"
    before = (CONFIG / "paper.yaml").read_bytes()
    sc.write_bytes(before)
    rc, _, err = run_cli("schema", "--out", str(sc))
    assert rc == 2 and "not a scenario JSON Schema" in one_line(err) and "--force" in err, err
    assert sc.read_bytes() == before
    own = tmp_path / "schema.json"
    assert run_cli("schema", "--out", str(own))[0] == 0
    assert run_cli("schema", "--out", str(own))[0] == 0  # its own output: rewritten without --force
    assert json.loads(own.read_text())["title"] == TITLE
    rc, _, err = run_cli("schema", "--out", str(sc), "--force")
    assert rc == 0 and json.loads(sc.read_text())["title"] == TITLE, err


# --- 8: node ids, rated torque and gear: the bus's and physics' ranges, naming the field --------------------------
@pytest.fixture(scope="module")
def cia402_raw():
    return yaml.safe_load((CONFIG / "cia402-two-axis.yaml").read_text())


def _cia(raw, **bus):
    r = copy.deepcopy(raw)
    r["bus"].update(bus)
    return parse_scenario(r)


@pytest.mark.parametrize("ids", [[1, 2], [2, 126], [100, 42]])
def test_a_cia402_node_id_anywhere_in_canopens_1_to_126_is_accepted_and_its_cob_ids_fit(cia402_raw, ids):
    from can_dbc import cia402 as co
    from can_dbc import codec

    sc = _cia(cia402_raw, node_ids=ids)
    assert sc.bus.node_ids == tuple(ids)
    own = {base + n for n in ids for base in (co.EMCY_BASE, co.TPDO1_BASE, co.RPDO1_BASE, co.SDO_TX_BASE,
                                                co.SDO_RX_BASE, co.HEARTBEAT_BASE)}
    others = {co.NMT_ID, co.SYNC_ID, co.HEARTBEAT_BASE + co.MASTER_ID, codec.ENABLE_ID, codec.ESTOP_ID}
    assert max(own) <= 0x7FF and not own & others and len(own) == 12  # 11-bit, no id shared


@pytest.mark.parametrize("ids,word", [([0, 2], r"bus\.node_ids\[0\]: node id 0 addresses every node"),
                                      ([2, 127], r"bus\.node_ids\[1\]: 127 is this controller's own CANopen node id"),
                                      ([2, 128], r"bus\.node_ids\[1\]: must be in \[0, 127\]")])
def test_a_cia402_node_id_outside_the_drives_range_names_the_field(cia402_raw, ids, word):
    with pytest.raises(ConfigError, match=word):
        _cia(cia402_raw, node_ids=ids)


@pytest.mark.parametrize("bus,word", [
    ({"rated_torque_nm": 1e-12}, r"^bus\.rated_torque_nm: must be >= 0\.001"),
    ({"rated_torque_nm": 0.001}, r"^bus\.rated_torque_nm: .*beyond the int16 target torque 0x6071"),
    ({"gear_ratio": [1e9, 1.0]}, r"^bus\.gear_ratio\[0\]: must be <= 10000"),
    ({"gear_ratio": [1.0, 5000.0]}, r"^bus\.gear_ratio\[1\]: .*per-mille step.*needs >= 100"),
    ({"gear_ratio": [1.0, 1e-6]}, r"^bus\.gear_ratio\[1\]: must be >= 0\.01"),
])
def test_a_rated_torque_or_gear_outside_its_physical_range_names_the_field(cia402_raw, bus, word):
    """`rated_torque_nm: 1e-12` and gear 1e9 were accepted, and the run then faulted MODEL_RESIDUAL."""
    with pytest.raises(ConfigError, match=word):
        _cia(cia402_raw, **bus)


def test_a_bad_gear_in_a_config_file_is_one_line_exit_2_from_run(tmp_path, cia402_raw):
    r = copy.deepcopy(cia402_raw)
    r["bus"]["gear_ratio"] = [1e9, 1.0]
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(r))
    rc, _, err = cli("run", "--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "r"))
    assert rc == 2 and "bus.gear_ratio[0]" in one_line(err), err


# --- 8: the .asc reader names the file and the line -----------------------------------------------------------------
ASC = """date Tue Nov 14 22:13:20.000 2023
base hex  timestamps absolute
internal events logged
Begin Triggerblock Tue Nov 14 22:13:20.000 2023
 0.000000 Start of measurement
 0.000050 1  100             Rx   d 8 00 00 00 ED E5 FF 00 DF
 0.000562 1  zz              Rx   d 8 00 00 0C FE 00 00 01 D9
 0.001050 1  100             Rx   d 8 21 00 00 ED E5 FF 01 F0
 0.001562 1  110             Rx   d 8 00 00 0C FE 00 0G 01 D9
End TriggerBlock
"""


def test_an_asc_bad_frame_line_is_skipped_counted_and_named_by_file_and_line(tmp_path):
    asc = tmp_path / "bad.asc"
    asc.write_text(ASC)
    rc, _, err = run_cli("analyze", str(asc), "--out", str(tmp_path / "an"), "--no-plots", "--quiet")
    assert rc == 0 and f"{asc}:7:" in one_line(err) and "skipped 2 bad lines, kept 2 frames" in err, err
    lines = ASC.splitlines()
    (tmp_path / "all.asc").write_text("\n".join(lines[:6]).replace(" 100 ", " xyz ") + "\n")
    rc, _, err = run_cli("analyze", str(tmp_path / "all.asc"), "--out", str(tmp_path / "an"), "--no-plots")
    assert rc == 2 and "all.asc:6:" in one_line(err) and "no frame readable" in err, err
