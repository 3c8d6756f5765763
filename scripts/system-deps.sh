#!/usr/bin/env bash
# System packages for the SocketCAN test tier (docs/vcan.md, tests/socketcan_tier.py): the User-Mode Linux
# guest runs the host's modprobe (kmod) and ip (iproute2), and its one-time install
# (scripts/vcan/install.sh) needs patchelf; a host vcan0 in a private namespace needs unshare (util-linux)
# and ip; can-utils (canplayer, log2asc) checks the .log export as an outside tool would. Installed when missing
# and root; otherwise those tests skip with the reason. Never fatal.
set -uo pipefail
if command -v modprobe >/dev/null && command -v patchelf >/dev/null && command -v ip >/dev/null \
   && command -v log2asc >/dev/null; then exit 0; fi
if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
  apt-get update -qq && apt-get install -y -qq --no-install-recommends kmod patchelf iproute2 can-utils >/dev/null && exit 0
fi
echo "system-deps: kmod/patchelf/iproute2/can-utils not installed: the SocketCAN and can-utils tests will skip with the reason" >&2
exit 0
