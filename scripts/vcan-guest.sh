#!/usr/bin/env bash
# vcan-guest.sh — run a command inside a throw-away User-Mode Linux guest that has a real
# SocketCAN vcan0, using the shared ../shared/tools/run-in-vcan-guest.sh beside the repo.
# Usage: scripts/vcan-guest.sh [--timeout S] [--mem SIZE] [--rw DIR]... -- CMD [ARG]...
# Exit status: CMD's own; 124 on timeout; 125 if the guest (or the shared script) is unavailable.
# See docs/vcan.md.
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
guest_script="$repo_root/../shared/tools/run-in-vcan-guest.sh"
if [[ ! -f "$guest_script" ]]; then
  echo "vcan-guest: $guest_script not found (the shared vcan tier is not available here)" >&2
  exit 125
fi
exec bash "$guest_script" "$@"
