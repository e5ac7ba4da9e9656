"""to_plain: what the YAML calibration files and the results database store."""

from __future__ import annotations

import json
import math

import numpy as np
import yaml

from station.plain import to_plain


def test_numpy_values_become_plain_python_recursively() -> None:
    doc = {"K": np.eye(2), "n": np.int64(3), 4: (np.float32(0.5), [np.bool_(True)])}
    plain = to_plain(doc)
    assert plain == {"K": [[1.0, 0.0], [0.0, 1.0]], "n": 3, "4": [0.5, [True]]}
    assert type(plain["n"]) is int and type(plain["4"][0]) is float
    assert yaml.safe_load(yaml.safe_dump(plain)) == plain


def test_non_finite_values_become_none_only_when_asked() -> None:
    values = [np.float64("nan"), float("inf"), np.array([1.0, -np.inf]), 2.0]
    assert to_plain(values, nonfinite_to_none=True) == [None, None, [1.0, None], 2.0]
    json.dumps(to_plain(values, nonfinite_to_none=True), allow_nan=False)  # JSON without NaN
    kept = to_plain(values)
    assert math.isnan(kept[0]) and kept[1] == math.inf and kept[2][1] == -math.inf
