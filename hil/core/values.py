"""What counts as a number in a configuration, a command or a payload: an ``int`` or ``float``
that is not a ``bool``. TOML and JSON both have booleans, and Python's ``bool`` is an ``int``, so
``true`` would otherwise pass as 1. Every validator of the project asks these two, and words
its own message. And the other way: a value made JSON-safe (:func:`json_safe`).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["is_int", "is_number", "json_safe"]


def is_int(v: Any) -> bool:
    """``v`` is an integer and not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any, finite: bool = False) -> bool:
    """``v`` is an int or a float and not a bool (and, with ``finite``, neither inf nor NaN)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and (not finite or math.isfinite(v))


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None, recursively through dicts, lists and
    tuples (JSON has no NaN or infinity; a reader gets null)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
