"""The Zenoh options every command that opens a session takes (--rig-name, --zenoh-*), and the
session config they give: loopback only unless a lab config file says otherwise."""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.core.errors import ConfigError, one_line

__all__ = ["add_zenoh_args", "zenoh_config"]


def zenoh_config(a: argparse.Namespace):
    """The Zenoh config of the --zenoh-* options (``hil router``: router mode); ConfigError on one line."""
    from hil.link import zenoh_session

    try:
        if a.zenoh_config:
            if not Path(a.zenoh_config).is_file():
                raise ConfigError(f"{a.zenoh_config}: cannot read (no such file)")
            return zenoh_session.make_config(config_file=a.zenoh_config, allow_non_loopback=a.zenoh_allow_non_loopback)
        mode = "router" if a.command == "router" else a.zenoh_mode
        return zenoh_session.make_config(mode, port=a.zenoh_port)
    except ValueError as exc:
        raise ConfigError(one_line(f"zenoh: {exc}")) from None


def add_zenoh_args(p: argparse.ArgumentParser, default_mode: str = "client") -> None:
    """--rig-name and the --zenoh-* options (see :func:`zenoh_config`)."""
    p.add_argument("--rig-name", default="rig1", help="Zenoh keys are hil/<rig-name>/... (default rig1)")
    p.add_argument("--zenoh-port", type=int, default=7447, help="the router's port on 127.0.0.1 (default 7447)")
    p.add_argument("--zenoh-mode", default=default_mode, choices=("client", "peer", "router"),
                   help=f"session mode on 127.0.0.1 (default {default_mode})")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config for a lab network instead")
    p.add_argument("--zenoh-allow-non-loopback", action="store_true",
                   help="let --zenoh-config listen on a non-loopback address (refused otherwise)")
