"""Zenoh access control and TLS: the shipped router configurations on loopback.

The router runs hil/data/zenoh_router_acl.json5 (or its TLS twin) with only the
listen port, the users file and the certificate paths replaced; clients start from
hil/data/zenoh_client_acl*.json5 with their endpoint and login replaced.

"Never reaches the gateway" is checked without sleeping on a guess: the refused
session sends its puts and its command, then closes; once the router has dropped
that session's transport it has handled everything the session sent. The router
then puts a fence sample on the MRU key. A probe in a gateway session records
puts, deletes and queries in one list, in arrival order (its callbacks run in
Zenoh's receive thread, ``indirect=False``), and the router forwards to it through
one ordered queue: anything the refused session got through would be recorded
before the fence. The authorised ``mru`` and ``operator`` logins run the same
sequence as positive controls.

Every session is closed by a fixture finalizer, also when a test fails; every wait
is bounded; no assertion depends on timing. Multicast scouting is off everywhere
and every endpoint is on 127.0.0.1.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import ipaddress
import itertools
import json
import re
import secrets
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

import hil
from hil.link.commands import CommandServer, send_command
from hil.link.zenoh_link import (
    Keys,
    Publisher,
    Subscriber,
    check_config,
    declare_alive,
    decode_json,
    encode_json,
    free_tcp_port,
    make_config,
    watch_alive,
)

DATA = Path(hil.__file__).parent / "data"
ROUTER_ACL = DATA / "zenoh_router_acl.json5"
ROUTER_ACL_TLS = DATA / "zenoh_router_acl_tls.json5"
CLIENT_ACL = DATA / "zenoh_client_acl.json5"
CLIENT_ACL_TLS = DATA / "zenoh_client_acl_tls.json5"
SHIPPED = sorted(DATA.glob("zenoh_*.json5"))

ROLES = ("mru", "tracker", "gateway", "operator", "monitor")
USERS = (*ROLES, "intruder")  # intruder: a valid login that the ACL names nowhere
WAIT_S = 10.0
# one connection attempt, no retries (a refusal then fails zenoh.open at once), and a
# bound on a handshake that hangs
ONE_ATTEMPT = {"connect/timeout_ms": 0, "transport/unicast/open_timeout": 5000}
_rig_ids = itertools.count()
_JSON = zenoh.Encoding.APPLICATION_JSON


def wait_until(pred: Callable[[], bool], what: str | Callable[[], str], timeout_s: float = WAIT_S) -> None:
    """Poll ``pred`` until true; fail after ``timeout_s`` naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what() if callable(what) else what}")
        time.sleep(0.002)


def new_keys() -> Keys:
    return Keys(f"acl{next(_rig_ids)}")


