"""`bsm-hil schema [--out FILE]`: the JSON Schema of a scenario file (for editors and CI validators)."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schema", help="print the JSON Schema of a scenario YAML file")
    p.add_argument("--out", help="write it to this file instead of stdout (an existing file only when it is a schema "
                   "this command wrote, or with --force)")
    p.add_argument("--force", action="store_true", help="with --out: write over any existing file")
    p.set_defaults(func=run)


TITLE = "bsm-hil scenario"  # the title scenario_json_schema() gives: what marks a file this command wrote


def run(args: argparse.Namespace) -> int:
    from hil_contracts.scenario import scenario_json_schema

    text = json.dumps(scenario_json_schema(), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from tools.commands.common import atomic_output, out_problem, refuse

    if (rc := refuse("schema", out_problem(args.out, "file"))) is not None:
        return rc
    if not args.force and (rc := refuse("schema", _not_ours(args.out))) is not None:
        return rc
    try:
        with atomic_output(args.out) as tmp:
            tmp.write_text(text, encoding="utf-8")
    except OSError as e:
        print(f"bsm-hil schema: {args.out}: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0


def _not_ours(out: str) -> str | None:
    """Why an existing `out` must not be replaced by the schema: it is not a scenario JSON Schema this command
    wrote (a scenario YAML, say, written over without a word before). None: absent, or ours."""
    import os

    if not os.path.exists(out):
        return None
    try:
        with open(out, encoding="utf-8") as f:
            head = f.read(1 << 20)  # our schema is ~30 kB; a bigger file is not one
        doc = json.loads(head)
        if isinstance(doc, dict) and doc.get("title") == TITLE and "$schema" in doc:
            return None
    except (OSError, ValueError):
        pass
    return f"--out {out}: exists and is not a scenario JSON Schema written by bsm-hil schema (refusing to write over " \
           "it; --force to replace it)"
