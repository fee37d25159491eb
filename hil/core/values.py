"""What counts as a number in a configuration, a command or a payload: an ``int`` or ``float``
that is not a ``bool``. TOML and JSON both have booleans, and Python's ``bool`` is an ``int``, so
``true`` would otherwise pass as 1. Every validator of the project asks these two, and words
its own message.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["is_int", "is_number"]


def is_int(v: Any) -> bool:
    """``v`` is an integer and not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any, finite: bool = False) -> bool:
    """``v`` is an int or a float and not a bool (and, with ``finite``, neither inf nor NaN)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and (not finite or math.isfinite(v))