def override(cfg: zenoh.Config, values: dict[str, Any]) -> zenoh.Config:
    for key, value in values.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def config_json(path: Path, key: str) -> Any:
    return json.loads(make_config(config_file=path).get_json(key))


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def passwords(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A users file (user:password per line, mode 600) with fresh random passwords."""
    d = tmp_path_factory.mktemp("zenoh_users")
    pw = {u: secrets.token_hex(16) for u in USERS}
    path = d / "users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    path.chmod(0o600)
    return {"file": str(path), "pw": pw}


@dataclass
class Router:
    session: zenoh.Session
    endpoint: str

    def has_transport(self, zid: str) -> bool:
        return any(str(t.zid) == zid for t in self.session.info.transports())


def open_router(path: Path, endpoint: str, values: dict[str, Any]) -> zenoh.Session:
    cfg = override(make_config(config_file=path), {"listen/endpoints": [endpoint], **values})
    check_config(cfg)  # the overrides keep it loopback-only, multicast off
    return zenoh.open(cfg)


@pytest.fixture(scope="module")
def acl_router(passwords: dict[str, Any]) -> Iterator[Router]:
    """The shipped ACL router on a free loopback port with the test's users file."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_router(ROUTER_ACL, endpoint, {"transport/auth/usrpwd/dictionary_file": passwords["file"]})
    try:
        yield Router(session, endpoint)
    finally:
        session.close()


class Sessions:
    """Opens client sessions; the fixture closes whichever are still open."""

    def __init__(self) -> None:
        self._open: list[zenoh.Session] = []

    def open(self, cfg: zenoh.Config) -> zenoh.Session:
        s = zenoh.open(cfg)
        self._open.append(s)
        return s

    def close(self, s: zenoh.Session) -> None:
        if not s.is_closed():
            s.close()

    def close_all(self) -> None:
        for s in reversed(self._open):
            try:
                self.close(s)
            except zenoh.ZError:
                pass


@pytest.fixture
def sessions() -> Iterator[Sessions]:
    ss = Sessions()
    try:
        yield ss
    finally:
        ss.close_all()


def client_config(template: Path, endpoint: str, user: str | None, password: str | None,
                  extra: dict[str, Any] | None = None) -> zenoh.Config:
    values: dict[str, Any] = {"connect/endpoints": [endpoint]}
    if user is not None:
        values["transport/auth/usrpwd/user"] = user
    if password is not None:
        values["transport/auth/usrpwd/password"] = password
    cfg = override(make_config(config_file=template), {**values, **(extra or {})})
    check_config(cfg)
    return cfg


@pytest.fixture
def login(acl_router: Router, passwords: dict[str, Any], sessions: Sessions) -> Callable[[str], zenoh.Session]:
    """``login(user)``: a client session from the shipped client template, logged in as ``user``."""

    def _login(user: str) -> zenoh.Session:
        return sessions.open(client_config(CLIENT_ACL, acl_router.endpoint, user, passwords["pw"][user]))

    return _login


class Probe:
    """In a gateway session: records puts/deletes on the MRU key and queries on the
    command keys in one list, in arrival order; answers each query ``{"accepted": true}``."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._lock = threading.Lock()
        self.events: list[tuple[str, Any]] = []
        self._sub = session.declare_subscriber(keys.mru, zenoh.handlers.Callback(self._on_sample, indirect=False))
        self._qbl = session.declare_queryable(keys.cmd_all, zenoh.handlers.Callback(self._on_query, indirect=False))

    @staticmethod
    def _decode(zbytes: zenoh.ZBytes | None) -> Any:
        data = zbytes.to_bytes() if zbytes is not None else b""
        try:
            return decode_json(data, "application/json")
        except ValueError:
            return data

    def _record(self, event: tuple[str, Any]) -> None:
        with self._lock:
            self.events.append(event)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        self._record((kind, self._decode(sample.payload) if kind == "put" else str(sample.key_expr)))

    def _on_query(self, query: zenoh.Query) -> None:
        self._record(("query", self._decode(query.payload)))
        try:
            query.reply(query.key_expr, encode_json({"accepted": True, "probe": True}), encoding=_JSON)
        finally:
            query.drop()

    def snapshot(self) -> list[tuple[str, Any]]:
        with self._lock:
            return list(self.events)


def wait_routed(router: Router, keys: Keys) -> None:
    """Wait until the router knows a subscriber on the MRU key and a queryable on the
    command keys (the gateway's declarations have been processed), so that what a
    sender writes next is routed, or refused, by the ACL and not lost for want of a route."""
    pub = router.session.declare_publisher(keys.mru)
    querier = router.session.declare_querier(keys.cmd("stop"))
    try:
        def matching(entity: Any) -> bool:
            status = entity.matching_status
            return bool(getattr(status, "matching", status))

        wait_until(lambda: matching(pub) and matching(querier), "the router sees the gateway's subscriber and queryable")
    finally:
        querier.undeclare()
        pub.undeclare()


def fence(router: Router, sender: zenoh.Session, sessions: Sessions, keys: Keys, probe: Probe) -> list:
    """Close ``sender``, wait until the router has dropped its transport (so it has
    handled all ``sender`` sent), put a fence sample from the router, wait for it at the
    probe, and return the probe's events before the fence."""
    zid = str(sender.info.zid())
    sessions.close(sender)
    wait_until(lambda: not router.has_transport(zid), f"router still has the transport of {zid}")
    token = secrets.token_hex(8)
    router.session.put(keys.mru, encode_json({"fence": token}), encoding=_JSON)
    marker = ("put", {"fence": token})
    wait_until(lambda: marker in probe.snapshot(), "the fence sample at the probe")
    events = probe.snapshot()
    return events[:events.index(marker)]


# --------------------------------------------------------------------------- the shipped files
def test_shipped_zenoh_configs_are_loopback_only_without_multicast() -> None:
    assert {p.name for p in SHIPPED} >= {ROUTER_ACL.name, ROUTER_ACL_TLS.name, CLIENT_ACL.name, CLIENT_ACL_TLS.name}
    for path in SHIPPED:
        cfg = make_config(config_file=path)  # refuses multicast on or a non-loopback listen
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, path.name
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False, path.name
        mode = json.loads(cfg.get_json("mode"))
        field = "listen/endpoints" if mode == "router" else "connect/endpoints"
        endpoints = json.loads(cfg.get_json(field))
        loopback = [re.fullmatch(r"(tcp|tls)/127\.0\.0\.1:7447", ep) for ep in endpoints]
        assert endpoints and all(loopback), (path.name, endpoints)


def _acl_allows(acl: dict, user: str, message: str, flow: str, key: str) -> bool:
    """What the ACL decides for ``user`` (a model of Zenoh's rule: explicit deny > allow > default)."""
    subjects = {s["id"] for s in acl["subjects"] if user in (s.get("usernames") or [])}
    rule_ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    decisions = {r["permission"] for r in acl["rules"] if r["id"] in rule_ids and message in r["messages"]
                 and flow in (r.get("flows") or ["ingress", "egress"])
                 and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])}
    if "deny" in decisions:
        return False
    return "allow" in decisions or acl["default_permission"] == "allow"


