"""Build hook: the compiled control core (mypyc), or, where it cannot be built, the same source interpreted.

Why mypyc (docs/compiled.md has the measurement): it compiles these very modules, with their classes and
type annotations, to C. The firmware, the emulator and the simulator import the same modules, compiled or
not, and the compiled arithmetic is the interpreter's (C doubles, the same libm), so a compiled run is
bit-identical to an interpreted one; tests/test_compiled_core.py checks it on every law path.

BSM_HIL_PURE_PYTHON=1 at install time skips the build. A machine without a C compiler or without mypyc
gets one line saying so, and the interpreted core.
"""

from __future__ import annotations

import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from firmware_py.core.implementation import COMPILED_MODULES  # noqa: E402 - the one list of what is compiled

COMPILED = [name.replace(".", "/") + ".py" for name in COMPILED_MODULES]


def _note(why: str) -> None:
    print(f"bsm-hil: installing the interpreted core (same source, same results, slower): {why}", file=sys.stderr)


class OptionalBuildExt(build_ext):
    """A failed compile leaves the interpreted core in place instead of failing the install."""

    def build_extension(self, ext: Extension) -> None:
        if ext.name != READER_EXT:
            return super().build_extension(ext)
        try:  # the reader's walker alone: without it `analyze` parses every message the generic way, slower
            return super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001
            print(f"bsm-hil: the MCAP reader's compiled walker was not built ({type(exc).__name__}: {exc}); "
                  "analyze reads the same columns the generic way", file=sys.stderr)
            return None

    def run(self) -> None:
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - any compiler failure means: no compiled core
            _note(f"the C build failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})")


# the MCAP reader's walker (tools/recording/_jsoncols.c): plain C with the Python API, no mypyc; the reader
# falls back to its generic path (the same columns) when it is absent
READER_EXT = "tools.recording._jsoncols"
READER = [Extension(READER_EXT, ["tools/recording/_jsoncols.c"], extra_compile_args=["-O2"],
                    libraries=["m"] if os.name == "posix" else [])]

BUILDS = ("build_ext", "build", "bdist_wheel", "editable_wheel", "develop", "install")


def ext_modules() -> list:
    if not any(cmd in sys.argv for cmd in BUILDS):
        return []  # metadata and requirements steps: nothing to compile, and no minute spent on it
    if os.environ.get("BSM_HIL_PURE_PYTHON") == "1":
        _note("BSM_HIL_PURE_PYTHON=1")
        return []
    return READER + _core()


def _core() -> list:
    try:
        from mypyc.build import mypycify
    except ImportError as exc:
        _note(f"mypyc is not importable ({exc})")
        return []
    try:  # mypyc type-checks first: a type error in a compiled module would stop it here
        return mypycify(["--ignore-missing-imports", "--follow-imports=silent", *COMPILED], opt_level="3",
                        debug_level="0", group_name="bsm_hil_core")
    except (Exception, SystemExit) as exc:  # noqa: BLE001
        _note(f"mypyc refused the core ({type(exc).__name__}: {exc})")
        return []


setup(ext_modules=ext_modules(), cmdclass={"build_ext": OptionalBuildExt})
