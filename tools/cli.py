"""`bsm-hil` command line: one entry point, one subcommand per job.

One module per subcommand: tools/commands/<name>.py.

Exit codes: 0 success, 1 the run completed but a check failed (e.g. constraints violated
with --check), 2 bad input (config, arguments), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from hil_contracts.args import OneLineParser
from tools.commands import COMMANDS


def version() -> str:
    """The installed distribution's version, else the checkout's pyproject.toml."""
    from importlib import metadata

    try:
        return metadata.version("bsm-hil")
    except metadata.PackageNotFoundError:
        import tomllib

        pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
        return tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["version"]


class _Version(argparse.Action):
    """--version, looked up only when asked for (not on every start)."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, **kw) -> None:  # noqa: ANN003
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser: argparse.ArgumentParser, *_args) -> None:  # noqa: ANN002
        from tools.core_build import describe, reader_walker

        print(f"bsm-hil {version()}, control core {describe()}; {reader_walker()}")
        parser.exit(0)


# `bsm-hil COMMAND --help` ends with these (argparse epilog)
EXAMPLES = {
    "sim": ["bsm-hil sim --config config/paper.yaml --out out/sim",
            "bsm-hil sim --config config/digital-1k.yaml --law smc --seed 3 --check"],
    "run": ["bsm-hil run --config config/digital-1k.yaml --duration 10 --out out/run",
            "bsm-hil run --config config/digital-1k.yaml --live     # and open ws://127.0.0.1:8765 in Foxglove",
            "bsm-hil run --config config/paper.yaml --timing lockstep --inject drop-burst@0.8:n=3"],
    "sweep": ["bsm-hil sweep --config config/digital-1k.yaml --seeds 20 --perturb m1=±20%,m2=±20% --out out/sweep"],
    "faults": ["bsm-hil faults --out out/faults"],
    "record": ["bsm-hil record --bus socketcan:can0 --out out/bus.mcap --duration 60",
               "bsm-hil record --bus socketcan:can0 --out out/bus.mcap --live --port 8765"],
    "analyze": ["bsm-hil analyze out/run/run.mcap --out out/run/analysis",
                "bsm-hil analyze out/a/run.mcap out/b/run.mcap --out out/compare"],
    "recover": ["bsm-hil recover out/run/run.mcap --out out/run/recovered.mcap"],
    "export": ["bsm-hil export out/run/run.mcap --format log --out out/run/run.log"],
    "schema": ["bsm-hil schema --out scenario.schema.json"],
}


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="bsm-hil", description=__doc__.splitlines()[0])
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"tools.commands.{name}").add_parser(sub)
        cmd = sub.choices[name]
        lines = EXAMPLES.get(name, [])
        if lines and not cmd.epilog:
            cmd.epilog = ("example:\n" if len(lines) == 1 else "examples:\n") + "\n".join(f"  {x}" for x in lines)
            cmd.formatter_class = argparse.RawDescriptionHelpFormatter
    return p


def main(argv: list[str] | None = None) -> int:
    from hil_contracts.scenario import ConfigError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"bsm-hil: config error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bsm-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
