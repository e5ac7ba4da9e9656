"""numpy values -> plain Python values, for YAML and JSON files that any reader can load safely."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def to_plain(value: Any, *, nonfinite_to_none: bool = False) -> Any:
    """Arrays to lists, numpy scalars to Python scalars, recursively through dicts, lists and tuples.

    ``nonfinite_to_none`` maps NaN and infinities to None (JSON has no NaN; a database column reads NULL).
    """
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist(), nonfinite_to_none=nonfinite_to_none)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, dict):
        return {str(k): to_plain(v, nonfinite_to_none=nonfinite_to_none) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v, nonfinite_to_none=nonfinite_to_none) for v in value]
    if nonfinite_to_none and isinstance(value, float) and not math.isfinite(value):
        return None
    return value
