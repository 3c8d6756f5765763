"""The fault-injection spec grammar, shared by the scenario loader, the launcher and the emulator.

Fault injection: seeded, on the emulator's encoder frames (bus side) and on the processes (launcher side).

A spec is `KIND[@AT][:key=value,...]`, AT in seconds (emulator kinds: after the plant started; process
kinds: after the launcher's Enable frame). Every injection is an event (the emulator's `event()`: emulator.json
events and the /events MCAP topic; the launcher's: injections.json and /events).

Emulator (encoder frames, 0x100):
  drop:rate=R[,ms=D]     drop each frame with probability R (seeded), for D ms (default: to the end)
  drop-burst@AT:n=N      drop N consecutive frames
  delay@AT:ms=D          hold every frame for D ms, then send them late (a delay spike)
  corrupt@AT:n=N         flip one random bit in N consecutive frames (the CRC catches it)
  replay@AT              send again a valid frame from 12 samples ago (only the counter catches it)
  duplicate@AT:n=N       send N consecutive frames twice
  stuck@AT:ms=D          freeze the counts at their value at AT for D ms (frames stay valid)
  noise@AT:ms=D,counts=C add seeded uniform noise of +-C counts for D ms
Emulator (received Torque frames, 0x110; realtime only: lockstep would wait forever for a dropped command):
  torque-drop@AT:n=N     discard N consecutive received torque frames (the drive sees a counter gap)
  torque-corrupt@AT:n=N  flip one random bit in N consecutive received torque frames (the CRC catches it)
  torque-replay@AT       process a valid torque frame from 12 frames ago again (only the counter catches it)
  torque-duplicate@AT:n=N process N consecutive torque frames twice (a counter repeat)
Emulator, cia402 profile (the emulated CiA 402 nodes; node = a node id of bus.node_ids, default the last):
  cia-emcy@AT:node=N,code=C      node N faults with error code C (EMCY, torque zero), default 0x2310
  cia-heartbeat-stop@AT:node=N   node N stops producing its heartbeat (it works on otherwise)
  cia-tpdo-short@AT:n=K,node=N   node N's next K TPDO1s go out one byte short (5 of 6)
  cia-rpdo-short@AT:n=K,node=N   node N receives its next K RPDO1s one byte short (3 of 4)
  cia-sdo-abort:index=I,sub=S,node=N   node N's SDO server aborts every access to I:S (from power-on)
Launcher (processes):
  kill-controller@AT, kill-emulator@AT, kill-recorder@AT   SIGKILL
  pause-controller@AT:ms=D                                 SIGSTOP for D ms, then SIGCONT (the controller alone)
  pause-emulator@AT:ms=D                                   the same to the emulator alone (a descheduled vCPU)
  pause-all@AT:ms=D                                        both at once (stands in for a host stall)
Launcher (bus, cia402 profile):
  second-master@AT:n=N     a second CANopen master sends N frames, 1 ms apart: NMT start-all, RPDO1 (enable
                           operation, zero torque) and an SDO write of 0x6040 (enable operation) in turn
Not injectable here: bus error frames and bus-off (udp_multicast and vcan have neither).
"""

from __future__ import annotations

from dataclasses import dataclass, field

ENCODER_KINDS = ("drop", "drop-burst", "delay", "corrupt", "replay", "duplicate", "stuck", "noise")
TORQUE_KINDS = ("torque-drop", "torque-corrupt", "torque-replay", "torque-duplicate")
CIA402_KINDS = ("cia-emcy", "cia-heartbeat-stop", "cia-tpdo-short", "cia-rpdo-short", "cia-sdo-abort")
EMULATOR_KINDS = ENCODER_KINDS + TORQUE_KINDS + CIA402_KINDS
PROCESS_KINDS = ("kill-controller", "kill-emulator", "kill-recorder", "pause-controller", "pause-emulator",
                 "pause-all", "second-master")
KEYS = {"drop": {"rate", "ms"}, "drop-burst": {"n"}, "delay": {"ms"}, "corrupt": {"n"}, "replay": set(),
        "duplicate": {"n"}, "stuck": {"ms"}, "noise": {"ms", "counts"}, "torque-drop": {"n"},
        "torque-corrupt": {"n"}, "torque-replay": set(), "torque-duplicate": {"n"}, "kill-controller": set(),
        "kill-emulator": set(), "kill-recorder": set(), "pause-controller": {"ms"}, "pause-emulator": {"ms"},
        "pause-all": {"ms"}, "cia-emcy": {"node", "code"}, "cia-heartbeat-stop": {"node"},
        "cia-tpdo-short": {"n", "node"}, "cia-rpdo-short": {"n", "node"}, "cia-sdo-abort": {"index", "sub", "node"},
        "second-master": {"n"}}


MAX_AT_S = 86_400.0      # no run is longer than a day (the launcher bounds --duration further)
MAX_VALUE = 1_000_000.0  # n frames, ms, counts: a million covers every sensible fault and bounds the state


class InjectionError(ValueError):
    """A malformed spec; str() is one line naming it."""


@dataclass
class Injection:
    kind: str
    at: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    text: str = ""

    @property
    def emulator(self) -> bool:
        return self.kind in EMULATOR_KINDS

    def get(self, key: str, default: float) -> float:
        return self.params.get(key, default)


def parse(spec: str) -> Injection:
    """One spec; InjectionError (one line, naming the spec) if it is malformed."""
    text = spec.strip()
    head, _, tail = text.partition(":")
    kind, _, at = head.partition("@")
    if kind not in KEYS:
        raise InjectionError(f"--inject {spec!r}: unknown kind {kind!r} (one of {', '.join(KEYS)})")
    try:
        at_s = float(at) if at else 0.0
        params = {}
        for kv in filter(None, tail.split(",")):
            k, eq, v = kv.partition("=")
            if not eq or k not in KEYS[kind]:
                raise InjectionError(f"--inject {spec!r}: {kind} takes {sorted(KEYS[kind]) or 'no keys'}, not {k!r}")
            if k in params:  # never "the last one wins": the spec says two things
                raise InjectionError(f"--inject {spec!r}: {k!r} given twice")
            params[k] = float(int(v, 16)) if v.strip().lower().startswith("0x") else float(v)  # codes, indices
    except ValueError as e:
        if isinstance(e, InjectionError):
            raise
        raise InjectionError(f"--inject {spec!r}: not a number ({e})") from None
    if not (0.0 <= at_s <= MAX_AT_S) or any(not (0.0 <= v <= MAX_VALUE) for v in params.values()):
        raise InjectionError(f"--inject {spec!r}: times and values must be finite, >= 0, the time at most "
                             f"{MAX_AT_S:g} s and each value at most {MAX_VALUE:g}")
    if kind == "drop" and not params.get("rate", 0.0) <= 1.0:
        raise InjectionError(f"--inject {spec!r}: rate must be in [0, 1]")
    return Injection(kind, at_s, params, text)
