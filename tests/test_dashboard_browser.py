"""The dashboard in a real browser: Debian's Chromium (/usr/bin/chromium), headless,
driven by Playwright (no browser downloaded), against the whole system on loopback
(simulated_bus.system.System: router, virtual bus, simulated rig, platform,
gateway) and ``hil dashboard`` as its own process. Tests run in file order on one
system: live values that match the telemetry they came from (and a screenshot
during compensation), stop latched on the gateway (checked over Zenoh), compensate
refused with the gateway's reason, reset, and the gateway killed: gone on the page
within the liveliness budget. Everything is stopped by its pid at the end, also on
failure. Without Chromium the module skips, saying so (.ci/install-browser installs it).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from hil.link import zenoh_link as zl
from hil.tools.dashboard.hub import GONE_BUDGET_S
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


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash")
    s = System(tmp, RIG, tolerant=True, record_frames=False, watch_bus=False)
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
    # >= 10 plot updates a second (the budget) reach the page, counted by the page over what
    # this test waited; the page draws once per animation frame from the newest data, so it never
    # falls behind: its draws are counted too, and it has no backlog (its newest point is the hub's)
    f0, d0, w0 = page.evaluate("() => [hilDash.frames, hilDash.charts.error.draws, performance.now()]")
    time.sleep(3.0)
    f1, d1, w1 = page.evaluate("() => [hilDash.frames, hilDash.charts.error.draws, performance.now()]")
    elapsed_s = (w1 - w0) / 1000.0
    assert (f1 - f0) / elapsed_s >= 10, (f1 - f0, elapsed_s)
    assert d1 > d0                                       # (the rate is a figure: hil/dashboard notes)
    snap_t = page.evaluate("() => fetch('/api/snapshot').then(r => r.json()).then(s => "
                           "[s.series.err_x_mm.at(-1)[0], hilDash.charts.error.last('err_x_mm')[0]])")
    assert snap_t[0] - snap_t[1] <= 1.0, snap_t          # within a few push periods of the hub's newest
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


def test_a_killed_gateway_is_shown_gone_within_the_budget(system, page):
    s, _, _ = system
    ready_idle(s)
    until(page, "() => document.getElementById('alive').dataset.alive === 'alive'")
    assert _attr(page, "#alive", "data-alive") == "alive"
    t_kill = s.kill("gateway")
    until(page, "() => document.getElementById('alive').dataset.alive === 'gone'")
    shown_s = float(_attr(page, "#alive", "data-changed-at"))       # the page's clock (Date.now), this machine's
    assert shown_s - t_kill < GONE_BUDGET_S, f"shown gone {shown_s - t_kill:.3f} s after the kill"
    assert "GONE" in page.inner_text("#alive")
    assert "not running" in page.inner_text("#h-stop")
    assert wait_for(lambda: s.operator.alive and s.operator.alive[-1] is False, 5.0)
