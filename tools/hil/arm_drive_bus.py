"""`bsm-hil run` of an N-joint scenario over a drive bus (`bus: {profile: odrive-cansimple | cia402}`, one node per
joint): what tools.hil.arm_run needs beside the bsm-hil arm profile's frame layout, in the same shape (parts(),
bus_load(rate), fd), so arm_run only dispatches on the profile.

Why here and not in arm_run: the drive profiles' bus load is can_dbc.bus_load's (the one computation, also the
scenario loader's refusal) and their words in the summary are theirs; arm_run stays the run's skeleton.
"""

from __future__ import annotations

from typing import Any

from can_dbc import bus_load
from hil_contracts.scenario import bus_load_refusal

DRIVE_PROFILES = ("odrive-cansimple", "cia402")


class DriveBusLayout:
    """The cycle of one drive node per joint on one bus (the scenario's bus section)."""

    fd = False

    def __init__(self, sc: Any) -> None:
        self.sc, self.bus = sc, sc.bus
        self.profile = str(sc.bus.profile)

    def parts(self) -> int:
        return self.sc.n  # one node per joint, each with its own frames each way

    def bus_load(self, rate_hz: float) -> float:
        b = self.bus
        return bus_load.compute(self.profile, self.sc.n, rate_hz, b.bitrate_bps, b.data_bitrate_bps,
                                b.heartbeat_hz).load

    def refusal(self, rate_hz: float) -> str | None:
        """The loader's one line (the load, the ways out) for the rate of this run (--ctrl-hz included)."""
        return bus_load_refusal(self.bus, self.sc.n, rate_hz)

    def words(self, rate_hz: float) -> str:
        ids = ", ".join(str(i) for i in self.bus.node_ids)
        return (f"{self.profile}, {self.sc.n} nodes ({ids}), {self.bus_load(rate_hz):.0%} of "
                f"{self.bus.bitrate_bps / 1e6:g} Mbit/s")

    def label(self) -> str:
        return f"{self.profile} (N-joint, one node per joint: {list(self.bus.node_ids)})"


def drive_layout(sc: Any) -> DriveBusLayout | None:
    """The drive bus' layout if the scenario declares one, else None (the bsm-hil arm profile)."""
    bus = getattr(sc, "bus", None)
    if bus is None or str(bus.profile) not in DRIVE_PROFILES:
        return None
    return DriveBusLayout(sc)
