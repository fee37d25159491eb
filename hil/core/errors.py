"""Configuration errors: one exception, its message naming the dotted path of the field at
fault, and the helpers that word it. The bottom of the project: imports nothing of it.

Used by the crane's configuration (:mod:`hil.core.params`), the rig file
(:mod:`devices.config`) and every command, which prints the message in one line and exits 2.
"""

from __future__ import annotations

import difflib
import re
from typing import Any

__all__ = ["ConfigError", "short_repr", "unknown_key_message"]

class ConfigError(ValueError):
    """A configuration value is missing, misspelt, mistyped or out of range.

    The message starts with the dotted path of the field at fault.
    """


def unknown_key_message(where: str, key: str, known: list[str] | set[str], elsewhere: list[str] | None = None) -> str:
    """``where: unknown key (known here: ...); did you mean 'x'?`` for a key not in ``known``.

    The suggestion is a case-insensitive match, a key that starts with ``key`` (``rate``
    -> ``rate_hz``) or the closest spelling (difflib); ``elsewhere`` lists dotted paths
    where a key of exactly this name lives in another table."""
    names = sorted(known)
    hints: list[str] = []
    if isinstance(key, str):
        low = key.lower()
        hints = [n for n in names if n.lower() == low]
        if not hints:
            ratios = {n: difflib.SequenceMatcher(None, low, n.lower()).ratio() for n in names}
            best = max(ratios.values(), default=0.0)
            if best >= 0.6:
                hints = [n for n in names if ratios[n] >= best - 1e-9]
        if not hints and len(key) >= 2:
            hints = [n for n in names if n.lower().startswith(low)]
    hints = hints[:3]
    text = f"{where}: unknown key (known here: {', '.join(names)})"
    if hints:
        return text + f"; did you mean {' or '.join(repr(h) for h in hints)}?"
    if elsewhere:
        return text + f"; did you mean {' or '.join(repr(e) for e in elsewhere)}?"
    return text


def short_repr(value: Any) -> str:
    """repr of a value, cut to one short line for an error message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 60 else text[:57] + "..."


def one_line(text: str) -> str:
    """A message on one line: Zenoh's source locations dropped, whitespace collapsed."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(text))
    return " ".join(text.split())
