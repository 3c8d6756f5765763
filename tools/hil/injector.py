"""Launcher-side fault injections: kill-*, pause-* (SIGSTOP/SIGCONT), second-master, on timers from the Enable."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

import can

from tools.hil.children import Child, send_raw


class ProcessInjector:
    """Launcher-side injections (kill-*, pause-controller) on timers from the Enable frame; each is an event
    (injections.json, and the /events topic through the telemetry socket when recording)."""

    def __init__(self, specs: list, children: dict[str, Child], telemetry: str | None,
                 bus: can.BusABC | None = None, node_ids: tuple[int, ...] = ()) -> None:
        from hil_contracts.telemetry import TelemetrySender

        self.specs, self.children = specs, children
        self.bus, self.node_ids = bus, node_ids
        self.tele = TelemetrySender(telemetry)
        self.events: list[tuple[float, str]] = []
        self.killed: set[str] = set()
        self.timers: list[threading.Timer] = []

    def event(self, text: str, t: float | None = None) -> None:
        self.events.append((time.time() if t is None else t, text))
        self.tele.event("launcher", text)

    def arm(self) -> None:
        for s in self.specs:
            t = threading.Timer(s.at, self._fire, (s,))
            t.daemon = True
            t.start()
            self.timers.append(t)

    def disarm(self) -> None:
        for t in self.timers:
            t.cancel()
        for t in self.timers:
            if t.is_alive() and t is not threading.current_thread():
                t.join(2.0)
        self.tele.close()

    def _fire(self, s) -> None:  # noqa: ANN001
        if s.kind == "second-master":
            return self._second_master(s)
        what, _, name = s.kind.partition("-")
        if name == "all":
            return self._pause([self.children.get("controller"), self.children.get("emulator")], s)
        c = self.children.get(name)
        if c is None or c.proc.poll() is not None:
            self.event(f"inject {s.kind}: {name} not running, skipped")
            return None
        if what == "kill":
            self.killed.add(name)
            t = time.time()  # taken before the signal: this thread may be scheduled late after it
            c.proc.send_signal(signal.SIGKILL)
            self.event(f"inject {s.kind}: SIGKILL to {name} pid {c.proc.pid}", t)
        else:
            self._pause([c], s)
        return None

    def _second_master(self, s) -> None:  # noqa: ANN001
        from tools.hil.cia402_frames import second_master

        if self.bus is None or not self.node_ids:
            self.event(f"inject {s.kind}: needs the cia402 profile's bus, skipped")
            return
        t, n = time.time(), int(s.get("n", 4))
        self.event(second_master(self.bus, self.node_ids, n, send_raw), t)

    def _pause(self, procs: list, s) -> None:  # noqa: ANN001
        """SIGSTOP to each (back to back: microseconds apart), D ms, SIGCONT to each."""
        procs = [c for c in procs if c is not None and c.proc.poll() is None]
        ms = s.get("ms", 50.0)
        t = time.time()
        with _briefly_fifo(len(procs) > 1):  # both at once: no other job's task between the two signals
            sent = []
            for c in procs:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGSTOP)
                sent.append(time.monotonic())
        names = " and ".join(f"{c.name} pid {c.proc.pid}" for c in procs)
        apart = f" (sent {1e3 * (sent[-1] - sent[0]):.3f} ms apart)" if len(sent) > 1 else ""
        self.event(f"inject {s.kind}: SIGSTOP to {names} for {ms:g} ms{apart}", t)
        time.sleep(ms / 1e3)
        with _briefly_fifo(len(procs) > 1):
            for c in procs:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGCONT)
        self.event(f"inject {s.kind}: SIGCONT to {' and '.join(c.name for c in procs)}")


@contextlib.contextmanager
def _briefly_fifo(on: bool):  # noqa: ANN202 - a context manager
    """This thread at SCHED_FIFO 90 for a few system calls (pause-all: the two SIGSTOPs back to back, not a
    time slice of another job apart; on a loaded host they landed 2.7 ms apart and the drives, awake, saw the
    SYNC stop). Where not permitted, as before."""
    old = None
    if on and hasattr(os, "sched_setscheduler"):
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
        except OSError:
            old = None
    try:
        yield
    finally:
        if old is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old[0], old[1])

