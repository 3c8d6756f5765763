"""The live view (`bsm-hil run --live`, `bsm-hil record --live`) and the terminal status line, both inside the
recorder's WRITER process: it already formats every message of the run's topics, so streaming them costs one
more hand-over of bytes that exist anyway, and nothing on the control path (controller, emulator, the
recorder's receive process) imports, waits for or shares a CPU priority with any of it.

LiveSink is a McapSink that also logs every message it writes to a Foxglove WebSocket server (the
`foxglove-sdk` package, optional extra `live`): the same topics, the same JSON schemas and bytes, the same
log times as run.mcap, so docs/foxglove/bsm-hil-layout.json shows the live run and the recorded file alike.
The server has no authentication: it binds 127.0.0.1 unless told otherwise (docs/recording.md).

StatusLine writes one line, a few times a second, to the terminal the run was started from (its device path
is handed down by the launcher only when stdout is a TTY): time, controller state, the worst constraint
margin so far, wake-up lateness p99, encoder samples lost. No colour, no escape sequences: `\\r` and spaces.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from can_dbc import codec
from hil_contracts.telemetry import CTRL_FIELDS
from tools.recording.writer import McapSink

LIVE_MISSING = "--live needs the foxglove-sdk package: pip install 'bsm-hil[live]'"
LOOPBACK_WARNING = ("bsm-hil: warning: the live view listens on {host}, not loopback; the Foxglove WebSocket "
                    "protocol has no authentication: anyone who can reach {host}:{port} sees the run")


def live_missing() -> str | None:
    """None when foxglove-sdk can be imported, else the one-line reason --live is refused."""
    try:
        import foxglove  # noqa: F401
        from foxglove import Channel, start_server  # noqa: F401 - the PyPI 'foxglove' (a proxy tool) has neither
    except ImportError:
        return LIVE_MISSING
    return None


def resolve(host: str, port: int) -> tuple[Any, ...]:
    """The first address getaddrinfo gives for host:port (family, type, proto, canonname, sockaddr); OSError or
    ValueError with one line when the name is not one (a 300-character label: UnicodeError, 'label too long')."""
    import socket

    try:
        return socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError, ValueError) as e:  # UnicodeError is a ValueError: the IDNA codec
        raise ValueError(f"--host {host[:60]}{'...' if len(host) > 60 else ''}: not a host name or address "
                         f"({' '.join(str(e).split())[:80]})") from None


def is_loopback(host: str) -> bool:
    """The address `host` resolves to is a loopback one (127.1 is 127.0.0.1; localhost; ::1)."""
    import ipaddress

    try:
        addr = resolve(host, 0)[4][0]
        return ipaddress.ip_address(addr.split("%")[0]).is_loopback
    except (ValueError, OSError):
        return False


def port_problem(host: str, port: int) -> str | None:
    """Why the live view could not listen on host:port (checked before any process starts), else None."""
    import socket

    try:
        fam, _, _, _, addr = resolve(host, port)
    except ValueError as e:
        return str(e)
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            return f"--port {port}: cannot listen on {host}:{port} ({e.strerror or e})"
    return None


def _listen(host: str, port: int) -> Any:
    import socket

    fam, _, _, _, addr = resolve(host, port)
    tcp = socket.socket(fam, socket.SOCK_STREAM)
    tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    tcp.bind(addr)
    tcp.listen(64)
    return tcp


# --- the door: the live view's port in the host's network namespace ---------------------------------------
# `bsm-hil run` on udp-netns re-executes itself in a private network namespace, where the writer process's
# 127.0.0.1 is not the host's. So before that, `run` binds HOST:PORT itself and forks a small door process
# that stays in the host's namespace: it accepts each WebSocket connection and hands the connected socket
# (SCM_RIGHTS over a Unix socket, whose path is not namespaced) to the writer process, whose gate
# (tools/recording/live_gate.py: connection cap, handshake deadline) pumps it to its Foxglove server on the
# namespace's own loopback. Loopback traffic only, on both sides. The door dies with the `run` process that
# forked it (parent-death signal, and the parent checked after setting it: a parent gone before is seen), and
# the Unix socket's directory is removed as soon as the writer has connected, or when the door ends.
DOOR_ENV = "BSM_HIL_LIVE_DOOR"  # "UNIX_PATH HOST PORT", inherited by the launcher, the recorder and its writer


def open_door(host: str, port: int) -> str:
    """Bind host:port (OSError when it cannot; ValueError: not a host), fork the door process; returns the
    DOOR_ENV value."""
    import socket
    import tempfile

    tcp = _listen(host, port)
    port = tcp.getsockname()[1]
    tmp = tempfile.mkdtemp(prefix="bsm-hil-live-")
    path = str(Path(tmp) / "door.sock")
    unix = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    unix.bind(path)
    unix.listen(1)
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the door process
        code = 0
        try:
            import signal

            from hil_contracts.lifetime import die_with_parent

            signal.signal(signal.SIGTERM, _exit_on_signal)  # the parent's death: leave by the finally below
            die_with_parent()
            if os.getppid() != parent:  # it died before the kernel was asked: no signal will come
                raise SystemExit(0)
            _door(tcp, unix, tmp)
        except BaseException:  # noqa: BLE001 - never return into the CLI from a forked child
            code = 1
        finally:
            _remove(tmp)
            os._exit(code)
    tcp.close()
    unix.close()
    return f"{path} {host} {port}"


def _exit_on_signal(signum: int, frame: Any) -> None:  # noqa: ARG001
    raise SystemExit(0)


def _remove(tmp: str) -> None:
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)


def _door(tcp: Any, unix: Any, tmp: str) -> None:
    import signal
    import socket

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run's Ctrl-C is the launcher's; SIGTERM (its death) ends us
    writer, _ = unix.accept()  # the writer process of this run
    unix.close()
    _remove(tmp)  # connected: the path is needed no more
    while True:
        conn, _ = tcp.accept()
        try:
            socket.send_fds(writer, [b"c"], [conn.fileno()])
        except OSError:  # the writer is gone: the run is over
            return
        finally:
            conn.close()


class LiveServer:
    """The Foxglove WebSocket server of the writer process (foxglove.start_server) on its own 127.0.0.1 (any
    port), reached only through the gate (tools/recording/live_gate.py): from the door of DOOR_ENV when there is
    one, else from a listener on host:port in this process."""

    def __init__(self, host: str, port: int, name: str = "bsm-hil") -> None:
        import threading

        import foxglove

        from tools.recording.live_gate import Gate, install_client_log

        self._foxglove = foxglove
        self.log = install_client_log()  # before the server: every line it logs about a client is cleaned
        door = os.environ.get(DOOR_ENV, "").split()
        self.server = foxglove.start_server(name=name, host="127.0.0.1", port=0)
        port_ = self.server.port
        self.local_port = port_() if callable(port_) else port_
        self.gate = Gate(self.local_port)
        if len(door) == 3:
            self.host, self.port = door[1], int(door[2])
            threading.Thread(target=self._door_thread, args=(door[0],), name="live-door", daemon=True).start()
        else:
            self.listener = _listen(host, port)
            self.host, self.port = host, self.listener.getsockname()[1]
            threading.Thread(target=self._accept_thread, name="live-accept", daemon=True).start()

    def _accept_thread(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            self.gate.offer(conn)

    def _door_thread(self, path: str) -> None:
        """Connections handed over by the door, each to the gate."""
        import socket

        door = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        door.connect(path)
        while True:
            try:
                _, fds, _, _ = socket.recv_fds(door, 1, 4)
            except OSError:
                return
            if not fds:
                return
            for fd in fds:
                self.gate.offer(socket.socket(fileno=fd))

    def channel(self, topic: str, schema: dict[str, Any], metadata: dict[str, str] | None) -> Any:
        return self._foxglove.Channel(topic, schema=schema, metadata=dict(metadata or {}))

    def stop(self) -> None:
        if hasattr(self, "listener"):
            self.listener.close()
        self.server.stop()
        self.log.close()


class LiveSink(McapSink):
    """McapSink that also logs each message to the live server (same topic, schema, bytes and log time)."""

    def __init__(self, path: str | Path, library: str, live: LiveServer, **kw: Any) -> None:
        self.live = live
        self._live_log: dict[int, Any] = {}
        super().__init__(path, library, **kw)

    def channel(self, topic: str, schema: dict[str, Any], metadata: dict[str, str] | None = None) -> int:
        cid = super().channel(topic, schema, metadata)
        if cid not in self._live_log:
            self._live_log[cid] = self.live.channel(topic, schema, metadata).log
        return cid

    def write(self, channel_id: int, log_time: int, data: bytes, publish_time: int | None = None,
              sequence: int = 0) -> None:
        super().write(channel_id, log_time, data, publish_time, sequence)
        self._live_log[channel_id](data, log_time=log_time)

    def write_same(self, log_time: int, publish_time: int, messages: tuple[tuple[int, bytes, int], ...]) -> None:
        super().write_same(log_time, publish_time, messages)
        for channel_id, data, _ in messages:
            self._live_log[channel_id](data, log_time=log_time)


# --- the terminal status line --------------------------------------------------------------------------
_I = {name: CTRL_FIELDS.index(name) for name in ("t", "lateness_ns", "state", "sample_index", "q1", "q2", "qd1",
                                                  "qd2", "dq1_hat", "dq2_hat", "dqd1", "dqd2", "s1", "s2", "rx_age_s")}
_LATE_BINS_US = 1 << 14  # 1 µs bins up to 16 ms; later wakes count in the last bin


class StatusLine:
    """Cumulative figures from /ctrl/state, written to a terminal at most every `period_s`."""

    def __init__(self, tty: str, run_meta: dict[str, str] | None, period_s: float = 0.25) -> None:
        self.fd = os.open(tty, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
        self.period_s = period_s
        self.next = 0.0
        self.width = 0
        bounds = []
        try:
            kb1, kb2, ks = (json.loads(run_meta[k]) for k in ("kb1", "kb2", "ks")) if run_meta else (None,) * 3
            if kb1 and kb2 and ks:
                bounds = [(j, float(kb1[j]), float(kb2[j]), float(ks[j])) for j in (0, 1)]
        except (KeyError, ValueError, TypeError, IndexError):
            bounds = []
        self.bounds = bounds
        # on the world clock the tick starts when its sample arrives (wake-up lateness 0 by construction): the
        # figure there is the sample's age at the law's start, sample arrival -> law start (rx_age_s)
        self.world = bool(run_meta) and run_meta.get("clock") == "world"
        self.figure = "arrival->law p99" if self.world else "lateness p99"
        self.worst, self.worst_what = 0.0, ""
        self.hist = [0] * _LATE_BINS_US
        self.counted = 0
        self.ticks = 0
        self.t = 0.0
        self.state = "-"
        self.last_sample = None
        self.lost = 0

    def ctrl(self, vals: tuple) -> None:
        """One /ctrl/state row (CTRL_FIELDS order, without the kind and seq)."""
        i = _I
        self.ticks += 1
        self.t = vals[i["t"]]
        st = vals[i["state"]]
        self.state = codec.STATE_NAMES.get(int(st), str(st))
        if not self.world:
            self._count(int(vals[i["lateness_ns"]] // 1000))
        elif 0 <= (age := vals[i["rx_age_s"]]) < 1.0:  # a tick without a sample has none (-1, or inf)
            self._count(int(age * 1e6))
        si = vals[i["sample_index"]]
        if si >= 0:
            if self.last_sample is not None and si > self.last_sample + 1:
                self.lost += si - self.last_sample - 1
            if self.last_sample is None or si > self.last_sample:
                self.last_sample = si
        if st == codec.STATE_ENABLED and si >= 0:
            for j, kb1, kb2, ks in self.bounds:
                n = str(j + 1)
                for what, v, b in (("Δ1", vals[i["q" + n]] - vals[i["qd" + n]], kb1),
                                   ("Δ2", vals[i["dq" + n + "_hat"]] - vals[i["dqd" + n]], kb2),
                                   ("s", vals[i["s" + n]], ks)):
                    m = abs(v) / b
                    if m > self.worst and math.isfinite(m):
                        self.worst, self.worst_what = m, f"{what} joint {n}"

    def _count(self, us: int) -> None:
        self.hist[min(max(us, 0), _LATE_BINS_US - 1)] += 1
        self.counted += 1

    def p99_us(self) -> int:
        if not self.counted:
            return 0
        want, acc = 0.99 * self.counted, 0
        for us, n in enumerate(self.hist):
            acc += n
            if acc >= want:
                return us
        return _LATE_BINS_US - 1

    def line(self) -> str:
        margin = f"{self.worst:.2f} of its bound ({self.worst_what})" if self.worst_what else "-"
        return (f"t {self.t:6.1f} s  {self.state:<8}  worst margin {margin}  {self.figure} {self.p99_us()} µs  "
                f"encoder samples lost {self.lost}")

    def maybe_show(self) -> None:
        now = time.monotonic()
        if now >= self.next:
            self.next = now + self.period_s
            self._write(self.line())

    def _write(self, text: str) -> None:
        pad = max(0, self.width - len(text))
        self.width = len(text)
        try:
            os.write(self.fd, ("\r" + text + " " * pad).encode())
        except OSError:  # a full or vanished terminal: the status line is best effort
            pass

    def close(self) -> None:
        """Clear the line, so the launcher's summary starts on a clean one."""
        try:
            os.write(self.fd, ("\r" + " " * self.width + "\r").encode())
        except OSError:
            pass
        os.close(self.fd)
