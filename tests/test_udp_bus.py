"""The udp-netns bus: the kernel filter for every id form msgpack writes, no echo of a process' own frames (the
`udp_netns` python-can interface a foreign client joins), and foreign datagrams counted, never raised.

The filter tests run in the host namespace on loopback unicast (127.0.0.1: the filter sees a UDP datagram the same
way, multicast or not); the bus tests run inside a private network namespace of their own (tools.hil.netns)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from can_dbc import udp_filter

ROOT = Path(__file__).resolve().parents[1]


def _frame(fid: int, ext: bool = False) -> bytes:
    return pack_message(can.Message(timestamp=1.8e9, arbitration_id=fid, is_extended_id=ext, data=b"\x01\x02"))


def _through(prog: list[bytes], datagrams: list[bytes], sender: socket.socket | None = None) -> list[bytes]:
    """Send each datagram to a loopback socket carrying the filter; what reached it, in order."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = sender or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        assert udp_filter.attach(rx, prog)
        for d in datagrams:
            tx.sendto(d, rx.getsockname())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as marker:  # (a port the echo filter keeps)
            marker.sendto(b"end", rx.getsockname())
        rx.settimeout(2.0)
        got = []
        while (d := rx.recv(4096)) != b"end":
            got.append(d)
        return got
    finally:
        rx.close()
        if sender is None:
            tx.close()


# ids in each of msgpack's forms: positive fixint (< 0x80), 0xcc u8, 0xcd u16, 0xce u32 (extended only)
FORMS = {"fixint": (0x00, 0x05, 0x7F), "0xcc": (0x80, 0x81, 0xFF), "0xcd": (0x100, 0x701, 0x7FF)}
EXT_FORMS = {"0xcd": (0x100, 0xFFFF), "0xce": (0x10000, 0x1234567, 0x1FFFFFFF)}


@pytest.mark.unit
def test_the_id_filter_drops_listed_ids_in_every_msgpack_form_and_nothing_else():
    for form, ids in FORMS.items():  # the layout the filter decodes: id at payload offset 35
        for fid in ids:
            b = _frame(fid)[35]
            assert (b == fid) if form == "fixint" else (b == int(form, 16)), (form, hex(fid))
    for fid in EXT_FORMS["0xce"]:
        assert _frame(fid, True)[35] == 0xCE
    drop = (0x05, 0x80, 0xFF, 0x100, 0x7FF)
    drop_ext = (0xFFFF, 0x1234567)
    sent = [(f, False) for ids in FORMS.values() for f in ids] + [(f, True) for ids in EXT_FORMS.values() for f in ids]
    sent += [(f, True) for f in drop]           # an extended frame with a listed standard number: kept
    sent += [(0x1234567 & 0x7FF, False)]
    got = _through(udp_filter.program(drop, drop_extended=drop_ext), [_frame(f, e) for f, e in sent])
    expect = [_frame(f, e) for f, e in sent if not ((f in drop and not e) or (f in drop_ext and e))]
    assert got == expect
    assert len(sent) - len(got) == len(drop) + len(drop_ext)


@pytest.mark.unit
def test_the_filter_fails_open_on_what_is_not_a_frame_of_that_layout():
    odd = [b"", b"\x8b", os.urandom(13), os.urandom(13), bytes(64), _frame(0x80)[:36], b"\x8b" + bytes(60)]
    assert _through(udp_filter.program((0x80,)), odd) == odd


@pytest.mark.unit
def test_the_echo_filter_drops_exactly_the_datagrams_of_one_source_port():
    mine = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mine.bind(("127.0.0.1", 0))
        prog = udp_filter.program((0x080,), own_port=mine.getsockname()[1])
        assert _through(prog, [_frame(0x701), b"junk"], sender=mine) == []
        assert _through(prog, [_frame(0x701), _frame(0x080), b"junk"], sender=other) == [_frame(0x701), b"junk"]
    finally:
        mine.close()
        other.close()


