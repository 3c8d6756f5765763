"""The modules of the compiled core (mypyc), by import name: the one list setup.py builds from.

Data only: which build a process actually runs (and whether it is stale) is asked of the file system, which
the pure core never touches, so that lives in tools/core_build.py.
"""

from __future__ import annotations

# the modules setup.py compiles, by import name (the one list). Not the bus codec: compiled, it would refuse
# numpy integers that its callers may pass (a compiled `int` parameter takes exactly int); only its torque
# LSB arithmetic (can_dbc.lsb), which the codec calls with a float it converted itself.
COMPILED_MODULES = (
    "firmware_py.core.numeric",  # finite(): math.isfinite is not a mypyc primitive
    "firmware_py.core.dynamics",
    "firmware_py.core.reference",
    "firmware_py.core.observer",
    "firmware_py.core.predictor",
    "firmware_py.core.plausibility",
    "firmware_py.core.controller",
    "plant_emulator.plant",
    "plant_emulator.sensors",
    "plant_emulator.emulator",
    "tools.sim.simulator",
    "can_dbc.lsb",  # the bus torque LSB, called twice a tick by the simulator's loop
    # the realtime emulator's per-frame work (issue 22 item 6): the ODrive axis (two frames a period, its watchdog on
    # every wake-up), the world clock (asked several times a frame), the loop itself, and every two-link drive
    # profile with what it counts into (drive_host): the frames each profile classifies and answers, its watchdogs
    # on every wake-up. Tests set a CiA 402 node's seams (controlwords_ignored, master_watch) instead of replacing
    # its methods, which a compiled class refuses. The process (plant_emulator.process) stays interpreted: tests
    # replace its send
    "plant_emulator.odrive_axis",
    "plant_emulator.world_clock",
    "plant_emulator.realtime",
    "plant_emulator.drive_host",
    "plant_emulator.drive_profiles",
    "plant_emulator.odrive_drive",
    "plant_emulator.cia402_node",
    "plant_emulator.cia402_drive",
    # the firmware's tick (the state machine, the checks, the tick record): not part of the pure core (it reads
    # the clock), compiled beside it so that the realtime path around the law is C too (issue 25 item 1)
    "firmware_py.runtime",
    "firmware_py.loops",         # its tick sources (the wait, the world clock's bookkeeping)
    "firmware_py.bus_io",        # the bsm-hil profile's drive IO (frame classification, counters, sends)
    # the two drive profiles' IO (issue 22 item 6): interpreted, each half of the controller's CPU was the interpreter
    # running their frame handling, SYNC cycle and sends
    "firmware_py.profiles",      # ODrive CAN Simple
    "firmware_py.cia402_drives",  # CiA 402: start-up, supervision, shut-down (the base of the cycle's class)
    "firmware_py.cia402_io",     # CiA 402: the SYNC cycle, TPDO1 pairs, RPDO1
    "can_dbc.counter_window",    # the rolling-counter check of every sample and torque frame
    "can_dbc.udp_wire",          # python-can's udp datagram parsed and written without msgpack's map
    "can_dbc.frame_fast",        # the CRC, the torque frame and the encoder frame (can_dbc.codec calls them too)
)
