"""The bus load before a run (issue 24 item 4, can_dbc.bus_load): a scenario whose cycle does not fit its bus is
refused by the strict loader in one line with the load and the ways out; one that fits loads, with one drive node
per joint. The worst-case lengths are checked against the frames the codecs actually build."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from can_dbc import bus_load, codec
from can_dbc import cia402 as co
from can_dbc import odrive as od
from hil_contracts.scenario import load_scenario, scenario_from_text
from hil_contracts.schema import ConfigError
from tests.helpers import ROOT

UR5 = ROOT / "config" / "arm" / "ur5-1k.yaml"

pytestmark = pytest.mark.unit
# the UR5's 150 N m shoulder on a 1 N m rated motor needs a gear for 0x6071's int16 per mille (the load check's
# subject here is the bus, so every CiA 402 case is geared)
GEARED = "gear_ratio: [100, 100, 100, 100, 100, 100]"


def _ur5(tmp_path: Path, rate_hz: float, bus: str) -> Path:
    text = UR5.read_text().replace("  rate_hz: 1000\n  xi0", f"  rate_hz: {rate_hz:g}\n  xi0")
    assert f"rate_hz: {rate_hz:g}\n  xi0" in text
    (tmp_path / "urdf").symlink_to(UR5.parent / "urdf")
    p = tmp_path / "six.yaml"
    p.write_text(text + f"bus: {bus}\n")
    return p


def test_frame_lengths_are_the_codecs_own():
    """The table's data lengths are what the project's codecs put on the bus."""
    frames = {f.what: f.data_bytes for p in ("cia402", "odrive-cansimple", "bsm-hil")
              for f in bus_load.cyclic_frames(p, 2, 1000.0, 10.0, 100.0, fd=False)}
    assert frames["TPDO1"] == len(co.encode_tpdo1(0x27, 123))
    assert frames["RPDO1"] == len(co.encode_rpdo1(0x0F, 5))
    assert frames["Get_Encoder_Estimates"] == len(od.encode_encoder_estimates(1.0, 2.0))
    assert frames["Set_Input_Torque"] == len(od.encode_set_input_torque(0.5))
    assert frames["Encoder"] == len(codec.encode_encoder(1, 2, 3))
    assert frames["Torque"] == len(codec.encode_torque(0.1, 0.2, 1, 2, codec.FLAG_ENABLED))
    # worst-case stuffing: 8 data bytes are 135 bit times (of them 24 stuff bits), an empty frame 55
    assert bus_load.classic_bits(8) == 135 and bus_load.classic_bits(0) == 55
    from firmware_py.cia402_io import HEARTBEAT_MS

    assert bus_load.CIA402_DRIVE_HEARTBEAT_HZ == 1000.0 / HEARTBEAT_MS  # what the master writes to 0x1017
    # docs/deploy.md's hand count for two CiA 402 axes at 1 kHz: 475 bits a cycle, 9.1 kbit/s of heartbeats
    two = bus_load.compute("cia402", 2, 1000.0)
    assert round(two.cycle_s * 1e6) == 475 and round(two.per_s_extra * 1e6) == 9100


def test_six_cia402_axes_at_1khz_on_1mbit_are_refused_in_one_line(tmp_path):
    path = _ur5(tmp_path, 1000, "{profile: cia402, " + GEARED + "}")
    with pytest.raises(ConfigError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("bus: 6 cia402 axes at 1000 Hz")
    assert "133%" in msg and "1.33 Mbit/s" in msg
    assert "lower controller.rate_hz" in msg and "second bus" in msg and "classic CAN" in msg
    # the CLI: one line, exit 2, before anything runs
    p = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(path), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "133%" in p.stderr
    assert not (tmp_path / "o").exists()


def test_a_fitting_six_axis_scenario_loads_with_one_node_per_joint(tmp_path):
    sc = load_scenario(_ur5(tmp_path, 500, "{profile: cia402, " + GEARED + "}"))
    assert sc.bus.node_ids == (2, 3, 4, 5, 6, 7) and len(sc.bus.gear_ratio) == sc.n == 6
    load = bus_load.compute("cia402", 6, 500.0)
    assert load.fits and 0.6 < load.load < bus_load.MAX_LOAD
    # --ctrl-hz past what the bus carries is refused like the file
    with pytest.raises(ConfigError, match=r"^bus: 6 cia402 axes at 700 Hz"):
        sc.with_overrides(ctrl_hz=700)


@pytest.mark.parametrize(("bus", "match"), [
    ("{profile: odrive-cansimple, node_ids: [2, 3]}", r"^bus\.node_ids: one entry per joint, 6 \(got 2\)"),
    ("{profile: cia402, node_ids: [2, 3, 4, 5, 6, 6], " + GEARED + "}", r"^bus\.node_ids: every joint needs its own"),
    ("{profile: cia402, data_bitrate_bps: 5000000, " + GEARED + "}",
     r"^bus\.data_bitrate_bps: CAN FD is not for the cia402"),
    ("{profile: cia402, direction: [1, 1, 1, 1, 1, 0.5], " + GEARED + "}", r"^bus\.direction\[5\]: must be 1 or -1"),
    ("{profile: odrive-cansimple}", r"^bus: 6 odrive-cansimple axes at 500 Hz"),
])
def test_bad_n_axis_buses_are_one_line_errors(tmp_path, bus, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(_ur5(tmp_path, 500, bus))


def test_can_fd_is_a_way_out_for_the_projects_profile_only():
    classic = bus_load.compute("bsm-hil", 6, 2000.0)
    assert not classic.fits and "CAN FD (bus.data_bitrate_bps)" in classic.refusal()
    fd = bus_load.compute("bsm-hil", 6, 2000.0, 1e6, 5e6)
    assert fd.fits and fd.load < classic.load / 3
    assert "CAN FD" not in bus_load.compute("cia402", 6, 1000.0).refusal().split("ways out:")[1].split(";")[0]


def test_two_link_drive_profiles_are_checked_at_load_and_the_shipped_ones_fit():
    for name in ("cia402-two-axis.yaml", "odrive-two-axis.yaml"):
        sc = load_scenario(ROOT / "config" / name)
        assert bus_load.compute(str(sc.bus.profile), 2, sc.controller.rate_hz).fits
    text = (ROOT / "config" / "cia402-two-axis.yaml").read_text()
    with pytest.raises(ConfigError, match=r"^bus: 2 cia402 axes at 2000 Hz need 0\.95"):
        scenario_from_text(text.replace("  rate_hz: 1000\n", "  rate_hz: 2000\n", 1), "c.yaml")


def test_an_n_joint_drive_bus_gets_the_two_link_checks_per_joint(tmp_path):
    """The CiA 402 torque range per joint (the UR5's 150 N m shoulder over a 0.01 N m rated motor at gear 1 is
    15000 x 1000 per mille, beyond int16) and the ODrive node range, named by the key as for two joints."""
    with pytest.raises(ConfigError, match=r"^bus\.rated_torque_nm: 0\.01 N m x gear 1 puts joint 1's torque limit 150"):
        load_scenario(_ur5(tmp_path, 500, "{profile: cia402, rated_torque_nm: 0.01}"))
