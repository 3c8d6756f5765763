"""The receivers' rolling-counter window: one implementation for the firmware (encoder frames) and the
emulator (torque frames).

A frame 1..MAX_COUNTER_GAP (8) ahead of the last accepted one is taken (a gap of `step - 1` frames lost); a
repeat or a jump > 8 is rejected (a replay). With `resync_run` > 0, that many consecutive in-sequence frames,
all out of the old window, restart the count after a long outage (verdict RESYNC; the gap is unknown and is
reported as one wrap, 256). The first frame ever is accepted with step `counter + 1` (index from zero).
"""

from __future__ import annotations

from typing import Final

from can_dbc.codec import MAX_COUNTER_GAP

ACCEPT: Final = 0
REPEAT: Final = 1
OUT_OF_WINDOW: Final = 2
RESYNC: Final = 3
_MAX_GAP: Final = int(MAX_COUNTER_GAP)


class CounterWindow:
    """Compiled with the core (mypyc: firmware_py.core.implementation): one check per received sample or torque
    frame, so the modular step is computed inline (codec.classify_counter's arithmetic, without its enum)."""

    def __init__(self, resync_run: int = 0) -> None:
        self.last = -1            # last accepted u8 counter (-1: none yet)
        self.resync_run = resync_run
        self._run_counter = -1
        self._run = 0

    def check(self, counter: int) -> tuple[int, int]:
        """(verdict, step) of a received counter; on ACCEPT / RESYNC the window moves to it."""
        if self.last < 0:
            step = counter + 1
        else:
            step = (counter - self.last) & 0xFF  # codec.counter_gap: 1 in sequence, 0 a repeat
            if step == 0:
                return REPEAT, 0
            if step > _MAX_GAP:
                if self.resync_run <= 0:
                    return OUT_OF_WINDOW, 0
                in_run = self._run_counter >= 0 and counter == (self._run_counter + 1) & 0xFF
                self._run = self._run + 1 if in_run else 1
                self._run_counter = counter
                if self._run < self.resync_run:
                    return OUT_OF_WINDOW, 0
                self._accept(counter)
                return RESYNC, 256
        self._accept(counter)
        return ACCEPT, step

    def _accept(self, counter: int) -> None:
        self.last = counter
        self._run_counter, self._run = -1, 0
