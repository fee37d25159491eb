"""``hil demo --dashboard 0 --out DIR``, the whole demo as a user runs it: it prints the
dashboard's URL, the page's server has the demo's live telemetry while it runs, and
the run leaves telemetry.mcap beside telemetry.jsonl with the same samples (the MCAP
file read with the ``mcap`` package's own reader, channels with JSON schemas)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.request

import pytest

from hil.link.telemetry_schemas import SCHEMAS
from hil.tools.recording import load_recording

pytest.importorskip("mcap")


def test_demo_serves_the_dashboard_and_writes_mcap(tmp_path):
    out = tmp_path / "demo"
    # at 100 Hz: what this test shows (the page, the files) does not depend on the rate, and a fifth of
    # the product's 500 Hz leaves the demo's six processes a fifth of the work
    proc = subprocess.Popen([sys.executable, "-m", "hil", "demo", "--duration", "5", "--rate", "100", "--out", str(out),
                             "--json", "--no-progress", "--dashboard", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    url_seen = threading.Event()
    url: list[str] = []

    def drain() -> None:
        for line in proc.stderr:
            err_lines.append(line)
            m = re.search(r"hil demo: dashboard (http://127\.0\.0\.1:\d+/)", line)
            if m and not url:
                url.append(m.group(1))
                url_seen.set()

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    snaps = []
    try:
        assert url_seen.wait(90), "".join(err_lines[-10:])
        end = time.monotonic() + 60
        while time.monotonic() < end and proc.poll() is None:
            try:
                with urllib.request.urlopen(url[0] + "api/snapshot", timeout=5) as r:
                    snaps.append(json.loads(r.read()))
            except OSError:
                break                                   # the demo ended and took the page with it
            if snaps[-1]["states"] > 0 and snaps[-1]["alive"] is True and snaps[-1]["series"]["heave_mm"]:
                break                                   # live telemetry on the page's server (how much: the machine's)
            time.sleep(0.5)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    th.join(5)
    assert proc.returncode in (0, 1), "".join(err_lines[-10:])   # 1: compensated too briefly on a loaded VM
    assert snaps and snaps[-1]["states"] > 0 and snaps[-1]["alive"] is True, snaps[-1:]
    assert snaps[-1]["series"]["heave_mm"], "no plot data on the page's server"
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["out_dir"] == str(out)
    assert summary["cycles"] > 0, summary.get("gateway_error")

    jl, mc = out / "telemetry.jsonl", out / "telemetry.mcap"
    a = load_recording(jl)
    from mcap.reader import make_reader

    with open(mc, "rb") as fh:                          # the mcap package's reader, not ours
        reader = make_reader(fh)
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        schemas = reader.get_summary().schemas
        msgs: dict[str, list] = {}
        for _schema, ch, m in reader.iter_messages(log_time_order=False):
            msgs.setdefault(ch.topic.rsplit("/", 1)[-1], []).append((m.log_time, json.loads(m.data)))
    for kind in ("state", "mru", "tracker", "health"):
        ch = channels[f"hil/demo/{kind}"]
        assert json.loads(schemas[ch.schema_id].data) == SCHEMAS[kind]
        assert [d for _, d in msgs[kind]] == [d for _, d in a[kind]], kind
        assert all(abs(t / 1e9 - rx) < 1e-6 for (t, _), (rx, _) in zip(msgs[kind], a[kind]))
    # every state sample the run counted is in both files (how many there are: the machine's speed)
    assert len(a["state"]) == summary["samples_state"] > 0