def test_router_configs_name_who_may_write_what() -> None:
    acl = config_json(ROUTER_ACL, "access_control")
    assert config_json(ROUTER_ACL_TLS, "access_control") == acl, "the two router files' ACLs differ"
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    for path in (ROUTER_ACL, ROUTER_ACL_TLS):
        assert config_json(path, "transport/auth/usrpwd/dictionary_file"), path.name

    def who(message: str, flow: str, key: str) -> set[str]:
        return {u for u in USERS if _acl_allows(acl, u, message, flow, key)}

    k = Keys("lab1")
    assert who("put", "ingress", k.mru) == {"mru"}
    assert who("query", "ingress", k.cmd("mode")) == {"operator"}
    assert who("query", "egress", k.cmd("stop")) == {"gateway"}
    assert who("declare_queryable", "ingress", k.cmd_all) == {"gateway"}
    assert who("reply", "ingress", k.cmd("mode")) == {"gateway"}
    assert who("put", "ingress", k.state) == who("put", "ingress", k.health) == {"gateway"}
    assert who("put", "ingress", f"{k.prefix}/tracker") == {"tracker"}
    assert who("liveliness_token", "ingress", k.alive) == {"gateway"}
    assert who("put", "egress", k.mru) == {"gateway", "operator", "monitor"}
    for key in (k.mru, k.state, k.health, k.cmd("mode"), f"{k.prefix}/tracker", f"{k.prefix}/other", "@/x/router"):
        assert who("delete", "ingress", key) == set(), key
    for key in (k.cmd("mode"), f"{k.prefix}/other", "@/x/router", "hil/lab1"):
        assert who("put", "ingress", key) == set(), key
        assert who("query", "ingress", key) <= {"operator"}, key


