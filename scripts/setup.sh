#!/usr/bin/env bash
# Create .venv and install bsm-hil with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system-deps.sh
[[ -x .venv/bin/python ]] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'
