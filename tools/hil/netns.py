"""Run a command inside a private network namespace with multicast routed on loopback.

python-can's udp_multicast only works across processes here inside a private namespace
(../shared/notes/timing.md), and multicast must never leave from the host's own namespace.
`reexec_in_private_netns(argv)` replaces this process by `unshare -n` (root) or `unshare -rn`
(a normal user) running `python -m tools.hil.netns ARGV...`, which sets up lo and the routes,
checks that it really is in a new namespace, marks it (env) and execs ARGV. No shell.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

from can_dbc.netns_id import HOST_NETNS_ENV, NETNS_ENV, current_netns

SETUP = (
    ["ip", "link", "set", "lo", "up"],
    ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"],
    ["ip", "-6", "route", "add", "local", "ff00::/8", "dev", "lo"],  # must be `local` or frames vanish
)


class NetnsError(RuntimeError):
    """No private namespace could be made; str() is a one-line explanation."""


def unshare_command() -> list[str]:
    if shutil.which("unshare") is None:
        raise NetnsError("udp-netns: `unshare` (util-linux) not found; cannot make a private network namespace")
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]


def probe() -> tuple[bool, str]:
    """Can a private namespace be made here? (True, "") or (False, reason)."""
    try:
        cmd = unshare_command()
    except NetnsError as e:
        return False, str(e)
    r = subprocess.run([*cmd, "true"], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        return False, f"`{' '.join(cmd)}` failed: {r.stderr.strip() or r.returncode}"
    return True, ""


def reexec_in_private_netns(argv: list[str]) -> None:
    """Replace this process with ARGV run inside a fresh private namespace (never returns)."""
    ok, why = probe()
    if not ok:
        raise NetnsError(f"udp-netns: cannot make a private network namespace ({why}); "
                         "no multicast is sent from the host namespace")
    env = dict(os.environ)
    env[HOST_NETNS_ENV] = current_netns()
    cmd = [*unshare_command(), sys.executable, "-m", "tools.hil.netns", *argv]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvpe(cmd[0], cmd, env)


CLONE_NEWNET = 0x40000000


def enter_private_netns() -> bool:
    """Move this very process into a fresh private namespace (root only: unshare(CLONE_NEWNET) in place), set up
    lo and the routes and mark it, as `python -m tools.hil.netns` does after its exec. True when done; False
    (nothing changed) where it cannot be done in place: not root, other threads (a namespace is per thread), no
    unshare(2). Why in place: the re-exec starts two more interpreters (this module's, then the command's again),
    which re-import and re-load everything: ~0.7 s of CPU per `bsm-hil run` on this VM, a third of the launcher's.
    Raises NetnsError when the new namespace cannot be set up (the process is then in it: it must stop)."""
    import threading

    if os.geteuid() != 0 or threading.active_count() > 1 or not sys.platform.startswith("linux"):
        return False
    host = current_netns()
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.unshare(CLONE_NEWNET) != 0:
            return False
    except (OSError, AttributeError):
        return False
    mine = current_netns()
    if not mine or mine == host:
        raise NetnsError("udp-netns: unshare(CLONE_NEWNET) left this process in the host's namespace; refusing")
    for step in SETUP:
        r = subprocess.run(step, capture_output=True, text=True)
        if r.returncode != 0:
            raise NetnsError(f"udp-netns: `{' '.join(step)}` failed in the new namespace: {r.stderr.strip()}")
    os.environ[HOST_NETNS_ENV] = host
    os.environ[NETNS_ENV] = mine
    return True


def ensure_private_netns(module: str, argv: list[str], prog: str) -> int | None:
    """For a tool that must run inside a private namespace: None when it already does; else re-executes
    `python -m MODULE ARGV` inside a fresh one (never returns), or 2 after one line on stderr if none can be made."""
    from can_dbc.netns_id import in_private_netns

    if in_private_netns():
        return None
    try:
        reexec_in_private_netns([sys.executable, "-m", module, *argv])
    except NetnsError as e:
        print(f"{prog}: {e}", file=sys.stderr)
    return 2


def main() -> int:
    host = os.environ.get(HOST_NETNS_ENV, "")
    mine = current_netns()
    if not host and sys.argv[1:]:
        # run by hand (`python -m tools.hil.netns CMD...`, e.g. the emulator and one's own python-can client):
        # into a fresh private namespace first, then as above
        try:
            reexec_in_private_netns(sys.argv[1:])
        except NetnsError as e:
            print(f"tools.hil.netns: {e}", file=sys.stderr)
            return 3
    if not host or not mine or mine == host:
        print("tools.hil.netns: not in a new network namespace; refusing to continue", file=sys.stderr)
        return 3
    for step in SETUP:
        r = subprocess.run(step, capture_output=True, text=True)
        if r.returncode != 0:
            print(f"tools.hil.netns: `{' '.join(step)}` failed: {r.stderr.strip()}", file=sys.stderr)
            return 3
    os.environ[NETNS_ENV] = mine
    argv = sys.argv[1:]
    if not argv:
        print("usage: python -m tools.hil.netns CMD [ARG]...", file=sys.stderr)
        return 2
    os.execvp(argv[0], argv)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