# --------------------------------------------------------------------------- authentication
@pytest.mark.parametrize("user, password", [(None, None), ("operator", "wrong password"), ("stranger", "x"),
                                            ("mru", None)],
                         ids=["no-login", "wrong-password", "unknown-user", "no-password"])
def test_router_refuses_sessions_without_a_valid_login(acl_router: Router, passwords: dict[str, Any],
                                                        sessions: Sessions, user: str | None,
                                                        password: str | None) -> None:
    # not from the template, whose placeholder login cannot be removed, only replaced
    cfg = make_config("client", connect=[acl_router.endpoint])
    override(cfg, ONE_ATTEMPT)
    if user is not None:
        override(cfg, {"transport/auth/usrpwd/user": user})
    if password is not None:
        override(cfg, {"transport/auth/usrpwd/password": password})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        sessions.open(cfg)
    ok = sessions.open(client_config(CLIENT_ACL, acl_router.endpoint, "monitor", passwords["pw"]["monitor"]))
    assert not ok.is_closed()


def test_router_does_not_start_without_its_users_file(tmp_path: Path) -> None:
    with pytest.raises(zenoh.ZError, match="dictionary file"):
        s = open_router(ROUTER_ACL, f"tcp/127.0.0.1:{free_tcp_port()}",
                        {"transport/auth/usrpwd/dictionary_file": str(tmp_path / "missing.txt")})
        s.close()


