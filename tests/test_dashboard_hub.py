"""The dashboard without a browser: the hub's server-side decimation (min/max per push
period, peaks kept), its bounded memory over an hour of telemetry, the refusal
predictions, and the HTTP server (static files from the package, SSE frames,
commands as Zenoh queries with the gateway's reply) on loopback with a Zenoh router
and a stand-in command queryable.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
import urllib.error
import urllib.request

import pytest
import zenoh

from hil.link import zenoh_link as zl
from hil.link.commands import CommandServer
from hil.tools.dashboard import DashboardServer, check_host
from hil.tools.dashboard.hub import COMMANDS_KEPT, FRAMES_KEPT, HEALTH_KEPT, DashboardHub, Limits, predict_refusals
from simulated_bus.system import wait_for

_ids = itertools.count()


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def st(t: float, ex_m: float = 0.0, **kw) -> dict:
    d = {"t_s": t, "mode": "compensate", "safe": False, "stopped": False, "faults": [],
         "q": [1.9, 1.6, 0.1], "error_earth_m": [ex_m, 0.0], "mru": {"heave_m": 0.01, "pitch_rad": 0.0},
         "mru_age_s": 0.004, "u_cmd": [0.0, 0.0, 0.0], "spool_actual": [0.0, 0.0, 0.0],
         "pa_pa": [1e6, 1e6, 1e6], "pb_pa": [1e6, 1e6, 1e6], "ps_pa": 1.4e7,
         "loop": {"cycles": int(t * 500), "overruns": 0, "skipped": 0, "incomplete": 0, "nonfinite": 0},
         "bus": {"frames": int(t * 4500), "late_tpdos": 0, "missing_tpdos": 0}}
    d.update(kw)
    return d


def test_decimation_keeps_min_and_max_of_each_period_in_time_order():
    clock = FakeClock()
    hub = DashboardHub(Limits(), window_s=30.0, push_hz=20.0, clock=clock)
    # one push period of 5 samples with a spike: min at t=0.01, max (the spike) at t=0.03
    for t, e in ((0.00, 0.001), (0.01, -0.002), (0.02, 0.0), (0.03, 0.009), (0.04, 0.001)):
        hub.on_state(st(100.0 + t, e))
    f = hub.tick()
    assert f["points"]["err_x_mm"] == [[100.01, pytest.approx(-2.0)], [100.03, pytest.approx(9.0)]]
    assert f["state"]["t_s"] == 100.04
    assert hub.tick()["points"] == {}                   # nothing new: nothing sent again
    hub.on_state(st(100.05, 0.004))
    assert hub.tick()["points"]["err_x_mm"] == [[100.05, pytest.approx(4.0)]]   # one sample: one point
    assert [p[0] for p in hub.snapshot()["series"]["err_x_mm"]] == [100.01, 100.03, 100.05]


def test_null_values_are_not_plotted():
    hub = DashboardHub(Limits(), clock=FakeClock())
    hub.on_state(st(1.0, error_earth_m=[None, None], mode="idle"))
    f = hub.tick()
    assert "err_x_mm" not in f["points"] and "heave_mm" in f["points"]


def test_memory_is_bounded_over_a_long_run():
    """Eight windows of 20 Hz pushes of 100 Hz telemetry (4 min; every container is bounded by
    count or by the window, so more of the same adds nothing), with health events and command
    replies each well past what is kept: every series holds one window, the rest their last N."""
    clock = FakeClock()
    window_s, push_hz = 30.0, 20.0
    hub = DashboardHub(Limits(), window_s=window_s, push_hz=push_hz, clock=clock)
    periods = round(8 * window_s * push_hz)
    every = periods // (2 * max(HEALTH_KEPT, COMMANDS_KEPT))            # twice as many as kept
    t = 0.0
    for _period in range(periods):
        for _ in range(5):
            t += 0.01
            hub.on_state(st(t, 1e-3 * math.sin(t)))
        if _period % every == 0:
            hub.on_health({"t_s": t, "event": "safe_state", "fault": f"x{_period}"})
            hub.on_command("stop", {}, {"accepted": True})
        clock.t = t
        hub.tick()
    assert periods // every >= 2 * HEALTH_KEPT and periods > 2 * FRAMES_KEPT
    snap = hub.snapshot()
    for name, pts in snap["series"].items():
        assert len(pts) <= window_s * push_hz * 2 + 8, name
        assert pts[-1][0] - pts[0][0] <= window_s + 1e-9        # the window, no more
        assert pts[-1][0] - pts[0][0] >= window_s - 1.0, name   # and all of it
        assert t - 0.05 < pts[-1][0] <= t                      # up to the last push period
    assert len(hub.frames) == FRAMES_KEPT
    assert len(snap["health"]) == HEALTH_KEPT and len(snap["commands"]) == COMMANDS_KEPT
    assert snap["health"][-1]["fault"] == f"x{(periods - 1) // every * every}"     # the newest kept
    assert hub.rates["cycles"] == pytest.approx(500.0, rel=1e-6)     # from the counters' slope


def test_refusal_predictions_mirror_the_gateway():
    ok = st(1.0)
    assert predict_refusals(ok, True, 0.05) == {k: None for k in ("idle", "hold", "compensate", "stop", "reset")}
    p = predict_refusals({**ok, "stopped": True, "mode": "idle"}, True, 0.05)
    assert p["compensate"] == p["hold"] == p["idle"] == "stop is latched: send reset first"    # hil/gateway/loop.py's text
    assert p["stop"] is None and p["reset"] is None
    p = predict_refusals({**ok, "safe": True, "faults": ["encoder1 silent"]}, True, 0.05)
    assert p["hold"] == "in the safe state: send reset first (encoder1 silent)" and p["idle"] is None
    p = predict_refusals({**ok, "mru_age_s": 0.2}, True, 0.05)
    assert p["compensate"] == "no fresh MRU sample: compensation needs the feed" and p["hold"] is None
    assert all("not running" in v for v in predict_refusals(ok, False, 0.05).values())


def test_check_host():
    assert check_host("127.0.0.1") == "127.0.0.1" and check_host("::1") == "::1"
    with pytest.raises(ValueError, match="'0.0.0.0' is not a loopback address"):
        check_host("0.0.0.0")
    assert check_host("0.0.0.0", allow_non_loopback=True) == "0.0.0.0"


# ------------------------------------------------------------------ the HTTP server on loopback
@pytest.fixture
def served(router):
    """A dashboard on a free port, a fake gateway (publisher, command queryable, token)."""
    keys = zl.Keys(f"dash{next(_ids)}")
    dash_s = zenoh.open(zl.make_config("client", port=router))
    gw_s = zenoh.open(zl.make_config("client", port=router))
    calls: list = []

    def handler(name: str, args: dict) -> dict:
        calls.append((name, args))
        if name == "mode" and args.get("mode") == "compensate":
            return {"accepted": False, "reason": "stop is latched: send reset first"}
        return {"accepted": True}

    dash = DashboardServer(dash_s, keys, port=0, push_hz=20.0)
    cmd = token = pub = None
    try:
        dash.start()
        cmd = CommandServer(gw_s, keys, handler)
        token = zl.declare_alive(gw_s, keys)
        pub = gw_s.declare_publisher(keys.state, encoding=zenoh.Encoding.APPLICATION_JSON,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        yield dash, pub, calls
    finally:
        for closer in (lambda: pub and pub.undeclare(), lambda: token and token.undeclare(),
                       lambda: cmd and cmd.close(), dash.close, gw_s.close, dash_s.close):
            closer()


def _get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, "", b""


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def test_static_files_come_from_the_package(served):
    dash, _, _ = served
    code, ctype, body = _get(dash.url)
    assert code == 200 and ctype.startswith("text/html") and b"/static/dashboard.js" in body
    for src in (b"/static/plot.js", b"/static/dashboard.js", b"/static/dashboard.css"):
        assert src in body
        code, _, data = _get(dash.url + src.decode().lstrip("/"))
        assert code == 200 and len(data) > 500
    assert b"http://" not in body and b"https://" not in body               # nothing fetched from elsewhere
    assert _get(dash.url + "static/../server.py")[0] == 404
    assert _get(dash.url + "nothing")[0] == 404


def test_events_stream_frames_with_the_published_values(served):
    dash, pub, _ = served
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            pub.put(zl.encode_json(st(time.time(), 1e-3 * (i % 7))))
            i += 1
            time.sleep(0.01)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    events = []
    try:
        assert wait_for(lambda: dash.hub.alive is True, 10)     # the token's history can come after samples
        with urllib.request.urlopen(dash.url + "events", timeout=10) as r:
            assert r.headers["Content-Type"] == "text/event-stream"
            name = None
            while len(events) < 25:
                line = r.readline().decode().rstrip("\n")
                if line.startswith("event: "):
                    name = line[7:]
                elif line.startswith("data: "):
                    events.append((name, json.loads(line[6:])))
    finally:
        stop.set()
        th.join(2)
    assert events[0][0] == "snapshot" and all(n == "frame" for n, _ in events[1:])
    seqs = [d["seq"] for _, d in events[1:]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))                 # none skipped
    pts = [p for _, d in events[1:] for p in d["points"].get("err_x_mm", [])]
    assert pts and all(any(abs(v - k) < 1e-9 for k in range(7)) for _, v in pts)
    assert events[-1][1]["alive"] is True


def test_commands_go_to_the_gateway_and_the_reply_comes_back(served):
    dash, _, calls = served
    assert _post(dash.url + "api/cmd/stop", {}) == {"accepted": True}
    assert _post(dash.url + "api/cmd/mode", {"mode": "compensate"}) == {
        "accepted": False, "reason": "stop is latched: send reset first"}
    assert calls == [("stop", {}), ("mode", {"mode": "compensate"})]
    r = _post(dash.url + "api/cmd/launch", {})
    assert r["accepted"] is False and "unknown command 'launch'" in r["reason"]
    assert len(calls) == 2                                              # never sent
    snap = json.loads(_get(dash.url + "api/snapshot")[2])
    assert [c["command"] for c in snap["commands"]] == ["stop", "mode", "launch"]


def test_a_command_without_a_gateway_says_so(router):
    keys = zl.Keys(f"dash{next(_ids)}")
    s = zenoh.open(zl.make_config("client", port=router))
    try:
        with DashboardServer(s, keys, port=0) as dash:
            r = _post(dash.url + "api/cmd/reset", {})
    finally:
        s.close()
    assert r["accepted"] is False and "no reply from the gateway" in r["reason"]
