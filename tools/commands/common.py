"""What several subcommands share: the scenario arguments and their loading, and the guard that turns an
unreadable input file into one line and exit 2 (the progress bars are tools.progress)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil_contracts.scenario import shipped_scenario
from tools.commands.live_args import add_live_arguments  # noqa: F401 - re-exported for run and record

DEFAULT_CONFIG = shipped_scenario("paper.yaml")  # config/ in a checkout, package data in an install


def add_scenario_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario YAML (default: config/paper.yaml)")
    s.add_argument("--law", choices=("bsm", "smc"), help="override controller.law")
    s.add_argument("--ctrl-hz", type=float, help="override controller.rate_hz")
    s.add_argument("--seed", type=int, help="override run.seed")
    s.add_argument("--duration", type=float, help="override run.duration_s")


def scenario(args: argparse.Namespace):  # noqa: ANN201 - hil_contracts.scenario.Scenario, imported lazily
    from hil_contracts.scenario import load_scenario

    sc = load_scenario(args.config)
    return sc.with_overrides(law=getattr(args, "law", None), ctrl_hz=getattr(args, "ctrl_hz", None),
                             seed=getattr(args, "seed", None), duration_s=getattr(args, "duration", None))


def reader_guard(name: str, files: list[str], fn, args: argparse.Namespace) -> int:  # noqa: ANN001
    """A hostile or damaged input file is one line and exit 2, never a traceback: the readers raise ValueError
    for what they recognise; anything else they raise on corrupt bytes (a zstd/lz4 chunk that does not
    decompress, a struct error) is reported here with its type."""
    try:
        return fn(args)
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except Exception as e:  # noqa: BLE001 - the guard's purpose
        if isinstance(e, BufferError) and e.__context__ is not None:
            e = e.__context__  # mmap close failing while unwinding hides the reader's own error
        text = " ".join(str(e).split())[:200]
        print(f"bsm-hil {name}: {', '.join(files)}: unreadable ({type(e).__name__}: {text})", file=sys.stderr)
        return 2


# --- hostile paths: the inputs a command reads and the outputs it writes (docs/safety.md, hostile input) ------
SYSTEM_TREES = ("/proc", "/sys", "/dev")
NAME_MAX, PATH_MAX = 255, 4096


def same_file(a: str | Path, b: str | Path) -> bool:
    """a and b are one file: the same real path, or (hard links) the same inode."""
    import os

    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def out_problem(out: str | None, kind: str, inputs: tuple[str | Path, ...] = (), make_parents: bool = False
                ) -> str | None:
    """Why `out` (kind 'dir' or 'file') must not be written, or None. Checked before anything starts: empty,
    NUL, under /proc, /sys or /dev, a name longer than the file system takes, an existing file where a
    directory is wanted (or the reverse), or (for a file) one of the command's inputs."""
    import os
    import stat

    if out is None:
        return None
    if not out.strip():
        return "--out: empty path"
    if "\0" in out:
        return "--out: the path contains a NUL byte"
    real = os.path.realpath(out)
    if len(real.encode()) >= PATH_MAX or any(len(p.encode()) > NAME_MAX for p in Path(real).parts):
        return f"--out {out[:60]}...: path too long (a name over {NAME_MAX} bytes or the path over {PATH_MAX})"
    for top in SYSTEM_TREES:
        if real == top or real.startswith(top + "/"):
            return f"--out {out}: under {top}, not a place for output"
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    except OSError as e:
        return f"--out {out}: {e.strerror}"
    if st is None and kind == "file" and not make_parents and not Path(real).parent.is_dir():
        return f"--out {out}: no such directory {Path(real).parent}"
    if st is None:  # the first existing ancestor must be a directory we can create entries in
        parent = Path(real).parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            return f"--out {out}: {parent} is not a directory"
    elif kind == "dir" and not stat.S_ISDIR(st.st_mode):
        return f"--out {out}: exists and is not a directory"
    elif kind == "file" and stat.S_ISDIR(st.st_mode):
        return f"--out {out}: is a directory"
    elif kind == "file" and not stat.S_ISREG(st.st_mode):
        return f"--out {out}: exists and is not a regular file"
    if kind == "file":
        for inp in inputs:
            if inp is not None and same_file(out, inp):
                return f"--out {out}: is the input {inp} (refusing to write over it)"
    return None


