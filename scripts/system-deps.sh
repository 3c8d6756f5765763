#!/usr/bin/env bash
# System packages for the SocketCAN test tier: the User-Mode Linux guest runs the host's modprobe
# (kmod) and its one-time install needs patchelf (docs/vcan.md). Installed when missing and root;
# otherwise the guest tests skip with the reason. Never fatal.
set -uo pipefail
if command -v modprobe >/dev/null && command -v patchelf >/dev/null; then exit 0; fi
if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
  apt-get update -qq && apt-get install -y -qq --no-install-recommends kmod patchelf >/dev/null && exit 0
fi
echo "system-deps: kmod/patchelf not installed: the SocketCAN guest tests will skip with the reason" >&2
exit 0
