"""The configuration's raw TOML tables: the shipped defaults (``hil/data/manipulator.toml`` and
``hil/data/control.toml``), a user's file read, and overrides merged onto the defaults key by
key, each value checked against the default's type (and a list's length).

A user's file has the same shape as the defaults and may set any subset of their keys; an
unknown key, a wrong type or a wrong list length raises :class:`ConfigError` naming the
dotted field (and, for a misspelt key, what it may have meant). What the values mean and
their ranges are :mod:`hil.core.params`'s.
"""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError, short_repr, unknown_key_message
from hil.core.values import is_int, is_number

__all__ = ["merge_into", "merge_overrides", "raw_defaults", "read_toml"]


def _read_default(name: str) -> dict[str, Any]:
    text = resources.files("hil").joinpath("data", name).read_text(encoding="utf-8")
    return tomllib.loads(text)


def _defaults() -> dict[str, Any]:
    merged = _read_default("manipulator.toml")
    for key, value in _read_default("control.toml").items():
        if key in merged:  # pragma: no cover - guards the shipped files
            raise ConfigError(f"{key}: defined in both default files")
        merged[key] = value
    return merged


def _paths_of(tree: dict[str, Any], key: str, path: str = "") -> list[str]:
    """Dotted paths of every entry named ``key`` in the nested tables of ``tree``."""
    out = []
    for k, v in tree.items():
        if k == key:
            out.append(f"{path}{k}")
        if isinstance(v, dict):
            out += _paths_of(v, key, f"{path}{k}.")
    return out


def merge_into(base: dict[str, Any], over: dict[str, Any], path: str = "", root: dict[str, Any] | None = None) -> None:
    """Write ``over`` into ``base`` in place; every key of ``over`` must exist in ``base``."""
    root = base if root is None else root
    for key, value in over.items():
        where = f"{path}{key}"
        if key not in base:
            raise ConfigError(unknown_key_message(where, key, list(base), _paths_of(root, key)))
        old = base[key]
        if isinstance(old, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: must be a table (got {short_repr(value)})")
            merge_into(old, value, where + ".", root)
            continue
        base[key] = _coerce(where, old, value)


def _coerce(where: str, old: Any, value: Any) -> Any:
    """Check ``value`` has the type (and list length) of the default ``old``."""
    if isinstance(old, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {short_repr(value)} must be true or false")
        return value
    if is_int(old):
        if not is_int(value):
            raise ConfigError(f"{where}: {short_repr(value)} must be an integer")
        return value
    if isinstance(old, float):
        if not is_number(value):
            raise ConfigError(f"{where}: {short_repr(value)} must be a number")
        return float(value)
    if isinstance(old, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {short_repr(value)} must be a string")
        return value
    if isinstance(old, list):
        if not isinstance(value, list) or len(value) != len(old):
            raise ConfigError(f"{where}: {short_repr(value)} must be a list of {len(old)} numbers")
        return [_coerce(f"{where}[{i}]", o, v) for i, (o, v) in enumerate(zip(old, value))]
    raise ConfigError(f"{where}: unsupported value {value!r}")  # pragma: no cover




def raw_defaults() -> dict[str, Any]:
    """A fresh copy of the shipped default tables (manipulator + control)."""
    return copy.deepcopy(_defaults())


def merge_overrides(raw: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Merge ``overrides`` into a copy of ``raw``; unknown keys raise ConfigError."""
    out = copy.deepcopy(raw)
    merge_into(out, overrides)
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError naming the file if unreadable or not TOML."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML (not UTF-8 text: byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