# --------------------------------------------------------------------------- authorised paths
def test_named_mru_publisher_reaches_the_gateway(login: Callable[[str], zenoh.Session]) -> None:
    keys = new_keys()
    got: list[dict] = []
    sub = Subscriber(login("gateway"), keys.mru, lambda d, info: got.append(d))
    pub = Publisher(login("mru"), keys.mru)
    try:
        wait_until(lambda: pub.matching, "the MRU publisher sees the gateway's subscriber")
        for seq in range(5):
            pub.put({"t_s": 0.01 * seq, "seq": seq, "heave_m": 0.1, "heave_rate_m_s": 0.0,
                     "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0})
        wait_until(lambda: len(got) == 5, lambda: f"5 MRU samples at the gateway, got {len(got)}")
        assert [d["seq"] for d in got] == list(range(5))
        assert sub.rejected == 0 and pub.errors == 0
    finally:
        pub.close()
        sub.close()


def test_named_operator_commands_get_the_gateways_reply(acl_router: Router,
                                                        login: Callable[[str], zenoh.Session]) -> None:
    keys = new_keys()
    seen: list[tuple[str, dict]] = []
    gw = login("gateway")
    server = CommandServer(gw, keys, lambda name, args: (seen.append((name, args)), {"accepted": True})[1])
    sub = Subscriber(gw, keys.mru, lambda d, info: None)  # wait_routed also wants the MRU route
    try:
        wait_routed(acl_router, keys)
        reply = send_command(login("operator"), keys, "mode", {"mode": "hold"}, timeout_s=5.0)
        assert reply == {"accepted": True}
        assert seen == [("mode", {"mode": "hold"})]
        assert server.malformed == 0 and server.reply_errors == 0
    finally:
        sub.close()
        server.close()


def test_gateway_telemetry_and_liveliness_reach_operator_and_monitor(login: Callable[[str], zenoh.Session]) -> None:
    keys = new_keys()
    watchers = {u: login(u) for u in ("operator", "monitor")}
    got: dict[str, list] = {f"{u} {k}": [] for u in watchers for k in ("state", "health")}
    alive: dict[str, list[bool]] = {u: [] for u in watchers}
    closers: list[Callable[[], None]] = []
    try:
        for u, s in watchers.items():
            for k, key in (("state", keys.state), ("health", keys.health)):
                closers.append(Subscriber(s, key, lambda d, info, n=f"{u} {k}": got[n].append(d)).close)
            closers.append(watch_alive(s, keys, alive[u].append).close)
        gw = login("gateway")
        token = declare_alive(gw, keys)
        closers.append(token.undeclare)
        state, health = Publisher(gw, keys.state), Publisher(gw, keys.health)
        closers += [state.close, health.close]
        wait_until(lambda: state.matching and health.matching, "the gateway sees both watchers")
        state.put({"seq": 1})
        health.put({"event": "started"})
        wait_until(lambda: all(got.values()), lambda: f"state and health at both watchers: {got}")
        wait_until(lambda: all(alive.values()), lambda: f"the gateway's token at both watchers: {alive}")
        assert all(v == [{"seq": 1}] for n, v in got.items() if n.endswith("state"))
        assert all(v == [True] for v in alive.values())
    finally:
        for close in reversed(closers):
            close()


# --------------------------------------------------------------------------- refusals
# who may do what, as the probe must see it
_EXPECT = {user: {"mru_puts": user == "mru", "command": user == "operator"} for user in USERS}


@pytest.mark.parametrize("user", USERS)
def test_only_the_named_roles_write_mru_and_commands(acl_router: Router, login: Callable[[str], zenoh.Session],
                                                     sessions: Sessions, user: str) -> None:
    """``user`` puts 20 MRU samples, deletes the key, and sends a command. Only ``mru``'s
    puts and ``operator``'s command may arrive; the delete never does (no role has it)."""
    keys = new_keys()
    probe = Probe(login("gateway"), keys)
    wait_routed(acl_router, keys)
    sender = login(user)
    for seq in range(20):
        sender.put(keys.mru, encode_json({"from": user, "seq": seq}), encoding=_JSON)
    sender.delete(keys.mru)
    try:
        reply: dict | None = send_command(sender, keys, "stop", {"from": user}, timeout_s=2.0)
    except TimeoutError:
        reply = None
    before_fence = fence(acl_router, sender, sessions, keys, probe)

    puts = [e for e in before_fence if e[0] == "put"]
    queries = [e for e in before_fence if e[0] == "query"]
    assert [e for e in before_fence if e[0] == "delete"] == []
    if _EXPECT[user]["mru_puts"]:
        assert puts == [("put", {"from": user, "seq": seq}) for seq in range(20)]
    else:
        assert puts == [], f"{user}'s MRU puts reached the gateway"
    if _EXPECT[user]["command"]:
        assert reply == {"accepted": True, "probe": True}
        assert queries == [("query", {"from": user})]
    else:
        assert reply is None, f"{user}'s command got a reply: {reply}"
        assert queries == [], f"{user}'s command reached the gateway"


def test_intruder_sees_nothing_of_the_rig(login: Callable[[str], zenoh.Session]) -> None:
    """A valid login outside the ACL connects, but receives no telemetry and no token."""
    keys = new_keys()
    intruder, monitor = login("intruder"), login("monitor")
    got: dict[str, list] = {"intruder": [], "monitor": []}
    alive: list[bool] = []
    subs = [Subscriber(intruder, keys.state, lambda d, info: got["intruder"].append(d)),
            Subscriber(monitor, keys.state, lambda d, info: got["monitor"].append(d))]
    watch = watch_alive(intruder, keys, alive.append)
    gw = login("gateway")
    token = declare_alive(gw, keys)
    pub = Publisher(gw, keys.state)
    try:
        wait_until(lambda: pub.matching, "the gateway sees the monitor")
        pub.put({"seq": 1})
        # the router forwards to both watchers at once; the monitor's copy bounds the wait
        wait_until(lambda: got["monitor"], "state at the monitor")
        replies = list(intruder.liveliness().get(keys.alive, timeout=2.0))
        assert [r for r in replies if r.ok is not None] == []
        assert got["intruder"] == [] and alive == []
    finally:
        pub.close()
        token.undeclare()
        watch.close()
        for s in subs:
            s.close()


# --------------------------------------------------------------------------- TLS
@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """A CA, a router certificate for 127.0.0.1/localhost, client certificates with
    common names mru/operator/gateway, and an unrelated CA; PEM files, keys mode 600."""
    x509 = pytest.importorskip("cryptography.x509", reason="the cryptography package makes the test certificates")
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = tmp_path_factory.mktemp("zenoh_pki")
    now = datetime.datetime.now(datetime.UTC)
    out: dict[str, str] = {}

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write(label: str, key: Any, cert: Any) -> None:
        kp, cp = d / f"{label}.key", d / f"{label}.pem"
        kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()))
        kp.chmod(0o600)
        cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out[f"{label}_key"], out[f"{label}_cert"] = str(kp), str(cp)

    def builder(subject: str, issuer: Any, key: Any) -> Any:
        return (x509.CertificateBuilder().subject_name(name(subject)).issuer_name(issuer).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(hours=1))
                .not_valid_after(now + datetime.timedelta(days=2)))

    def ca(label: str) -> tuple[Any, Any]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (builder(f"heave-hil test {label}", name(f"heave-hil test {label}"), key)
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                             content_commitment=False, key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
                .sign(key, hashes.SHA256()))
        write(label, key, cert)
        return key, cert

    ca_key, ca_cert = ca("ca")
    ca("other_ca")
    for cn in ("router", "mru", "operator", "gateway"):
        key = ec.generate_private_key(ec.SECP256R1())
        server = cn == "router"
        sans = ([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))] if server
                else [x509.DNSName(cn)])
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        cert = (builder(cn, ca_cert.subject, key)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .sign(ca_key, hashes.SHA256()))
        write(cn, key, cert)
    return out


