"""What ``hil calibrate`` fits and compares: the parameter groups, the fitted signals, the error.

:data:`PARAM_GROUPS` maps each group (``valve_flow``, ``bulk_modulus``, ``viscous``,
``coulomb``, ``payload``) to its TOML table and key, its :class:`hil.core.params.Manipulator`
field and unit; :func:`parse_params` turns ``--fit`` names (``viscous``, ``viscous[1]``,
``friction.viscous_n_s_m[1]``) into one :class:`ParamSpec` per fitted scalar;
:func:`with_values` puts fitted values into a manipulator. :data:`SIGNALS` are the fitted
signals, in the order of the model outputs. :class:`CalibrationError` is the refusal.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hil.core.params import ConfigError, Manipulator
from hil.core.signals import CHAMBERS, JOINTS

__all__ = ["DEFAULT_PARAMS", "PARAM_GROUPS", "SIGNALS", "CalibrationError", "ParamSpec", "parse_params",
           "with_values"]

DEFAULT_PARAMS: tuple[str, ...] = ("valve_flow", "bulk_modulus", "viscous", "coulomb", "payload")

# group -> (toml table, toml key, Manipulator field, unit, per-valve/cylinder?, may be zero)
PARAM_GROUPS: dict[str, tuple[str, str, str, str, bool, bool]] = {
    "valve_flow": ("valve", "nominal_flow_m3_s", "valve_nominal_flow_m3_s", "m^3/s", True, False),
    "bulk_modulus": ("oil", "bulk_modulus_pa", "bulk_modulus_pa", "Pa", False, False),
    "viscous": ("friction", "viscous_n_s_m", "viscous_n_s_m", "N s/m", True, True),
    "coulomb": ("friction", "coulomb_n", "coulomb_n", "N", True, True),
    "payload": ("mass", "payload_kg", "payload_kg", "kg", False, True),
}

SIGNALS: tuple[str, ...] = (*JOINTS, *CHAMBERS)
"""The fitted signals, in the order of the model outputs (recording column names): q1_rad, q2_rad,
q3_m, pa1_pa, pb1_pa, ..., pb3_pa (:mod:`hil.core.signals`)."""


class CalibrationError(ConfigError):
    """The recording cannot identify a parameter (or is unusable); names it and says why.

    ``params`` lists the refused parameters' names (e.g. ``viscous[1]``).
    """

    def __init__(self, message: str, params: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.params = tuple(params)


@dataclass(frozen=True)
class ParamSpec:
    """One fitted scalar."""

    name: str            # "viscous[1]"
    group: str
    index: int | None
    table: str
    key: str
    field: str
    unit: str
    may_be_zero: bool

    @property
    def path(self) -> str:
        """Its dotted TOML path, e.g. ``friction.viscous_n_s_m[1]``."""
        return f"{self.table}.{self.key}" + ("" if self.index is None else f"[{self.index}]")

    def get(self, m: Manipulator) -> float:
        v = getattr(m, self.field)
        return float(v if self.index is None else v[self.index])


def parse_params(names: Sequence[str] | str) -> list[ParamSpec]:
    """Parameter specs from group names (``viscous``), single entries (``viscous[1]``) or
    TOML paths (``friction.viscous_n_s_m[1]``); duplicates dropped, canonical order."""
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    by_path = {f"{t}.{k}": g for g, (t, k, *_rest) in PARAM_GROUPS.items()}
    wanted: set[tuple[str, int | None]] = set()
    for raw in names:
        n = raw.strip()
        mt = re.fullmatch(r"([A-Za-z_.0-9]+?)(?:\[(\d+)\])?", n)
        if not mt:
            raise ConfigError(f"calibrate.params: {raw!r} is not a parameter name")
        g, idx = mt.group(1), mt.group(2)
        g = by_path.get(g, g)
        if g not in PARAM_GROUPS:
            raise ConfigError(f"calibrate.params: unknown parameter {raw!r} (known: {', '.join(PARAM_GROUPS)}, "
                              "optionally with [i] for one valve or cylinder)")
        per = PARAM_GROUPS[g][4]
        if idx is None:
            wanted.update((g, i) for i in (range(3) if per else [None]))
        else:
            if not per or int(idx) > 2:
                raise ConfigError(f"calibrate.params: {raw!r}: index out of range"
                                  + ("" if per else f" ({g} is a single value)"))
            wanted.add((g, int(idx)))
    if not wanted:
        raise ConfigError("calibrate.params: no parameter to fit")
    specs = []
    for g, (table, key, fld, unit, per, zero) in PARAM_GROUPS.items():
        for i in (range(3) if per else [None]):
            if (g, i) in wanted:
                specs.append(ParamSpec(g if i is None else f"{g}[{i}]", g, i, table, key, fld, unit, zero))
    return specs


def with_values(m: Manipulator, specs: Sequence[ParamSpec], values: Sequence[float]) -> Manipulator:
    """``m`` with the fitted scalars replaced."""
    changes: dict[str, Any] = {}
    for s, v in zip(specs, values):
        if s.index is None:
            changes[s.field] = float(v)
        else:
            cur = list(changes.get(s.field, getattr(m, s.field)))
            cur[s.index] = float(v)
            changes[s.field] = tuple(cur)
    return dataclasses.replace(m, **changes)
