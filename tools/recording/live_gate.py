"""The gate in front of the live view's Foxglove server (tools/recording/live.py): every viewer's TCP connection
passes here before it reaches foxglove-sdk's server on the writer process's 127.0.0.1, because that server has
no limits of its own that a hostile client cannot get round (measured, issue 23: 3000 idle connections gave the
writer 6005 threads and 9017 fds, and 15 MB or ESC-laden op strings reached the run's output verbatim).

- At most MAX_CLIENTS connections at once (the handshakes included); one more gets `HTTP 503` and is closed at
  once, without a thread.
- The HTTP upgrade request must arrive whole within HANDSHAKE_S and MAX_REQUEST bytes, else the connection is
  closed: an idle TCP connection holds a slot for HANDSHAKE_S at most.
- A viewer that stops reading for SEND_TIMEOUT_S is dropped (the send blocks no longer than that), so a stalled
  client frees its slot and its two threads.
- The subprotocol: the Foxglove WebSocket spec (and @foxglove/ws-protocol's FoxgloveClient) offer
  `foxglove.websocket.v1`; foxglove-sdk >= 0.x answers only to its new name `foxglove.sdk.v1` (HTTP 400
  otherwise) for the same protocol. The gate offers the SDK the name it knows and answers the client with
  the name it asked for.
- The SDK's log lines (a client's op string, an unknown channel it subscribes to) go through ClientLog:
  control characters escaped, each line capped at LOG_LINE_MAX characters, and at most LOG_BURST lines per
  LOG_WINDOW_S, the rest counted and reported in one line.

Nothing here is on the control path: it runs in the recorder's writer process (SCHED_OTHER)."""

from __future__ import annotations

import logging
import socket
import struct
import sys
import threading
import time
from typing import Any

MAX_CLIENTS = 16
HANDSHAKE_S = 5.0
SEND_TIMEOUT_S = 10.0
MAX_REQUEST = 16 * 1024
SPEC_SUBPROTOCOL, SDK_SUBPROTOCOL = "foxglove.websocket.v1", "foxglove.sdk.v1"
REFUSED = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n"
           b"Retry-After: 5\r\n\r\n")
LOG_LINE_MAX = 300
LOG_BURST, LOG_WINDOW_S = 20, 10.0


def clean(text: str, limit: int = LOG_LINE_MAX) -> str:
    """One printable line: control and format characters (ESC, BEL, CR, LF, bidi overrides) escaped as \\xNN or
    \\uNNNN, capped at `limit` characters with the original length said."""
    out = []
    for c in text[: limit + 1]:
        if c.isprintable():
            out.append(c)
        else:
            o = ord(c)
            out.append(f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}")
    s = "".join(out)
    if len(text) > limit or len(s) > limit:
        s = s[:limit] + f"... ({len(text)} characters)"
    return s


