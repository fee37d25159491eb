"""What the ``hil`` commands share: the one-line argument parser, the numeric option
rules, the configuration loaders that name the file, the Zenoh options, and the
pre-flight that validates every configuration of a command before it starts anything.

A configuration error (a file that is missing or not TOML; a missing, misspelt,
mistyped, out-of-range or contradictory field; a bus layout over its budget; a bad
Zenoh config; a bad numeric option) is a :class:`~hil.core.errors.ConfigError`;
:func:`hil.tools.cli.main` prints it as one line naming the file and field and exits 2.

This module imports only the bottom layer at load time (it is imported by ``hil --help``).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from hil.core.errors import ConfigError, one_line
from hil.core.values import is_number
from hil.link.zenoh_args import add_zenoh_args, zenoh_config

__all__ = ["Parser", "add_zenoh_args", "check_options", "demo_params", "in_file", "live_checks", "one_line",
           "params", "preflight", "rig_config", "zenoh_config"]


class Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (and exit code 2, as argparse)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


# Numeric options by their dest, whichever command has them: (rule text, predicate).
_POSITIVE = ("must be > 0", lambda v: v > 0)
_NON_NEGATIVE = ("must be >= 0", lambda v: v >= 0)
_AT_LEAST_1 = ("must be >= 1", lambda v: v >= 1)
_OPTION_RULES: dict[str, tuple[str, Callable[[Any], bool]]] = {
    **{k: _POSITIVE for k in ("duration", "eval_duration", "rate", "interval", "max_time", "segment",
                              "max_rel_sigma", "sea_period", "bitrate")},
    **{k: _NON_NEGATIVE for k in ("seed", "sea_height", "kp", "null_gain", "pi_kp", "pi_ki", "latency_ms",
                                  "noise", "stats_interval", "robust_weight", "min_margin")},
    **{k: _AT_LEAST_1 for k in ("iterations", "workers", "queue_frames", "max_nfev")},
    "kd": ("must be in [0, 1]", lambda v: 0 <= v <= 1),
    "ff_weight": ("must be in [0, 2]", lambda v: 0 <= v <= 2),
    "max_saturation": ("must be in [0, 1]", lambda v: 0 <= v <= 1),
    "zenoh_port": ("must be a TCP port in 1..65535", lambda v: 1 <= v <= 65535),
    "port": ("must be a TCP port in 0..65535 (0: any free)", lambda v: 0 <= v <= 65535),
    "dashboard": ("must be a TCP port in 0..65535 (0: any free)", lambda v: v is None or 0 <= v <= 65535),
    "foxglove_port": ("must be a TCP port in 0..65535 (0: any free)", lambda v: 0 <= v <= 65535),
}


def check_options(a: argparse.Namespace) -> None:
    """Every numeric option finite and inside its rule (:data:`_OPTION_RULES`); ConfigError naming it."""
    for dest, value in sorted(vars(a).items()):
        values = value if isinstance(value, list) else [value]
        for v in values:
            if not is_number(v):
                continue
            option = "--" + dest.replace("_", "-")
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{option}: {v!r} must be finite")
            rule = _OPTION_RULES.get(dest)
            if rule is not None and not rule[1](v):
                raise ConfigError(f"{option}: {v!r} {rule[0]}")


def in_file(path: Any, exc: ConfigError) -> ConfigError:
    """The error with the file it came from in front (once)."""
    msg = str(exc)
    return ConfigError(msg if path is None or msg.startswith(str(path)) else f"{path}: {msg}")


def params(a: argparse.Namespace):
    """The --config file over the defaults, validated; errors name the file and the field."""
    from hil.core.params import load_config

    path = getattr(a, "config", None)
    try:
        return load_config(path)
    except ConfigError as exc:
        raise in_file(path, exc) from None


def demo_params(a: argparse.Namespace):
    """What ``hil demo`` will run with: defaults, hil/data/demo.toml, then the user's --config."""
    from importlib import resources

    from hil.core.params import build_config
    from hil.core.toml_tables import merge_overrides, raw_defaults, read_toml

    demo = read_toml(Path(str(resources.files("hil").joinpath("data", "demo.toml"))))
    raw = merge_overrides(raw_defaults(), demo)
    try:
        if a.config:
            raw = merge_overrides(raw, read_toml(a.config))
        return build_config(raw)
    except ConfigError as exc:
        raise in_file(a.config, exc) from None


def rig_config(path: str | None):
    """The rig file (default: the shipped one), validated; errors name the file and the field."""
    from devices.config import load_rig_config

    try:
        return load_rig_config(path)
    except ConfigError as exc:
        raise in_file(path, exc) from None


def live_checks(cfg, rig, rig_path: str | None) -> None:
    """The [loop] settings against the rig's rate, and the rig's cycle against its bus budget."""
    from devices.busload import cycle_budget
    from hil.core.params import check_live

    check_live(cfg, rig.gateway.rate_hz, "gateway.rate_hz")
    b = cycle_budget(rig)
    if not b.ok:
        raise in_file(rig_path, ConfigError(
            f"bus.max_load_frac: the cycle's {b.frames_per_cycle} frames ({b.bits_per_cycle} bits) load the bus "
            f"{100 * b.load_frac:.0f} % at gateway.rate_hz = {b.rate_hz:g} and bus.bitrate = {b.bitrate}, above "
            f"{100 * b.max_load_frac:.0f} % (see hil busload)"))


_PARAMS_COMMANDS = ("sim", "run", "rig", "platform", "tune", "calibrate", "report", "dashboard")


def preflight(a: argparse.Namespace) -> None:
    """Validate every configuration of the command ``a.command`` before it starts anything (ConfigError)."""
    check_options(a)
    cmd = a.command
    cfg = None
    if cmd in _PARAMS_COMMANDS and getattr(a, "config", None):
        cfg = params(a)
    if cmd == "demo":
        import tomllib
        from importlib import resources

        from devices.config import parse_rig_config

        cfg = demo_params(a)
        rig = parse_rig_config(tomllib.loads(resources.files("devices").joinpath("data", "rig.toml").read_text("utf-8")))
        live_checks(cfg, rig, None)
    if cmd in ("run", "rig", "busload"):
        rig = rig_config(a.rig)
        if cmd == "run":
            from hil.core.params import load_config

            live_checks(cfg if cfg is not None else load_config(), rig, a.rig)
    if hasattr(a, "zenoh_mode"):
        zenoh_config(a)
