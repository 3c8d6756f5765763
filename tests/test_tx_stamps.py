"""The emulator's send slips (plant_emulator.world_clock.WorldClock.slip) and the kernel transmit stamps that time
them (plant_emulator.tx_stamps): a slip moves the world by its length both ways and is counted apart from the
pauses; a stamp is the monotonic instant a frame left its socket, the first one since a given instant."""

from __future__ import annotations

import socket
import sys
import time

import pytest

from plant_emulator.tx_stamps import tx_stamper
from plant_emulator.world_clock import WorldClock


def test_slips_move_the_world_and_are_counted_apart_from_pauses() -> None:
    c = WorldClock(100.0, 0.00025)
    assert c.world(101.0) == pytest.approx(1.0)
    c.slip(20e-6)
    c.slip(-5e-6)  # a frame on the bus early: the world steps on
    assert c.world(101.0) == pytest.approx(1.0 - 15e-6)
    c.pause(101.0, 0.002)
    r = c.report(102.0)
    assert r["send_slips"] == 2 and r["send_slipped_s"] == pytest.approx(15e-6)
    assert r["pauses"] == 1 and r["paused_s"] == pytest.approx(0.002) and len(r["pause_list"]) == 1
    assert r["real_time_factor"] == pytest.approx((2.0 - 0.002 - 15e-6) / 2.0)


class _Sender:
    """What tx_stamper reads of can_dbc.transport.fast_sender: the function, its socket."""

    def __init__(self, sock: socket.socket, dest: tuple[str, int]) -> None:
        self.socket, self.dest = sock, dest

    def __call__(self, data: bytes) -> None:
        self.socket.sendto(data, self.dest)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux software transmit timestamps")
def test_the_stamp_is_the_newest_sends_instant_on_the_monotonic_clock() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setblocking(False)
    try:
        send = _Sender(tx, rx.getsockname())
        sent_since = tx_stamper(send, time.time() - time.monotonic())
        assert sent_since is not None
        assert sent_since(0.0) is None  # nothing sent yet
        send(b"status")
        time.sleep(0.002)
        before = time.monotonic()
        send(b"sample")
        after = time.monotonic()
        t = sent_since(before)
        # the sample's stamp, the status frame's (2 ms older) dropped; the clocks' offset is read once: 1 ms
        assert t is not None and before - 1e-3 <= t <= after + 1e-3
        assert sent_since(0.0) is None  # both read: none left
        assert rx.recv(64) == b"status" and rx.recv(64) == b"sample"  # the datagrams themselves are unchanged
    finally:
        rx.close()
        tx.close()


def test_a_sender_without_a_socket_has_no_stamps() -> None:
    assert tx_stamper(lambda fid, data: None, 0.0) is None
    assert tx_stamper(object(), 0.0) is None
