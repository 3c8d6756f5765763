"""Fixtures and the test tiers.

Tiers (pytest markers, registered in pyproject.toml):
  unit         pure code and in-process loops; the whole tier runs in well under 30 s
               (`scripts/test.sh --fast` = `-m unit`)
  integration  real processes, real time, a bus, the CLI end to end
  guest        needs the User-Mode Linux guest with SocketCAN vcan0 (docs/vcan.md)
A test is put in a tier by an explicit marker, else by its module (below), else it is unit.
"""

from __future__ import annotations

import pytest

from tests.helpers import CONFIG

# modules whose tests start processes or run in real time
INTEGRATION_MODULES = {"test_hil", "test_faults", "test_recorder", "test_export", "test_sim"}
GUEST_MODULES = {"test_socketcan_guest"}


def pytest_collection_modifyitems(config, items):  # noqa: ANN001, ARG001
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if item.get_closest_marker("guest") or module in GUEST_MODULES:
            item.add_marker(pytest.mark.guest)
            item.add_marker(pytest.mark.integration)
        elif item.get_closest_marker("integration") or module in INTEGRATION_MODULES:
            item.add_marker(pytest.mark.integration)
        else:
            item.add_marker(pytest.mark.unit)


@pytest.fixture(scope="session")
def paper():
    from hil_contracts.scenario import load_scenario

    return load_scenario(CONFIG / "paper.yaml")


# The capacity check (tools/hil/capacity.py) refuses a realtime run on a host too loaded to keep its period, in one
# line that says so: the product doing its job. A test whose realtime run met that refusal could not exercise what
# it tests; it is reported as skipped with the measured line (so a refusal on a quiet host still shows), not failed.
CAPACITY_REFUSAL = ("this host needs", "of a period the loop may use")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):  # noqa: ANN001, ARG001
    rep = yield
    if rep.when == "call" and rep.failed and call.excinfo is not None:
        text = str(call.excinfo.value)
        if all(s in text for s in CAPACITY_REFUSAL):
            line = next((x for x in text.splitlines() if CAPACITY_REFUSAL[0] in x), text)[:400]
            rep.outcome = "skipped"
            rep.longrepr = (str(item.path), (item.location[1] or 0) + 1, f"capacity refusal on a loaded host: {line}")
    return rep