_UNSUPPORTED = re.compile(r"(?i)unsupported|not supported|unknown protocol|no such protocol")


def open_tls_router(values: dict[str, Any]) -> tuple[zenoh.Session, str]:
    """The shipped TLS router on a free port with ``values`` over it; skips the test
    if this Zenoh build cannot listen on tls/ at all."""
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    try:
        return open_router(ROUTER_ACL_TLS, endpoint, values), endpoint
    except zenoh.ZError as exc:
        if _UNSUPPORTED.search(str(exc)):
            pytest.skip(f"the installed Zenoh (eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}) "
                        f"cannot listen on tls/: {exc}")
        raise


@pytest.fixture(scope="module")
def tls_router(pki: dict[str, str], passwords: dict[str, Any]) -> Iterator[Router]:
    session, endpoint = open_tls_router({"transport/link/tls/listen_certificate": pki["router_cert"],
                                         "transport/link/tls/listen_private_key": pki["router_key"],
                                         "transport/auth/usrpwd/dictionary_file": passwords["file"]})
    try:
        yield Router(session, endpoint)
    finally:
        session.close()


def test_tls_link_carries_samples_and_commands_with_the_acl(tls_router: Router, pki: dict[str, str],
                                                            passwords: dict[str, Any], sessions: Sessions) -> None:
    def tls_login(user: str) -> zenoh.Session:
        return sessions.open(client_config(CLIENT_ACL_TLS, tls_router.endpoint, user, passwords["pw"][user],
                                           {"transport/link/tls/root_ca_certificate": pki["ca_cert"]}))

    keys = new_keys()
    probe = Probe(tls_login("gateway"), keys)
    wait_routed(tls_router, keys)
    mru, op = tls_login("mru"), tls_login("operator")
    links = tls_router.session.info.links()
    assert links and all(link.src.startswith("tls/") for link in links), [link.src for link in links]
    mru.put(keys.mru, encode_json({"from": "mru"}), encoding=_JSON)
    op.put(keys.mru, encode_json({"from": "operator"}), encoding=_JSON)
    reply = send_command(op, keys, "stop", {"from": "operator"}, timeout_s=5.0)
    assert reply == {"accepted": True, "probe": True}
    before = fence(tls_router, op, sessions, keys, probe)
    assert ("put", {"from": "operator"}) not in before
    wait_until(lambda: ("put", {"from": "mru"}) in probe.snapshot(), "the MRU sample over TLS")


