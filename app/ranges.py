"""Declared ranges for numeric settings: each setting's type says what values make sense.

``voxel_size: Positive = 1.0`` is an ordinary float to the library's dataclass, and a checked
one in the config tree (pydantic reads the ``Annotated`` bounds): a value outside its range is a
:class:`~flockmap.errors.ConfigError` naming the key, the value and the range, at load time.
NaN and infinity are refused everywhere (the config's ``allow_inf_nan=False``).
"""

from __future__ import annotations

import math
from typing import Annotated

from annotated_types import Ge, Gt, Le, Lt

Positive = Annotated[float, Gt(0)]
NonNegative = Annotated[float, Ge(0)]
Fraction = Annotated[float, Ge(0), Le(1)]  # [0, 1]
PositiveFraction = Annotated[float, Gt(0), Le(1)]  # (0, 1]
Probability = Annotated[float, Gt(0), Lt(1)]  # (0, 1)
Degrees = Annotated[float, Gt(0), Le(180)]  # (0, 180]
Elevation = Annotated[float, Ge(-90), Le(90)]  # degrees above the horizon
HalfTurn = Annotated[float, Gt(0), Le(math.pi)]  # (0, pi] radians
AboveOne = Annotated[float, Gt(1)]
Count = Annotated[int, Ge(1)]
NonNegativeInt = Annotated[int, Ge(0)]
Byte = Annotated[int, Ge(0), Le(255)]
Percent = Annotated[int, Ge(1), Le(100)]


def describe(metadata) -> str:
    """``(> 0)``, ``(0 .. 1)``: a field's bounds in words, for the generated default YAML."""
    lo = hi = None
    for m in metadata:
        if isinstance(m, Gt):
            lo = f"> {m.gt:g}"
        elif isinstance(m, Ge):
            lo = f">= {m.ge:g}"
        elif isinstance(m, Lt):
            hi = f"< {m.lt:g}"
        elif isinstance(m, Le):
            hi = f"<= {m.le:g}"
    return ", ".join(x for x in (lo, hi) if x)