class ClientLog(logging.Handler):
    """The foxglove-sdk loggers' only handler in the writer process (they do not propagate): each record one clean
    line on stderr, at most LOG_BURST per LOG_WINDOW_S; the lines over that are counted and said in one line when
    the window ends (on the next record, or at close)."""

    def __init__(self, stream: Any = None, burst: int = LOG_BURST, window_s: float = LOG_WINDOW_S) -> None:
        super().__init__(logging.WARNING)
        self.stream = stream
        self.burst, self.window_s = burst, window_s
        self.window_end, self.shown, self.suppressed = 0.0, 0, 0

    def _write(self, line: str) -> None:
        stream = self.stream or sys.stderr
        try:
            stream.write(line + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass

    def _flush_window(self) -> None:
        if self.suppressed:
            self._write(f"live view: {self.suppressed} more log lines from viewers in {self.window_s:g} s not shown")
        self.suppressed = self.shown = 0

    def emit(self, record: logging.LogRecord) -> None:
        now = time.monotonic()
        with self.lock:
            if now >= self.window_end:
                self._flush_window()
                self.window_end = now + self.window_s
            if self.shown >= self.burst:
                self.suppressed += 1
                return
            self.shown += 1
            try:
                msg = record.getMessage()
            except Exception:  # noqa: BLE001 - a record whose arguments do not format
                msg = str(record.msg)
            self._write(f"live view: {record.levelname.lower()}: {clean(msg)}")

    def close(self) -> None:
        with self.lock:
            self._flush_window()
        super().close()


def install_client_log(stream: Any = None) -> ClientLog:
    """Route foxglove-sdk's logging (pyo3-log: loggers `foxglove.*`) through ClientLog only."""
    h = ClientLog(stream)
    lg = logging.getLogger("foxglove")
    for old in list(lg.handlers):
        lg.removeHandler(old)
    lg.addHandler(h)
    lg.setLevel(logging.WARNING)
    lg.propagate = False
    return h


def _rewrite_protocol(head: bytes, old: str, new: str) -> tuple[bytes, bool]:
    """The request or response head with the Sec-WebSocket-Protocol value `old` replaced by `new` (only when the
    offer has `old` and not `new`); (head, replaced)."""
    lines = head.split(b"\r\n")
    for i, line in enumerate(lines):
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol":
            offers = [v.strip() for v in value.decode("latin-1").split(",")]
            if old in offers and new not in offers:
                lines[i] = b"Sec-WebSocket-Protocol: " + new.encode()
                return b"\r\n".join(lines), True
            return head, False
    return head, False


def _read_head(sock: socket.socket, deadline: float) -> tuple[bytes, bytes] | None:
    """An HTTP head (up to and without the blank line) and what came after it, within the deadline and
    MAX_REQUEST bytes; None when it does not come whole in time."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0 or len(buf) > MAX_REQUEST:
            return None
        sock.settimeout(left)
        try:
            data = sock.recv(4096)
        except OSError:
            return None
        if not data:
            return None
        buf += data
    head, _, rest = buf.partition(b"\r\n\r\n")
    return head, rest


class Gate:
    """Connections in (`offer`), each admitted under the cap, handshaken within the deadline and pumped to the
    local Foxglove server; counts what it refused."""

    def __init__(self, local_port: int, max_clients: int = MAX_CLIENTS, handshake_s: float = HANDSHAKE_S,
                 send_timeout_s: float = SEND_TIMEOUT_S) -> None:
        self.local_port, self.max_clients = local_port, max_clients
        self.handshake_s, self.send_timeout_s = handshake_s, send_timeout_s
        self.lock = threading.Lock()
        self.active = 0
        self.refused = self.timed_out = self.served = 0

    def offer(self, conn: socket.socket) -> None:
        with self.lock:
            admit = self.active < self.max_clients
            if admit:
                self.active += 1
            else:
                self.refused += 1
        if not admit:
            try:
                conn.setblocking(False)
                conn.send(REFUSED)
            except OSError:
                pass
            conn.close()
            return
        try:
            threading.Thread(target=self._serve, args=(conn,), name="live-gate", daemon=True).start()
        except RuntimeError:  # no thread to be had: refused like one over the cap
            self._release()
            conn.close()

    def _release(self) -> None:
        with self.lock:
            self.active -= 1

    def _serve(self, outer: socket.socket) -> None:
        inner = None
        try:
            got = _read_head(outer, time.monotonic() + self.handshake_s)
            if got is None:
                with self.lock:
                    self.timed_out += 1
                return
            head, rest = got
            head, renamed = _rewrite_protocol(head, SPEC_SUBPROTOCOL, SDK_SUBPROTOCOL)
            inner = socket.create_connection(("127.0.0.1", self.local_port), timeout=self.handshake_s)
            inner.sendall(head + b"\r\n\r\n" + rest)
            answer = _read_head(inner, time.monotonic() + self.handshake_s)
            if answer is None:
                return
            rhead, rrest = answer
            if renamed:
                rhead, _ = _rewrite_protocol(rhead, SDK_SUBPROTOCOL, SPEC_SUBPROTOCOL)
            outer.settimeout(None)
            inner.settimeout(None)
            # a viewer that stops reading: its send blocks at most send_timeout_s, then it is dropped
            tv = struct.pack("ll", int(self.send_timeout_s), int(self.send_timeout_s % 1 * 1e6))
            outer.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)
            outer.sendall(rhead + b"\r\n\r\n" + rrest)
            with self.lock:
                self.served += 1
            back = threading.Thread(target=_pump, args=(inner, outer), name="live-pump", daemon=True)
            back.start()
            _pump(outer, inner)
            back.join()
        except OSError:
            pass
        finally:
            for s in (outer, inner):
                if s is not None:
                    s.close()
            self._release()


def _pump(src: socket.socket, dst: socket.socket) -> None:
    """src -> dst until either side ends; then both are shut down, which ends the other direction's pump."""
    try:
        while data := src.recv(1 << 16):
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