@pytest.mark.parametrize("case", ["other-ca", "no-ca", "plain-tcp"])
def test_tls_router_refuses_clients_that_cannot_verify_it(tls_router: Router, pki: dict[str, str],
                                                          passwords: dict[str, Any], sessions: Sessions,
                                                          case: str) -> None:
    """With the wrong CA, with only the system's CAs, or over plain tcp/: no session."""
    pw = passwords["pw"]["operator"]
    bound = ONE_ATTEMPT
    if case == "other-ca":
        cfg = client_config(CLIENT_ACL_TLS, tls_router.endpoint, "operator", pw,
                            {**bound, "transport/link/tls/root_ca_certificate": pki["other_ca_cert"]})
    elif case == "no-ca":  # root_ca_certificate unset: Zenoh falls back to the system's roots
        cfg = client_config(CLIENT_ACL, tls_router.endpoint, "operator", pw, bound)
    else:
        cfg = client_config(CLIENT_ACL, tls_router.endpoint.replace("tls/", "tcp/"), "operator", pw, bound)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        sessions.open(cfg)


def test_mutual_tls_certificate_common_names_identify_the_roles(pki: dict[str, str], passwords: dict[str, Any],
                                                                sessions: Sessions) -> None:
    """The alternative to logins: mTLS, and ACL subjects by certificate common name
    (the shipped rules and policies, the subjects' usernames replaced by
    cert_common_names). A client without a certificate from the CA cannot connect."""
    acl = config_json(ROUTER_ACL_TLS, "access_control")
    acl["subjects"] = [{"id": s["id"], "cert_common_names": s["usernames"]} for s in acl["subjects"]]
    session, endpoint = open_tls_router({"transport/link/tls/listen_certificate": pki["router_cert"],
                                         "transport/link/tls/listen_private_key": pki["router_key"],
                                         "transport/link/tls/enable_mtls": True,
                                         "transport/link/tls/root_ca_certificate": pki["ca_cert"],
                                         "transport/auth/usrpwd/dictionary_file": passwords["file"],
                                         "access_control": acl})
    try:
        router = Router(session, endpoint)

        def cert_login(cert: str | None, user: str = "monitor", bound: bool = False,
                       mtls: bool = True) -> zenoh.Session:
            extra: dict[str, Any] = {"transport/link/tls/root_ca_certificate": pki["ca_cert"],
                                     "transport/link/tls/enable_mtls": mtls}
            if cert is not None:
                extra["transport/link/tls/connect_certificate"] = pki[f"{cert}_cert"]
                extra["transport/link/tls/connect_private_key"] = pki[f"{cert}_key"]
            if bound:
                extra.update(ONE_ATTEMPT)
            # the login is the same for all: only the certificate tells the roles apart here
            return sessions.open(client_config(CLIENT_ACL_TLS, endpoint, user, passwords["pw"][user], extra))

        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            cert_login(None, bound=True)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):  # has one, but does not present it
            cert_login("operator", bound=True, mtls=False)
        keys = new_keys()
        probe = Probe(cert_login("gateway"), keys)
        assert [link.auth_identifier for link in session.info.links()] == ["gateway"]
        wait_routed(router, keys)
        for cert in ("operator", "mru"):  # operator's puts are refused, mru's arrive
            sender = cert_login(cert)
            sender.put(keys.mru, encode_json({"cert": cert}), encoding=_JSON)
            before = fence(router, sender, sessions, keys, probe)
            assert (("put", {"cert": cert}) in before) == (cert == "mru"), (cert, before)
    finally:
        sessions.close_all()
        session.close()
