"""The dashboard in a real browser: Debian's Chromium (/usr/bin/chromium), headless,
driven by Playwright (no browser downloaded), against the whole system on loopback
(simulated_bus.system.System: router, virtual bus, simulated rig, platform,
gateway) and ``hil dashboard`` as its own process. Tests run in file order on one
system: live values that match the telemetry they came from (and a screenshot
during compensation), stop latched on the gateway (checked over Zenoh), compensate
refused with the gateway's reason, reset, and the gateway killed: gone on the page.
No assertion on how fast (updates a second, the time to show the gateway gone): those are
this machine's. Everything is stopped by its pid at the end, also on
failure. Without Chromium the module skips, saying so (.ci/install-browser installs it).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import pytest

from hil.link import zenoh_link as zl
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.system import System, wait_for
from tests.helpers import ready_idle

CHROMIUM = "/usr/bin/chromium"
if not os.access(CHROMIUM, os.X_OK):
    pytest.skip(f"browser tests need Debian's chromium at {CHROMIUM} (not installed; .ci/install-browser "
                "installs it)", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="browser tests need PyPI playwright (the test extra)")

RIG = "dash"
ROOT = Path(__file__).resolve().parent.parent
WAIT_MS = 30000        # upper bound of every wait on the page (this shared VM is loaded at times)
ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def _slow_heartbeats(text: str) -> str:
    """The rig file with the devices' heartbeats every 500 ms (the gateway's own stays 20 ms) and
    the gateway at 100 Hz: what these tests show does not depend on the rate, and a fifth of the
    product's 500 Hz leaves the processes a fifth of the work (the product's rate is the
    virtual-time tests' and bench/'s)."""
    text, n = re.subn(r"(?m)^heartbeat_ms = 100\b", "heartbeat_ms = 500", text)
    assert n == 7, f"rig file: {n} device heartbeats at 100 ms, not 7"
    text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", "rate_hz = 100.0", text, count=1)
    assert n == 1, "rig file: no gateway.rate_hz"
    return text


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash")
    # input checks far above a loaded machine's stalls (none of these tests is about them): a device
    # silent after 200 cycles (2 s at 100 Hz), no late-share check, the devices' heartbeats every 500 ms
    s = System(tmp, RIG, tolerant=True, record_frames=False, watch_bus=False,
               control={"loop": {"missing_cycles_fault": 200, "late_share_fault": 1.0}}, rig_edit=_slow_heartbeats)
    with s:
        port = zl.free_tcp_port()
        cmd = python_cmd("-m", "hil", "dashboard", "--port", str(port), "--rig-name", RIG, "--zenoh-port",
                         str(s.zenoh_port), "--config", str(s.config_path), "--rig", str(s.rig_path))
        with run_process(cmd, r"hil dashboard: http://127\.0\.0\.1:\d+/", 60.0) as dash:
            yield s, f"http://127.0.0.1:{port}/", tmp
        assert dash.stop(15.0) == 0, dash.lines[-5:]      # SIGTERM: a clean exit
    for name, p in s.procs.items():
        assert not p.alive(), f"{name} still running"


@pytest.fixture(scope="module")
def page(system):
    _, url, tmp = system
    with sync_api.sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(tmp / "chromium-profile"), executable_path=CHROMIUM,
                                                    headless=True, args=ARGS,
                                                    viewport={"width": 1400, "height": 1460})
        try:
            pg = ctx.new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.goto(url)
            until(pg, "() => window.hilDash && window.hilDash.snapshots > 0")
            yield pg
            assert errors == [], errors                  # no script error all along
        finally:
            ctx.close()


READOUTS = ("() => [document.getElementById('ro-t').dataset.t, "
            + ", ".join(f"document.getElementById('{i}').dataset.v" for i in ("ro-err-x", "ro-heave", "q0")) + "]")


def until(pg, js: str, arg=None) -> None:
    """Wait (bounded by WAIT_MS) until the page's ``js`` function is truthy, polled every
    50 ms (not on animation frames, which a loaded VM's renderer delivers late)."""
    pg.wait_for_function(js, arg=arg, timeout=WAIT_MS, polling=50)


def press(pg, sel: str) -> None:
    """Press the button: its click event, as a mouse click gives it. (Playwright's mouse click
    first waits for the element to be "stable" over two animation frames, which a loaded shared
    VM's renderer delivers seconds apart; the handler is the same.)"""
    box = pg.locator(sel).bounding_box()
    assert box is not None and box["width"] > 0, f"{sel} not visible"
    pg.locator(sel).dispatch_event("click", timeout=WAIT_MS)


def _attr(pg, sel: str, name: str) -> str:
    return pg.get_attribute(sel, name) or ""


def _state_at(op, t_s: float, timeout_s: float = 3.0) -> dict | None:
    """The operator's state sample with this ``t_s``. The page and the operator are two
    Zenoh subscribers: the page may show a sample a moment before the operator has it, so
    wait for it (bounded); None if it never comes."""
    def find() -> dict | None:
        with op.lock:
            return next((d for d in reversed(op.states) if d.get("t_s") == t_s), None)

    wait_for(lambda: find() is not None, timeout_s)
    return find()


def test_page_shows_live_telemetry_that_matches_zenoh(system, page, tmp_path):
    s, _, _ = system
    op = s.operator
    ready_idle(s)
    assert s.compensate(), op.last_state().get("faults")
    until(page, "() => document.getElementById('mode').dataset.mode === 'compensate'")
    seen = []
    for _ in range(2):
        until(page, "t => document.getElementById('ro-t').dataset.t !== t", seen[-1][0] if seen else "")
        seen.append(tuple(page.evaluate(READOUTS)))     # in one go: the page updates 20 times a second
        time.sleep(0.5)
    assert seen[0][0] != seen[1][0]                      # the values change
    for t, ex, heave, q1 in seen:                        # and are those of the sample with that t_s
        d = _state_at(op, float(t))
        assert d is not None, f"no state sample with t_s {t} on Zenoh"
        assert float(heave) == pytest.approx(1e3 * d["mru"]["heave_m"], rel=1e-12, abs=1e-12)
        assert float(q1) == pytest.approx(d["q"][0], rel=1e-12)
        if ex:
            assert float(ex) == pytest.approx(1e3 * d["error_earth_m"][0], rel=1e-12, abs=1e-12)
    # the plots: their newest point is a sample's value at that sample's time
    t_pt, v_pt = page.evaluate("() => hilDash.charts.error.last('err_x_mm')")
    d = _state_at(op, t_pt)
    assert d is not None and v_pt == pytest.approx(1e3 * d["error_earth_m"][0], rel=1e-12)
    # plot updates keep reaching the page and it keeps drawing them (counted by the page; how many a
    # second is this machine's: the rate is a figure, hil/dashboard notes), and it has no backlog:
    # it comes to show the hub's newest point of a moment ago (a bounded wait, not a time budget)
    f0, d0 = page.evaluate("() => [hilDash.frames, hilDash.charts.error.draws]")
    until(page, "([f, d]) => hilDash.frames > f && hilDash.charts.error.draws > d", [f0, d0])
    hub_t = page.evaluate("() => fetch('/api/snapshot').then(r => r.json()).then(s => s.series.err_x_mm.at(-1)[0])")
    until(page, "t => hilDash.charts.error.last('err_x_mm')[0] >= t", hub_t)
    # a screenshot during compensation once the error plot has some seconds of data
    until(page, "() => { const c = hilDash.charts.error.byKey.err_x_mm.ring; "
                           "return c.len > 0 && c.last()[0] - c.at(0)[0] > 6; }")
    assert op.last_state().get("mode") == "compensate"
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20000
    docs = ROOT / "docs"
    if docs.is_dir() and os.access(docs, os.W_OK):
        shutil.copyfile(shot, docs / "dashboard.png")   # the README's picture


def test_stop_latches_on_the_gateway_and_the_page_shows_it(system, page):
    s, _, _ = system
    op = s.operator
    ready_idle(s)
    t0 = time.time()
    press(page, "#b-stop")
    until(page, "() => document.getElementById('reply').dataset.accepted === 'true'")
    assert "stop: accepted" in page.inner_text("#reply")
    assert s.wait_state(lambda d: d.get("stopped") is True and d.get("mode") == "idle", t0)   # over Zenoh
    assert op.command("mode", mode="hold") == {"accepted": False, "reason": "stop is latched: send reset first"}
    until(page, "() => document.getElementById('stopped').dataset.stopped === 'true'")
    assert "STOP LATCHED" in page.inner_text("#stopped")


def _stopped(s) -> None:
    """Every process running, then the stop latched (this test's own precondition)."""
    ready_idle(s)
    t0 = time.time()
    assert s.operator.command("stop")["accepted"]
    assert s.wait_state(lambda d: d.get("stopped") is True, t0)


def test_compensate_while_stopped_shows_the_reason(system, page):
    s, _, _ = system
    _stopped(s)
    # said before it is pressed ...
    until(page, "() => document.getElementById('h-compensate').textContent.includes('stop is latched')")
    assert "would-refuse" in (page.get_attribute("#b-compensate", "class") or "")
    # ... and the gateway's own reply once pressed
    press(page, "#b-compensate")
    until(page, "() => document.getElementById('reply').dataset.accepted === 'false'")
    assert "compensate: refused: stop is latched: send reset first" in page.inner_text("#reply")
    assert s.operator.last_state().get("stopped") is True


def test_reset_clears_the_stop(system, page):
    s, _, _ = system
    _stopped(s)
    until(page, "() => document.getElementById('stopped').dataset.stopped === 'true'")
    t0 = time.time()
    press(page, "#b-reset")
    until(page, "() => document.getElementById('reply').dataset.command === 'reset' && "
                           "document.getElementById('reply').dataset.accepted === 'true'")
    assert s.wait_state(lambda d: d.get("stopped") is False, t0)
    until(page, "() => document.getElementById('stopped').dataset.stopped === 'false'")
    assert page.inner_text("#h-compensate").strip() in ("", "would be refused: no fresh MRU sample: "
                                                            "compensation needs the feed")


def test_a_killed_gateway_is_shown_gone(system, page):
    """The page shows the gateway gone after its kill (liveliness is pushed at once; how soon the
    page shows it is this machine's: GONE_BUDGET_S is the budget, not judged here)."""
    s, _, _ = system
    ready_idle(s)
    until(page, "() => document.getElementById('alive').dataset.alive === 'alive'")
    assert _attr(page, "#alive", "data-alive") == "alive"
    t_kill = s.kill("gateway")
    until(page, "() => document.getElementById('alive').dataset.alive === 'gone'")
    shown_s = float(_attr(page, "#alive", "data-changed-at"))       # the page's clock (Date.now), this machine's
    assert shown_s >= t_kill - 0.01, f"shown gone {t_kill - shown_s:.3f} s before the kill"    # the kill's doing
    assert "GONE" in page.inner_text("#alive")
    assert "not running" in page.inner_text("#h-stop")
    assert wait_for(lambda: s.operator.alive and s.operator.alive[-1] is False, 5.0)
