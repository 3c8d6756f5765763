"""The launcher enters its private network namespace in place (root: unshare(CLONE_NEWNET)), set up as the
re-exec through `python -m tools.hil.netns` sets it up, and leaves the process untouched where it cannot."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from can_dbc.netns_id import HOST_NETNS_ENV, NETNS_ENV
from tests.helpers import ROOT

CHILD = r"""
import json, os, subprocess, sys, threading
from can_dbc.netns_id import current_netns, in_private_netns
from tools.hil.netns import enter_private_netns
host = current_netns()
if sys.argv[1] == "thread":  # another thread: a namespace is per thread, so nothing may change
    ev = threading.Event()
    threading.Thread(target=ev.wait, daemon=True).start()
    done = enter_private_netns()
    ev.set()
else:
    done = enter_private_netns()
routes = subprocess.run(["ip", "route", "show", "table", "all"], capture_output=True, text=True).stdout
lo = subprocess.run(["ip", "-o", "link", "show", "lo"], capture_output=True, text=True).stdout
print(json.dumps({"done": done, "host": host, "now": current_netns(), "private": in_private_netns(),
                  "multicast_on_lo": "224.0.0.0/4 dev lo" in routes, "lo_up": "UP" in lo.split(">")[0]}))
"""


def run_child(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (NETNS_ENV, HOST_NETNS_ENV)}
    r = subprocess.run([sys.executable, "-c", CHILD, mode], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(os.geteuid() != 0, reason="in place only as root (a normal user re-execs under unshare -rn)")
def test_enter_private_netns_in_place_sets_it_up_and_marks_it():
    got = run_child("alone")
    if not got["done"]:
        pytest.skip("unshare(CLONE_NEWNET) not permitted here (a container without CAP_SYS_ADMIN)")
    assert got["now"] and got["now"] != got["host"]
    assert got["private"], got
    assert got["multicast_on_lo"] and got["lo_up"], got


def test_with_another_thread_nothing_changes():
    got = run_child("thread")
    assert got["done"] is False
    assert got["now"] == got["host"] and not got["private"]