def input_problem(path: str | Path, what: str = "") -> str | None:
    """Why `path` cannot be read as a recorded file, or None: missing, a directory, not a regular file (a FIFO
    would block forever, /dev/zero never ends), or zero bytes (nothing to read)."""
    import os
    import stat

    label = f"{what} {path}".strip()
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return f"{label}: no such file"
    except OSError as e:
        return f"{label}: {e.strerror or e}"
    if stat.S_ISDIR(st.st_mode):
        return f"{label}: is a directory"
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if (stat.S_ISCHR(st.st_mode)
                                                                           or stat.S_ISBLK(st.st_mode)) else "a socket"
        return f"{label}: not a regular file ({kind}): refused"
    if st.st_size == 0:
        return f"{label}: empty file (0 bytes): nothing to read"
    return None


def refuse(name: str, problem: str | None) -> int | None:
    """Print the problem as one line (exit 2), or None when there is none."""
    if problem is None:
        return None
    print(f"bsm-hil {name}: {problem}", file=sys.stderr)
    return 2


class atomic_output:  # noqa: N801 - used as a context manager, like open()
    """Write `dst` through a temporary file in its directory, os.replace()d over it only when the block ends
    without an exception (else removed): a failed or interrupted write never leaves a half file at `dst`, and
    `dst` is not opened (truncated) before the new content is complete."""

    def __init__(self, dst: str | Path) -> None:
        self.dst = Path(dst)

    def __enter__(self) -> Path:
        import os
        import tempfile

        fd, tmp = tempfile.mkstemp(prefix=".bsm-hil-", suffix=".tmp", dir=self.dst.parent)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        import os

        if exc_type is None:
            os.replace(self.tmp, self.dst)
        else:
            self.tmp.unlink(missing_ok=True)


def live_refused(cmd: str, args: argparse.Namespace) -> int | None:
    """Exit 2 with one line when --live cannot work (no foxglove-sdk, the port taken, no recording); the
    warning line when it listens beyond loopback. None: go on."""
    if not getattr(args, "live", False):
        return None
    from tools.recording.live import LOOPBACK_WARNING, is_loopback, live_missing, port_problem

    if not getattr(args, "record", True):
        return refuse(cmd, "--live streams what the recorder writes: it cannot go with --no-record")
    if not 0 <= args.port <= 65535:
        return refuse(cmd, f"--port {args.port}: not a TCP port (0..65535)")
    if (rc := refuse(cmd, live_missing())) is not None:
        return rc
    if cmd == "run":  # the port is bound here, in the host's network namespace (the door: tools/recording/live.py)
        import os

        from tools.recording.live import DOOR_ENV, open_door

        if DOOR_ENV not in os.environ:  # (set: this is the re-execution inside the private namespace)
            try:
                os.environ[DOOR_ENV] = open_door(args.host, args.port)
            except ValueError as e:  # not a host name (a 300-character label, say)
                return refuse(cmd, str(e))
            except OSError as e:
                return refuse(cmd, f"--port {args.port}: cannot listen on {args.host}:{args.port} ({e.strerror or e})")
            if not is_loopback(args.host):
                print(LOOPBACK_WARNING.format(host=args.host, port=args.port), file=sys.stderr, flush=True)
        return None
    if (rc := refuse(cmd, port_problem(args.host, args.port))) is not None:
        return rc
    if not is_loopback(args.host):
        print(LOOPBACK_WARNING.format(host=args.host, port=args.port), file=sys.stderr, flush=True)
    return None
