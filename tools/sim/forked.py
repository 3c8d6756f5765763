"""One function call in a forked child, its value back through a pipe: `bsm-hil sim` runs its two laws (and then
draws its figures) on the two cores side by side this way.

Why fork and not a pool: the child starts as a copy of the parent, with the compiled core, numpy and the parsed
scenario already imported and built (a few ms), where a spawned worker would import them again (~0.3 s) and a
pool would keep processes that one command uses once. Where fork is unavailable or there is one CPU, the call
runs in the caller (`run_here`), so the outputs never depend on the machine: the same function, the same
arguments, the same result.

Why os.fork and not multiprocessing.Process: a child may fork children of its own (the figure drawer, once
matplotlib is imported, forks a second drawer that inherits the import), which multiprocessing refuses a
daemonic process, and a non-daemonic one would be joined at the parent's exit. A child that outlives a parent
killed without stop() reads EOF on its pipe and exits, or fails to send and exits.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any


def cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def parallel_ok() -> bool:
    """Two CPUs for this process and the fork start method."""
    return cpus() >= 2 and "fork" in mp.get_all_start_methods()


class _Child:
    """A forked process running target(*args), with the subset of multiprocessing.Process the callers use
    (is_alive, join, kill, exitcode). `close`: the parent's ends of pipes, closed in the child."""

    def __init__(self, target: Callable[..., Any], args: tuple, close: tuple = ()) -> None:  # noqa: D107
        for stream in (sys.stdout, sys.stderr):  # or the child would write the parent's buffered text again
            stream.flush()
        self.exitcode: int | None = None
        parent, main = os.getpid(), threading.current_thread() is threading.main_thread()
        self.pid = os.fork()
        if self.pid == 0:
            code = 1
            try:
                if main:  # the kernel's signal follows the forking thread's end: only the main thread's
                    _die_with(parent)
                for c in close:
                    c.close()
                target(*args)
                code = 0
            finally:
                for stream in (sys.stdout, sys.stderr):
                    stream.flush()
                os._exit(code)  # never the parent's atexit handlers, nor its finally blocks

    def _wait(self, flags: int) -> None:
        if self.exitcode is None:
            pid, status = os.waitpid(self.pid, flags)
            if pid:
                self.exitcode = os.waitstatus_to_exitcode(status)

    def is_alive(self) -> bool:
        self._wait(os.WNOHANG)
        return self.exitcode is None

    def join(self) -> None:
        self._wait(0)

    def kill(self) -> None:
        if self.is_alive():
            os.kill(self.pid, signal.SIGKILL)


def _die_with(parent: int) -> None:
    """Linux: SIGKILL for this child when its parent ends. Why: the figure drawer forks a drawer of its own, and
    stop() (Ctrl-C, an error) kills the first with SIGKILL, which no handler of its could pass on: without this
    the second would outlive the command and write its figures after it. Elsewhere, nothing."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent ended before the call
        os._exit(1)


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
        self.conn, w = mp.Pipe(duplex=False)
        self.proc = _Child(_child, (w, fn, args), close=(self.conn,))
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


def _warm_child(conn: Any, modules: tuple[str, ...], warm: Callable[[], object] | None) -> None:
    import importlib

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for m in modules:
            importlib.import_module(m)
        if warm is not None:
            warm()
    except Exception:  # noqa: BLE001, S110 - a head start only: the call does the work again and says what failed
        pass
    try:
        fn, args = conn.recv()
    except EOFError:
        return  # the parent stopped without a call
    _child(conn, fn, args)


class Prewarmed(Forked):
    """A forked child that imports `modules` now, beside the caller's work, and runs one call later (`call`): a
    sweep's margins.png is drawn at the end, but matplotlib's ~0.9 s import is paid while the workers run, on
    CPU the parent would leave idle between rows; `warm()` then runs there too (bsm-hil sim: a first figure
    drawn, so that the fonts are loaded before the series arrive). Without fork (or `run_here`) `call` runs in
    the caller."""

    def __init__(self, modules: tuple[str, ...], run_here: bool = False,  # noqa: D107
                 warm: Callable[[], object] | None = None) -> None:
        self.proc = None
        if run_here or "fork" not in mp.get_all_start_methods():
            return
        self.conn, child = mp.Pipe(duplex=True)
        self.proc = _Child(_warm_child, (child, modules, warm), close=(self.conn,))
        child.close()

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        self.send(fn, *args)
        return self.result()

    def send(self, fn: Callable[..., Any], *args: Any) -> None:
        """Start the call in the child and return at once; `result()` waits for it."""
        if self.proc is None:
            self._here = (fn, args)
        else:
            self.conn.send((fn, args))
