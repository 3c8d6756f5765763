"""One function call in a forked child, its value back through a pipe: `bsm-hil sim` runs its two laws (and then
draws its figures) on the two cores side by side this way.

Why fork and not a pool: the child starts as a copy of the parent, with the compiled core, numpy and the parsed
scenario already imported and built (a few ms), where a spawned worker would import them again (~0.3 s) and a
pool would keep processes that one command uses once. Where fork is unavailable or there is one CPU, the call
runs in the caller (`run_here`), so the outputs never depend on the machine: the same function, the same
arguments, the same result.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from typing import Any


def parallel_ok() -> bool:
    """Two CPUs for this process and the fork start method."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return cpus >= 2 and "fork" in mp.get_all_start_methods()


def _child(conn: Any, fn: Callable[..., Any], args: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the child
    try:
        value = (True, fn(*args))
    except BaseException as e:  # noqa: BLE001 - the parent re-raises it, with the child's message
        value = (False, e)
    try:
        conn.send(value)
    except Exception as e:  # noqa: BLE001 - an unpicklable value or error: say what it was
        conn.send((False, RuntimeError(f"{type(e).__name__}: {e}")))
    conn.close()


class Forked:
    """`fn(*args)` in a forked child from now on; `result()` waits for its value or raises its error."""

    def __init__(self, fn: Callable[..., Any], *args: Any, run_here: bool = False) -> None:
        self.proc = None
        if run_here:
            self._here = (fn, args)
            return
        ctx = mp.get_context("fork")
        self.conn, w = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_child, args=(w, fn, args), daemon=True)
        self.proc.start()
        w.close()

    def result(self) -> Any:
        if self.proc is None:
            fn, args = self._here
            return fn(*args)
        try:
            ok, value = self.conn.recv()
        except EOFError:
            self.proc.join()
            raise RuntimeError(f"the forked worker died (exit code {self.proc.exitcode})") from None
        finally:
            self.conn.close()
        self.proc.join()
        if not ok:
            raise value
        return value

    def stop(self) -> None:
        """Kill the child if it still runs (the parent stopped early: Ctrl-C, an error)."""
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def _warm_child(conn: Any, modules: tuple[str, ...]) -> None:
    import importlib

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError:
            pass  # the call will say so (plotting_missing)
    try:
        fn, args = conn.recv()
    except EOFError:
        return  # the parent stopped without a call
    _child(conn, fn, args)


class Prewarmed(Forked):
    """A forked child that imports `modules` now, beside the caller's work, and runs one call later (`call`): a
    sweep's margins.png is drawn at the end, but matplotlib's ~0.9 s import is paid while the workers run, on
    CPU the parent would leave idle between rows. Without fork (or `run_here`) `call` runs in the caller."""

    def __init__(self, modules: tuple[str, ...], run_here: bool = False) -> None:  # noqa: D107
        self.proc = None
        if run_here or "fork" not in mp.get_all_start_methods():
            return
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_warm_child, args=(child, modules), daemon=True)
        self.proc.start()
        child.close()

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        if self.proc is None:
            return fn(*args)
        self.conn.send((fn, args))
        return self.result()
