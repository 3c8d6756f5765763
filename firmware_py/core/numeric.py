"""Numeric primitives of the compiled core, written so that mypyc makes them native.

Why a module: `math.isfinite` is not one of mypyc's native math primitives (isinf and isnan are), so each
call goes through the math module's attribute and a generic call (about 300 instructions); the law and the
encoder monitor test finiteness every tick.
"""

from __future__ import annotations

import math


def finite(x: float) -> bool:
    """math.isfinite(x): neither infinite nor NaN."""
    return not (math.isinf(x) or math.isnan(x))
