"""Zenoh session configurations: the embedded one-machine topology (a router on
``tcp/127.0.0.1:7447``, every other session a client of it, multicast scouting off) and the
check that a configuration, embedded or a user's JSON5 file for a lab network, neither scouts
by multicast nor listens beyond loopback unless allowed.

Written against eclipse-zenoh 1.x. What flows over the sessions (keys, payloads, publisher,
subscriber, liveliness) is :mod:`hil.link.zenoh_link`.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Iterable
from pathlib import Path

import zenoh

__all__ = ["DEFAULT_PORT", "check_config", "free_tcp_port", "make_config"]

DEFAULT_PORT = 7447
"""TCP port of the embedded router on 127.0.0.1."""
_LOCAL_PROTOCOLS = {"unixsock-stream", "unixpipe", "vsock", "serial"}


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def make_config(mode: str | None = None, listen: Iterable[str] | None = None,
                connect: Iterable[str] | None = None, config_file: str | Path | None = None, *,
                port: int = DEFAULT_PORT, allow_non_loopback: bool = False) -> zenoh.Config:
    """A checked :class:`zenoh.Config`.

    Without ``config_file`` (the embedded default, one machine): ``mode`` is
    ``"client"`` unless given, multicast scouting is off, and endpoints default by mode:

    - ``router``: listens on ``tcp/127.0.0.1:<port>``, connects nowhere;
    - ``client``: listens nowhere (a client cannot), connects to ``tcp/127.0.0.1:<port>``;
    - ``peer``: listens on ``tcp/127.0.0.1:0`` (an ephemeral port), connects to
      ``tcp/127.0.0.1:<port>``, gossip on so peers meeting at one node find each other.

    ``listen`` / ``connect`` replace those defaults (lists of Zenoh endpoints such as
    ``tcp/127.0.0.1:7447``; ``[]`` for none).

    With ``config_file`` (JSON5/YAML Zenoh config, e.g. lab routers and TLS) the file
    is used as it is; ``mode``, ``listen`` and ``connect`` must then be left out.

    Either way the result is refused with a ValueError naming the field if it turns
    multicast scouting on (unset counts as on: that is Zenoh's default) or listens
    anywhere but loopback (``0.0.0.0``, ``[::]``, a LAN address, a host name), unless
    ``allow_non_loopback=True``. Connect endpoints are not restricted.
    """
    if config_file is not None:
        if mode is not None or listen is not None or connect is not None:
            raise ValueError("make_config: give either config_file or mode/listen/connect, not both")
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise ValueError(f"{config_file}: not a valid Zenoh config: {exc}") from None
        check_config(cfg, allow_non_loopback=allow_non_loopback)
        return cfg

    mode = "client" if mode is None else mode
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode: {mode!r} must be 'peer', 'client' or 'router'")
    if not isinstance(port, int) or not 0 < port < 65536:
        raise ValueError(f"port: {port!r} must be an int in 1..65535")
    local = f"tcp/127.0.0.1:{port}"
    default_listen = {"router": [local], "client": [], "peer": ["tcp/127.0.0.1:0"]}[mode]
    default_connect = [] if mode == "router" else [local]
    listen_eps = _endpoint_list(listen, default_listen, "listen/endpoints")
    connect_eps = _endpoint_list(connect, default_connect, "connect/endpoints")
    if mode == "client" and listen_eps:
        raise ValueError("listen/endpoints: a client does not listen; use mode 'peer' or 'router'")

    cfg = zenoh.Config()
    for key, value in (("mode", mode), ("listen/endpoints", listen_eps), ("connect/endpoints", connect_eps),
                       ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", mode != "client")):
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"{key}: {value!r} refused by zenoh: {exc}") from None
    check_config(cfg, allow_non_loopback=allow_non_loopback)
    return cfg


def _endpoint_list(value: Iterable[str] | None, default: list[str], field: str) -> list[str]:
    if value is None:
        return list(default)
    if isinstance(value, str):
        raise ValueError(f"{field}: expected a list of endpoints, got the string {value!r}")
    out = list(value)
    for ep in out:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"{field}: {ep!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
    return out


def check_config(cfg: zenoh.Config, *, allow_non_loopback: bool = False) -> None:
    """Raise ValueError naming the field if ``cfg`` enables multicast scouting or
    listens on a non-loopback address (in the mode it will run in), unless allowed."""
    if allow_non_loopback:
        return
    multicast = json.loads(cfg.get_json("scouting/multicast/enabled"))
    if multicast is not False:
        state = "unset (Zenoh's default is on)" if multicast is None else repr(multicast)
        raise ValueError(f"scouting/multicast/enabled: {state}; set it to false, "
                         "or pass allow_non_loopback=True")
    mode = json.loads(cfg.get_json("mode")) or "peer"
    endpoints = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # a mode-dependent value: {"router": [...], "peer": [...]}
        endpoints = endpoints.get(mode) or []
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    for ep in endpoints:
        if not _is_loopback_endpoint(ep):
            raise ValueError(f"listen/endpoints: {ep!r} is not a loopback address (mode {mode}); "
                             "listen on tcp/127.0.0.1:PORT, or pass allow_non_loopback=True")


def _is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``proto/127.x.x.x:port``, ``proto/[::1]:port``, ``proto/localhost:port``
    and local-only transports (unix sockets, pipes, vsock, serial)."""
    proto, _, address = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    address = address.split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        host = address[1:].split("]", 1)[0]
    else:
        host = address.rsplit(":", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # another host name: may resolve to anything
