"""The bus load of a scenario before a run: does its cycle fit the bus, worst case?

Why: a real drive bus has a bit rate, and a cycle that needs more of it than there is cannot run there at all
(six CiA 402 axes at 1 kHz need 1.33 Mbit/s of a 1 Mbit/s bus). The emulated bus (udp-netns, vcan) would carry
it anyway and the rehearsal would pass where the deployment cannot; so the load is computed from the profile's
own frames and refused before anything starts, in one line that gives the load and the ways out.

The load is the bus time of one second of the cycle: for each cyclic frame, its rate x its worst-case length in
bit times over the bit rate. The worst case is every stuff bit the data could need (classic CAN: ISO 11898-1,
a standard-id frame of s data bytes is 55 + 10 s bit times including the 3-bit interframe space; Davis et al.,
"CAN schedulability analysis refuted, revisited and revised", 2007). CAN FD: the arbitration phase and the end of
frame at the nominal rate, the data phase (ESI, DLC, data, stuff count, CRC 17/21 and its fixed stuff bits) at
the data rate. Sporadic frames (SDO, NMT, EMCY, Enable, E-stop, the error queries) are not counted: they take
the margin above MAX_LOAD.

Frames per period, N axes:
    cia402            SYNC (0 bytes), one TPDO1 (6: statusword, position) and one RPDO1 (4: controlword, torque)
                      per axis; a heartbeat (1) per node at 20 Hz and the master's at 100 Hz. Classic CAN only.
    odrive-cansimple  per axis Get_Encoder_Estimates (8) and Set_Input_Torque (8); a heartbeat (8) per axis at
                      `heartbeat_hz`. Classic CAN only (CAN Simple is an 8-byte protocol).
    bsm-hil           classic: one encoder (8) and one torque (8) frame per group of two joints; CAN FD: one of
                      each for every joint (3 bytes a joint's counts, 2 its torque, plus counter/echo/flags/CRC,
                      the DLC rounded up to a CAN FD length); CtrlStatus and EmuStatus (8) at `status_hz`.

Pure arithmetic on numbers: no clock, no I/O, imports nothing of the project.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_LOAD = 0.8  # of the bus' time: the rest is the margin for the sporadic frames and a cycle's own slack
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FD_PROFILES = ("bsm-hil",)  # the profiles whose frames may be CAN FD (the drives' protocols are classic CAN)
# what the project's CiA 402 master sets up (firmware_py.cia402_io: 0x1017 = 50 ms on each drive) and sends itself
CIA402_DRIVE_HEARTBEAT_HZ, CIA402_MASTER_HEARTBEAT_HZ = 20.0, 100.0


def classic_bits(data_bytes: int) -> int:
    """Bit times of a standard-id classic CAN data frame, worst-case stuffing, interframe space included."""
    return 55 + 10 * data_bytes


def fd_dlc_bytes(data_bytes: int) -> int:
    """The CAN FD payload length that carries `data_bytes` (the DLC's next length up)."""
    return next(n for n in FD_LENGTHS if n >= data_bytes)


def fd_seconds(data_bytes: int, bitrate_bps: float, data_bitrate_bps: float) -> float:
    """Seconds on the bus of a standard-id CAN FD frame with bit rate switch, worst-case stuffing."""
    s = fd_dlc_bytes(data_bytes)
    nominal = 17 + (17 - 1) // 4 + 13          # SOF .. BRS with its stuff bits; CRC delimiter .. IFS
    crc = 17 if s <= 16 else 21
    dynamic = 5 + 8 * s                        # ESI, DLC, data: dynamically stuffed
    data = dynamic + (dynamic - 1) // 4 + 4 + crc + math.ceil((4 + crc) / 4)  # stuff count, CRC, fixed stuff bits
    return nominal / bitrate_bps + data / data_bitrate_bps


@dataclass(frozen=True, slots=True)
class Frame:
    what: str
    data_bytes: int
    per_s: float       # how many a second


def cyclic_frames(profile: str, n_axes: int, rate_hz: float, heartbeat_hz: float, status_hz: float,
                  fd: bool) -> tuple[Frame, ...]:
    """The profile's cyclic frames for N axes at the control rate (the module docstring lists them)."""
    if profile == "cia402":
        return (Frame("SYNC", 0, rate_hz), Frame("TPDO1", 6, n_axes * rate_hz), Frame("RPDO1", 4, n_axes * rate_hz),
                Frame("heartbeat", 1, n_axes * CIA402_DRIVE_HEARTBEAT_HZ + CIA402_MASTER_HEARTBEAT_HZ))
    if profile == "odrive-cansimple":
        return (Frame("Get_Encoder_Estimates", 8, n_axes * rate_hz), Frame("Set_Input_Torque", 8, n_axes * rate_hz),
                Frame("heartbeat", 8, n_axes * heartbeat_hz))
    if profile == "bsm-hil":
        status = Frame("CtrlStatus+EmuStatus", 8, 2 * status_hz)
        if fd:
            return (Frame("Encoder", fd_dlc_bytes(3 * n_axes + 2), rate_hz),
                    Frame("Torque", fd_dlc_bytes(2 * n_axes + 4), rate_hz), status)
        groups = math.ceil(n_axes / 2)
        return Frame("Encoder", 8, groups * rate_hz), Frame("Torque", 8, groups * rate_hz), status
    raise ValueError(f"unknown bus profile {profile!r}")


@dataclass(frozen=True, slots=True)
class BusLoad:
    profile: str
    n_axes: int
    rate_hz: float
    bitrate_bps: float
    data_bitrate_bps: float | None
    load: float           # fraction of the bus' time, worst case
    cycle_s: float        # bus time of one control period's cyclic frames (heartbeats and status excluded)
    per_s_extra: float    # bus time a second of the frames not once a period (heartbeats, status)
    heartbeat_hz: float
    status_hz: float

    @property
    def fits(self) -> bool:
        return self.load <= MAX_LOAD

    def max_rate_hz(self) -> float:
        """The highest control rate at which this bus carries the cycle within MAX_LOAD."""
        return max(0.0, (MAX_LOAD - self.per_s_extra) / self.cycle_s)

    def axes_per_bus(self) -> int:
        """How many axes one such bus carries at this rate within MAX_LOAD (at least 1 if any)."""
        n = self.n_axes
        while n > 0 and compute(self.profile, n, self.rate_hz, self.bitrate_bps, self.data_bitrate_bps,
                                self.heartbeat_hz, self.status_hz).load > MAX_LOAD:
            n -= 1
        return n

    def refusal(self) -> str | None:
        """None if it fits, else the one line: the load and the ways out."""
        if self.fits:
            return None
        kind = "CAN FD" if self.data_bitrate_bps else "CAN"
        ways = [f"a lower controller.rate_hz (this bus carries it up to {self.max_rate_hz():.0f} Hz)"]
        per_bus = self.axes_per_bus()
        if self.n_axes > 1 and per_bus >= 1:
            ways.append(f"a second bus (several python-can buses, at most {per_bus} "
                        f"ax{'is' if per_bus == 1 else 'es'} each at {self.rate_hz:g} Hz)")
        fd_note = ""
        if self.profile in FD_PROFILES and not self.data_bitrate_bps:
            ways.append("CAN FD (bus.data_bitrate_bps)")
        elif self.profile not in FD_PROFILES:
            fd_note = f"; not CAN FD: {self.profile} is a classic CAN protocol"
        return (f"bus: {self.n_axes} {self.profile} axes at {self.rate_hz:g} Hz need "
                f"{self.load * self.bitrate_bps / 1e6:.3g} Mbit/s worst case, {self.load:.0%} of the "
                f"{self.bitrate_bps / 1e6:g} Mbit/s {kind} bus (at most {MAX_LOAD:.0%}); ways out: "
                + " or ".join(ways) + fd_note)


def compute(profile: str, n_axes: int, rate_hz: float, bitrate_bps: float = 1e6,
            data_bitrate_bps: float | None = None, heartbeat_hz: float = 10.0, status_hz: float = 100.0) -> BusLoad:
    """The worst-case load of the profile's cycle for N axes at `rate_hz` on one bus."""
    fd = bool(data_bitrate_bps) and profile in FD_PROFILES

    def seconds(f: Frame) -> float:
        if fd:
            return fd_seconds(f.data_bytes, bitrate_bps, data_bitrate_bps)  # type: ignore[arg-type]
        return classic_bits(f.data_bytes) / bitrate_bps

    frames = cyclic_frames(profile, n_axes, rate_hz, heartbeat_hz, status_hz, fd)
    every_period = {"SYNC", "TPDO1", "RPDO1", "Get_Encoder_Estimates", "Set_Input_Torque", "Encoder", "Torque"}
    cycle = sum(seconds(f) * f.per_s / rate_hz for f in frames if f.what in every_period)
    extra = sum(seconds(f) * f.per_s for f in frames if f.what not in every_period)
    return BusLoad(profile, n_axes, rate_hz, bitrate_bps, data_bitrate_bps if fd else None,
                   cycle * rate_hz + extra, cycle, extra, heartbeat_hz, status_hz)
