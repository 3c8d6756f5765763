#!/usr/bin/env bash
# The test suite. Tests that need real SocketCAN run inside a User-Mode Linux guest with vcan0
# (../shared/tools/run-in-vcan-guest.sh) or skip with a printed reason.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pytest -q -rsx "$@"   # skips and xfails print their reasons
