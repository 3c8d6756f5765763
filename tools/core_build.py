"""Which build of the control core this process runs: the compiled one (mypyc) or the same source interpreted.

Why it is asked: the two give bit-identical results (tests/test_compiled_core.py), so only speed differs,
and a speed figure or a bug report is read differently for each. `bsm-hil --version` prints it.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import shutil
from pathlib import Path

from firmware_py.core import implementation


def _origin(name: str) -> str | None:
    """The extension module file this interpreter would load for `name`, or None if it would load source."""
    spec = importlib.util.find_spec(name)
    suffixes = tuple(importlib.machinery.EXTENSION_SUFFIXES)
    if spec is not None and spec.origin is not None and spec.origin.endswith(suffixes):
        return spec.origin
    return None


def compiled_modules() -> list[str]:
    """The modules of implementation.COMPILED_MODULES that this interpreter would load from an extension module."""
    return [name for name in implementation.COMPILED_MODULES if _origin(name) is not None]


def stale_modules() -> list[str]:
    """Compiled modules whose .py source is newer than the extension built from it.

    Why: in a checkout (editable install) the extension module shadows the .py beside it, so an edit to a
    compiled module is silently not run until the core is rebuilt (`pip install --no-deps -e .`, or
    `python setup.py build_ext --inplace` where mypy is installed)."""
    stale = []
    for name in implementation.COMPILED_MODULES:
        if (origin := _origin(name)) is None:
            continue
        src = os.path.join(os.path.dirname(origin), name.rsplit(".", 1)[-1] + ".py")
        try:
            if os.stat(src).st_mtime > os.stat(origin).st_mtime:
                stale.append(name)
        except OSError:  # an installed wheel ships no .py beside its extensions: nothing to be stale against
            continue
    return stale


def describe() -> str:
    """One line: 'compiled (mypyc, 11 of 11 modules)', or 'interpreted (...)' with how to get the compiled one."""
    n, total = len(compiled_modules()), len(implementation.COMPILED_MODULES)
    if n == total and (stale := stale_modules()):
        return (f"compiled but STALE: {', '.join(stale)} edited after the build; rebuild with "
                "`pip install --no-deps -e .`")
    if n == total:
        return f"compiled (mypyc, {n} of {total} modules)"
    if n == 0:
        return "interpreted (same source and results; reinstall with a C compiler for the compiled core)"
    return f"partly compiled ({n} of {total} modules: a stale build? reinstall)"


READER_WALKER = "tools.recording._jsoncols"  # setup.py READER_EXT: the MCAP reader's walker (C, not mypyc)


def reader_walker() -> str:
    """One phrase: whether `analyze` reads our writer's messages with the compiled walker, and whether that is
    stale (its .c edited after the build: the old walker runs until `pip install --no-deps -e .`)."""
    origin = _origin(READER_WALKER)
    if origin is None:
        return "MCAP reader walker absent (the generic path: the same columns, ~5x slower)"
    src = os.path.join(os.path.dirname(origin), "_jsoncols.c")
    if os.path.exists(src) and os.stat(src).st_mtime > os.stat(origin).st_mtime:
        return "MCAP reader walker compiled but STALE: rebuild with `pip install --no-deps -e .`"
    return "MCAP reader walker compiled"


# the project's packages, every one a compiled module may import: what an interpreted copy must hold
PACKAGES = ("firmware_py", "plant_emulator", "hil_contracts", "can_dbc", "tools")


def copy_interpreted_sources(root: Path, dst: Path) -> Path:
    """Copy the checkout's packages to dst without their extension modules and return dst: on PYTHONPATH, it runs
    the same source interpreted (what a machine without a compiler installs), beside the compiled build."""
    for pkg in PACKAGES:
        shutil.copytree(root / pkg, dst / pkg, ignore=shutil.ignore_patterns("*.so", "__pycache__"))
    return dst
