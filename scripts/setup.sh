#!/usr/bin/env bash
# Create .venv and install bsm-hil with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system-deps.sh
[[ -x .venv/bin/python ]] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'
# the project's own bytecode, written once: an editable install leaves none, and where PYTHONDONTWRITEBYTECODE is
# set (this VM's sessions) every process of a run compiled its sources again at each start (~0.2 s of CPU each,
# five processes a `bsm-hil run`; docs/benchmarks.md). A stale file is recompiled in memory as usual.
.venv/bin/python -m compileall -q can_dbc firmware_py hil_contracts plant_emulator tools >/dev/null || true
