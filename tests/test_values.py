"""hil.core.values: what counts as a number (never a bool), and a value made JSON-safe."""

from __future__ import annotations

import json
import math

from hil.core.values import is_int, is_number, json_safe


def test_a_bool_is_never_a_number():
    assert is_int(3) and not is_int(True) and not is_int(3.0)
    assert is_number(3) and is_number(2.5) and not is_number(False)
    assert is_number(math.inf) and not is_number(math.inf, finite=True) and not is_number(math.nan, finite=True)


def test_json_safe_replaces_every_non_finite_float_and_keeps_the_rest():
    obj = {"a": math.nan, "b": [1.0, math.inf, (-math.inf, 2)], "c": {"d": "x", "e": None, "f": True}, "g": 7}
    safe = json_safe(obj)
    assert safe == {"a": None, "b": [1.0, None, [None, 2]], "c": {"d": "x", "e": None, "f": True}, "g": 7}
    assert json.loads(json.dumps(safe, allow_nan=False)) == safe
    assert obj["a"] != obj["a"]            # the input is not changed