# --- the bus itself, in a private namespace -----------------------------------------------------------------
def netns_python(code: str, timeout: float = 60.0) -> dict:
    """Run `code` with python inside a fresh private network namespace; the JSON it prints last."""
    from tools.hil.netns import HOST_NETNS_ENV, current_netns, probe, unshare_command

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    env = dict(os.environ, **{HOST_NETNS_ENV: current_netns()})
    r = subprocess.run([*unshare_command(), sys.executable, "-m", "tools.hil.netns", sys.executable, "-c",
                        textwrap.dedent(code)], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


BUS_SCRIPT = """
import json, os, socket, can
from can.interfaces.udp_multicast.utils import pack_message
from can_dbc.transport import fast_receiver

G = "239.74.163.2"
a = can.Bus(interface="udp_netns", channel=G)            # by name, as a foreign python-can program opens it
b = can.Bus(interface="udp_netns", channel=G)
plain = can.Bus(interface="udp_multicast", channel=G)    # python-can's own: echoes, and raises on garbage
own = can.Bus(interface="udp_netns", channel=G, receive_own_messages=True)
fast_b = fast_receiver(b)
raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
garbage = [os.urandom(13), os.urandom(13), os.urandom(200), b"\\x93\\x01\\x02\\x03",
           pack_message(can.Message(arbitration_id=0x123, data=b"x"))[:-3],
           b"\\x81\\xaearbitration_id\\xa3abc"]

def ids(recv, n_max=50):
    out = []
    while (m := recv(0.2)) is not None and len(out) < n_max:
        out.append(m.arbitration_id)
    return out

a.send(can.Message(arbitration_id=0x201, data=b"\\x0f\\x00", is_extended_id=False))
for g in garbage:
    raw.sendto(g, (G, 43113))
a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
plain.send(can.Message(arbitration_id=0x202, data=b"\\x01", is_extended_id=False))
print(json.dumps({"a": ids(a.recv), "b_fast": ids(fast_b), "own": ids(own.recv),
                  "malformed": [a.malformed, b.malformed, own.malformed]}))
for bus in (a, b, plain, own):
    bus.shutdown()
"""


@pytest.mark.integration
def test_udp_netns_bus_has_no_echo_and_counts_foreign_datagrams():
    """`can.Bus(interface="udp_netns")` (the registered interface): a bus does not receive its own frames; another
    bus and a plain udp_multicast program do (wire-compatible); receive_own_messages=True keeps the echo; random
    bytes, msgpack of another shape and a cut frame are counted and skipped, by python-can's recv and the
    processes' fast reader alike."""
    r = netns_python(BUS_SCRIPT)
    assert r["a"] == [0x202]                      # not its own 0x201 / 0x080; the plain client's frame
    assert r["b_fast"] == [0x201, 0x080, 0x202]   # everything from others, garbage skipped
    assert r["own"] == [0x201, 0x080, 0x202]
    assert r["malformed"] == [6, 6, 6]


@pytest.mark.unit
def test_udp_netns_interface_refuses_the_host_namespace():
    with pytest.raises(can.CanInitializationError, match="private network namespace"):
        can.Bus(interface="udp_netns", channel="239.74.163.2")


GARBAGE_RUN = """
import json, os, random, socket, subprocess, sys, time
import msgpack
cfg, out = sys.argv[1], sys.argv[2]
run = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--no-fail", "--config", cfg, "--bus", "udp-netns",
                        "--duration", "5", "--out", out, "--no-plots", "--quiet"],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
rnd = random.Random(23)
kinds = [lambda: rnd.randbytes(rnd.randrange(1, 300)),                                 # random bytes
         lambda: msgpack.packb([1, 2, 3]),                                            # msgpack, not a map
         lambda: msgpack.packb({"arbitration_id": "0x110", "data": 7}),              # a map of the wrong types
         lambda: msgpack.packb({"timestamp": 1.0, "arbitration_id": 0x110, "is_extended_id": False,
                                "data": b"\\0" * 99, "is_remote_frame": False, "is_error_frame": False}),
         lambda: msgpack.packb({"timestamp": 1.0, "arbitration_id": 0x900, "is_extended_id": False, "data": b"",
                                "is_remote_frame": False, "is_error_frame": False})]   # a standard id > 0x7FF
tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
import can
from can_dbc import codec
# both processes are up once the emulator's samples answer the controller: an encoder frame (bsm-hil) or a TPDO1
# (cia402: after the controller's NMT start and SYNC); a fixed sleep after the recorder's start raced a loaded host
sniff = can.Bus(interface="udp_netns", channel="239.74.163.2")
deadline = time.monotonic() + 60
while time.monotonic() < deadline:
    m = sniff.recv(0.1)
    if m is not None and m.arbitration_id in (codec.ENCODER_ID, 0x182, 0x183):
        break
sniff.shutdown()
time.sleep(0.2)
t_sent = time.time()
sent = 0
for i in range(150):
    for _ in range(2 if i % 3 == 0 else 1):  # every third: two 13-byte datagrams back to back
        tx.sendto(rnd.randbytes(13) if i % 3 == 0 else kinds[i % len(kinds)](), ("239.74.163.2", 43113))
        sent += 1
    time.sleep(0.005)
o, e = run.communicate(timeout=120)
print(json.dumps({"rc": run.returncode, "sent": sent, "stderr": e[-2000:], "t_sent": t_sent}))
"""


@pytest.mark.integration
@pytest.mark.parametrize("config", ["digital-1k.yaml", "cia402-two-axis.yaml"])
def test_foreign_datagrams_on_the_bus_are_counted_by_the_real_processes_which_keep_running(tmp_path, config):
    """issue 23 item 1: random bytes, msgpack of the wrong shape and back-to-back 13-byte datagrams sent to the
    group during a `bsm-hil run` (in a private namespace of the test's own): the controller and the emulator run
    to the end (exit 0, no traceback) and each counts every foreign datagram as malformed (controller.json and
    emulator.json `bus_rx`)."""
    script = tmp_path / "garbage.py"
    script.write_text(GARBAGE_RUN)
    from tools.hil.netns import HOST_NETNS_ENV, current_netns, probe, unshare_command

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    env = dict(os.environ, **{HOST_NETNS_ENV: current_netns()})
    out = tmp_path / "run"
    p = subprocess.run([*unshare_command(), sys.executable, "-m", "tools.hil.netns", sys.executable, str(script),
                        str(ROOT / "config" / config), str(out)], capture_output=True, text=True, timeout=180,
                       cwd=ROOT, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["rc"] == 0 and "Traceback" not in r["stderr"], r["stderr"]
    ctl = json.loads((out / "controller" / "controller.json").read_text())
    emu = json.loads((out / "emulator" / "emulator.json").read_text())
    assert emu["completed"] and ctl["final_state"] != "FAULT" or ctl["fault_bits"], ctl["fault_bits"]
    assert ctl["bus_rx"]["malformed"] == r["sent"] == emu["bus_rx"]["malformed"], (ctl["bus_rx"], emu["bus_rx"])
    assert ctl["bus_rx"]["own_frames_dropped_in_kernel"] and emu["bus_rx"]["own_frames_dropped_in_kernel"]


@pytest.mark.integration
def test_netns_run_by_hand_makes_a_private_namespace_for_ones_own_client():
    """`python -m tools.hil.netns CMD` from the host namespace (docs/deploy.md: the emulator and one's own
    python-can client side by side): CMD runs in a fresh namespace the bus accepts, never in the host's."""
    from tools.hil.netns import current_netns, probe

    ok, why = probe()
    if not ok:
        pytest.skip(f"no private network namespace here: {why}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BSM_HIL_")}
    r = subprocess.run([sys.executable, "-m", "tools.hil.netns", sys.executable, "-c",
                        "import os; from can_dbc.transport import in_private_netns; "
                        "print(in_private_netns(), os.readlink('/proc/self/ns/net'))"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    private, ns = r.stdout.split()
    assert private == "True" and ns != current_netns()


@pytest.mark.unit
def test_fast_sender_writes_python_cans_own_datagram_from_the_bus_socket():
    """can_dbc.transport.fast_sender (the emulator's send): the datagram is byte for byte what python-can's
    udp_multicast packs for the same frame, from the bus' own source port (so the echo filter still drops it at
    home); a bus without that socket gets the plain bus.send. Loopback unicast only."""
    import socket
    import types

    from can_dbc.transport import fast_sender

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        tx.bind(("127.0.0.1", 0))
        send = fast_sender(types.SimpleNamespace(_tx=tx, _dest=rx.getsockname()), timeout=0.0005)
        for fid, data in ((0x182, bytes(range(6))), (0x7FF, b""), (0x00E, b"\xff" * 8)):
            send(fid, data)
            got, src = rx.recvfrom(4096)
            assert got == pack_message(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            assert src[1] == tx.getsockname()[1]
        with pytest.raises(can.CanError):
            send(0x100, bytes(9))
        send.socket.close()
    finally:
        rx.close()
        tx.close()
    sent = []
    plain = fast_sender(types.SimpleNamespace(send=lambda m, timeout: sent.append((m.arbitration_id, timeout))), 0.1)
    plain(0x123, b"x")
    assert sent == [(0x123, 0.1)]


SEND_ONLY_SCRIPT = """
import json, os, time, can
from can_dbc.transport import send_only

G = "239.74.163.2"
talker = can.Bus(interface="udp_netns", channel=G)
member = can.Bus(interface="udp_netns", channel=G)
launcher = can.Bus(interface="udp_netns", channel=G)
send_only(launcher)

def queued(bus):
    ino = os.fstat(bus._multicast._socket.fileno()).st_ino
    for line in open("/proc/net/udp").read().splitlines()[1:]:
        f = line.split()
        if int(f[9]) == ino:
            return int(f[4].split(":")[1], 16)
    raise LookupError(ino)

for i in range(50):
    talker.send(can.Message(arbitration_id=0x100 + i, data=b"12345678", is_extended_id=False))
time.sleep(0.1)
got = 0
while member.recv(0.05) is not None:
    got += 1
out = {"launcher_queued": queued(launcher), "member_got": got}
launcher.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
m = member.recv(0.5)
out["launcher_heard"] = m.arbitration_id if m is not None else None
print(json.dumps(out))
for bus in (talker, member, launcher):
    bus.shutdown()
"""


@pytest.mark.integration
def test_a_send_only_bus_queues_nothing_of_the_others_frames_and_still_sends():
    """send_only (the launcher's bus): the kernel queues none of the group's datagrams for it (leaving the group is
    not enough on Linux: IP_MULTICAST_ALL), while a member hears all of them and hears what it sends."""
    r = netns_python(SEND_ONLY_SCRIPT)
    assert r["member_got"] == 50
    assert r["launcher_queued"] == 0
    assert r["launcher_heard"] == 0x7FF
