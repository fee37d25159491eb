"""Recordings (hil record / hil demo) -> summary and time series (hil report), and the
monitor's rendering, on synthetic samples with known answers."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from hil.core.params import default_config
from hil.tools.monitor import MonitorView, render, sparkline
from hil.tools.recording import TIMESERIES_COLUMNS, load_recording, summarize, to_timeseries

M = default_config().manipulator
TARGET = [0.5, 1.0]


def state(t, mode="compensate", safe=False, err=(0.001, -0.002)):
    return {"t_s": t, "mode": mode, "safe": safe, "stopped": False, "faults": [], "q": [1.9, 1.6, 0.1],
            "qd": [0, 0, 0], "pa_pa": [5e6, 5e6, 5e6], "pb_pa": [4e6, 4e6, 4e6], "ps_pa": 1.4e7,
            "u_cmd": [0.1, 0.0, 1.0 if t > 1008.0 else 0.0], "spool_actual": [0, 0, 0],
            "tool_base_m": [0.6, 1.1], "tool_earth_m": [TARGET[0] + err[0], TARGET[1] + err[1]],
            "target_earth_m": TARGET, "x_ref_base_m": [0.6, 1.1], "error_earth_m": list(err),
            "mru": {"heave_m": 0.05 * math.sin(t), "heave_rate_m_s": 0.0, "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0},
            "mru_age_s": 0.005, "loop": {"cycles": 1, "overruns": 0, "incomplete": 0}}


@pytest.fixture
def recording(tmp_path):
    p = tmp_path / "telemetry.jsonl"
    lines = []
    for k in range(1000):                       # 10 s at 100 Hz: 1 s idle, then compensate
        t = 1000.0 + 0.01 * k
        lines.append({"key": "hil/r/state", "rx_s": t, "data": state(t, "idle" if k < 100 else "compensate")})
        # the tracker sees 3 mm of error in X, constant
        lines.append({"key": "hil/r/tracker", "rx_s": t, "data": {
            "t_s": t, "tool_earth_m": [TARGET[0] + 0.003, TARGET[1]], "heave_m": 0.04, "pitch_rad": 0.0,
            "q": [1.9, 1.6, 0.1], "spool": [0, 0, 0]}})
        if k % 2 == 0:
            lines.append({"key": "hil/r/mru", "rx_s": t, "data": {"t_s": t, "seq": k}})
    text = "\n".join(json.dumps(x) for x in lines) + "\nnot json\n"
    p.write_text(text, encoding="utf-8")
    return p


def test_summary_uses_the_tracker_after_the_ramp(recording):
    s = summarize(load_recording(recording), M.q_min, M.q_max, ramp_s=3.0)
    assert s["error_source"] == "tracker"
    assert s["duration_s"] == pytest.approx(8.99 - 3.0, abs=0.02)
    assert s["error_rms_mm"] == pytest.approx(3.0, rel=1e-6)
    assert s["heave_rms_mm"] == pytest.approx(40.0, rel=1e-6)
    assert s["error_ratio"] == pytest.approx(3.0 / 40.0, rel=1e-6)
    assert s["mru_rate_hz"] == pytest.approx(50.0, rel=0.01)
    assert s["min_limit_margin"] == pytest.approx([1.9 - 1.1, 2.2 - 1.6, 0.1], abs=1e-9)
    # window 1004.0 .. 1009.99 s (compensate from 1001 s, 3 s ramp); u3 = 1 (saturated) after 1008 s
    assert s["spool_saturated_frac"] == pytest.approx(1.99 / 5.99, abs=0.01)


def test_no_compensation_is_reported_not_invented(tmp_path):
    p = tmp_path / "idle.jsonl"
    p.write_text("\n".join(json.dumps({"key": "hil/r/state", "rx_s": t, "data": state(t, "idle")})
                           for t in range(10)), encoding="utf-8")
    s = summarize(load_recording(p), M.q_min, M.q_max)
    assert "error" in s and "error_rms_mm" not in s


def test_timeseries_and_report_cli(recording, tmp_path):
    data = to_timeseries(load_recording(recording))
    assert data.shape == (1000, len(TIMESERIES_COLUMNS))
    ex = data[:, TIMESERIES_COLUMNS.index("err_x_m")]
    assert ex[500] == pytest.approx(0.003, abs=1e-12)       # from the tracker while compensating
    out = tmp_path / "rep"
    proc = subprocess.run([sys.executable, "-m", "hil", "report", str(recording), "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["error_rms_mm"] == pytest.approx(3.0, rel=1e-6)
    assert (out / "fig11_error.png").read_bytes()[:4] == b"\x89PNG"


def test_monitor_render_and_sparkline():
    v = MonitorView()
    assert "no state sample yet" in render(v, "r")
    v.on_alive(True)
    for k in range(20):
        v.on_state(state(1000.0 + 0.1 * k, err=(0.001 * k, 0.0)))
    v.on_health({"event": "safe_state", "fault": "mru: feed stale (60 ms > 50 ms)"})
    text = render(v, "r")
    assert "gateway ALIVE" in text and "mode compensate" in text
    assert "|e|  19.000 mm" in text and "health safe_state: mru: feed stale" in text
    assert sparkline([0.0, 0.5, 1.0]) == " ▄█"
    assert sparkline([float("nan"), 1.0]) == " █"


def test_monitor_once_waits_for_the_gateway_token_that_comes_after_the_samples(monkeypatch):
    """``hil monitor --once``: the token's history can arrive after the first state samples
    on a loaded machine; one view waits for both (at most ONCE_WAIT_S), so a live gateway
    is never printed as ``gateway unknown``. With no token at all it prints unknown when
    the wait ends. Zenoh replaced by fakes that deliver in that order."""
    import io
    import threading

    from hil.tools import monitor

    class Sub:
        def __init__(self, session, key, cb):
            if key.endswith("/state"):
                for k in range(5):
                    cb(state(1000.0 + 0.1 * k, err=(0.001, 0.0)))

        def close(self):
            pass

    class Watch:
        def __init__(self, token_after_s):
            self.timer = None
            if token_after_s is not None:
                self.timer = threading.Timer(token_after_s, lambda: on_alive[0](True))
                self.timer.start()

        def close(self):
            if self.timer is not None:
                self.timer.cancel()

    on_alive: list = []
    token_after_s: list = [0.3]

    def watch_alive(session, keys, cb):
        on_alive[:] = [cb]
        return Watch(token_after_s[0])

    monkeypatch.setattr(monitor.zl, "Subscriber", Sub)
    monkeypatch.setattr(monitor.zl, "watch_alive", watch_alive)
    monkeypatch.setattr(monitor, "ONCE_WAIT_S", 1.0)
    out = io.StringIO()
    assert monitor.run_monitor(None, "r", interval_s=0.0, once=True, out=out) == 0
    assert "gateway ALIVE" in out.getvalue(), out.getvalue()
    token_after_s[0] = None                                     # no gateway: unknown after the wait
    out = io.StringIO()
    assert monitor.run_monitor(None, "r", interval_s=0.0, once=True, out=out) == 0
    assert "gateway unknown" in out.getvalue() and "mode compensate" in out.getvalue(), out.getvalue()
