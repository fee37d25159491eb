"""Telemetry recordings: what ``hil record`` and ``hil demo`` write and ``hil report`` reads.

A recording is JSON lines, one Zenoh sample each:
    {"key": "hil/rig1/state", "rx_s": <UNIX time of receipt>, "data": {...}}
for the keys state, health, tracker (the simulated rig's true tool point) and
mru. Writing happens on a thread fed by a queue, so subscribers never block.
The same samples can go, from the same queue, to an MCAP file (hil.tools.mcap_io:
one channel per key, JSON with JSON schemas, what Foxglove opens); a recording
is either format, and ``load_recording`` reads both (by the file's magic).

``summarize`` turns a recording into the compensation summary of ``hil sim``:
the earth-frame tool-point error (from the tracker when present, the laser
tracker of the paper's rig; else from the gateway's own estimate) against the
gateway's earth target, over the time compensation was fully engaged.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hil.link import zenoh_link as zl

__all__ = ["TIMESERIES_COLUMNS", "Recorder", "load_recording", "summarize", "to_timeseries"]


class Recorder:
    """Subscribe to a rig's keys and append every sample to a JSON-lines file at ``path``
    (None: none) and/or an MCAP file at ``mcap_path`` (None: none), both from one queue,
    so the two hold the same samples in the same order with the same receive times.

    ``format="mcap"`` writes ``path`` itself as MCAP (``hil record --format mcap``).
    """

    def __init__(self, session, keys: zl.Keys, path: str | Path | None, extra_keys: Iterable[str] = (), *,
                 mcap_path: str | Path | None = None, format: str = "jsonl") -> None:
        if format not in ("jsonl", "mcap"):
            raise ValueError(f"format: {format!r} is not one of jsonl, mcap")
        if format == "mcap":
            path, mcap_path = None, path
        if path is None and mcap_path is None:
            raise ValueError("Recorder: give path or mcap_path")
        self.path = Path(path) if path is not None else None
        self.mcap_path = Path(mcap_path) if mcap_path is not None else None
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w", encoding="utf-8")
        self._mcap = None
        if self.mcap_path is not None:
            from hil.tools.mcap_io import McapSink

            self._mcap = McapSink(self.mcap_path)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.count = 0
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._subs = []
        for key in (keys.state, keys.health, keys.mru, f"{keys.prefix}/tracker", *extra_keys):
            self._subs.append(zl.Subscriber(session, key, lambda d, info, k=key: self._q.put((k, time.time(), d))))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                break
            k, rx, d = item
            try:
                if self._fh is not None:
                    self._fh.write(json.dumps({"key": k, "rx_s": rx, "data": d}) + "\n")
                if self._mcap is not None:
                    self._mcap.write(k, rx, d)
                self.count += 1
            except (OSError, ValueError, TypeError) as exc:   # a full disk must not kill the thread
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        for s in self._subs:
            s.close()
        self._q.put(None)
        self._thread.join(5.0)
        if self._fh is not None:
            self._fh.close()
        if self._mcap is not None:
            self._mcap.close()


def load_recording(path: str | Path) -> dict[str, list[tuple[float, dict]]]:
    """{key suffix ("state", "health", "tracker", "mru"): [(rx_s, data), ...]}; bad lines skipped.

    Reads JSON lines or MCAP (hil.tools.mcap_io), told apart by the file's first bytes.
    Raises OSError if the file cannot be read, ValueError for a damaged MCAP file."""
    from hil.tools.mcap_io import is_mcap, load_mcap

    if is_mcap(path):
        return load_mcap(path)
    out: dict[str, list[tuple[float, dict]]] = {"state": [], "health": [], "tracker": [], "mru": []}
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
                kind = rec["key"].rsplit("/", 1)[-1]
                out.setdefault(kind, []).append((float(rec["rx_s"]), rec["data"]))
            except (ValueError, KeyError, TypeError):
                continue
    return out


def _compensating(states: list[tuple[float, dict]], ramp_s: float) -> tuple[float, float, list[float]] | None:
    """(start, end, target) of the longest stretch in compensate mode, start moved past the ramp."""
    best, cur = None, None
    for _, d in states:
        t = d.get("t_s")
        if d.get("mode") == "compensate" and not d.get("safe"):
            if cur is None:
                cur = [t, t, d.get("target_earth_m")]
            cur[1] = t
        else:
            if cur is not None and (best is None or cur[1] - cur[0] > best[1] - best[0]):
                best = cur
            cur = None
    if cur is not None and (best is None or cur[1] - cur[0] > best[1] - best[0]):
        best = cur
    if best is None or best[1] - best[0] <= ramp_s:
        return None
    return best[0] + ramp_s, best[1], best[2]


def summarize(rec: dict[str, list[tuple[float, dict]]], q_min, q_max, ramp_s: float = 3.0) -> dict:
    """The compensation summary of a recording (keys as ``hil sim --json``)."""
    states = rec.get("state", [])
    span = _compensating(states, ramp_s)
    out: dict = {"samples_state": len(states), "samples_tracker": len(rec.get("tracker", [])),
                 "samples_mru": len(rec.get("mru", []))}
    if span is None:
        out["error"] = "no stretch of compensate mode longer than the ramp in the recording"
        return out
    t0, t1, target = span
    tracker = [(d["t_s"], d) for _, d in rec.get("tracker", []) if t0 <= d.get("t_s", -1) <= t1]
    source = "tracker"
    if tracker:
        pts = np.array([d["tool_earth_m"] for _, d in tracker], dtype=float)
        heave = np.array([d["heave_m"] for _, d in tracker], dtype=float)
        q = np.array([d["q"] for _, d in tracker], dtype=float)
        spool_sat = None
    else:
        source = "gateway estimate"
        sel = [d for _, d in states if t0 <= d["t_s"] <= t1]
        pts = np.array([d["tool_earth_m"] for d in sel], dtype=float)
        heave = np.array([d["mru"]["heave_m"] for d in sel], dtype=float)
        q = np.array([d["q"] for d in sel], dtype=float)
    err = np.hypot(pts[:, 0] - target[0], pts[:, 1] - target[1])
    sel = [d for _, d in states if t0 <= d["t_s"] <= t1]
    u = np.array([d["u_cmd"] for d in sel], dtype=float) if sel else np.zeros((0, 3))
    spool_sat = float((np.abs(u) >= 1.0 - 1e-9).any(axis=1).mean()) if len(u) else float("nan")
    margins = np.minimum(q - np.asarray(q_min), np.asarray(q_max) - q).min(axis=0)
    heave_rms = float(np.sqrt(np.mean(heave**2)))
    err_rms = float(np.sqrt(np.mean(err**2)))
    mru_t = [d["t_s"] for _, d in rec.get("mru", [])]
    out.update({
        "error_source": source,
        "duration_s": float(t1 - t0),
        "error_rms_mm": 1e3 * err_rms,
        "error_peak_mm": 1e3 * float(err.max()),
        "heave_rms_mm": 1e3 * heave_rms,
        "error_ratio": err_rms / heave_rms if heave_rms > 0 else math.inf,
        "min_limit_margin": [float(v) for v in margins],
        "spool_saturated_frac": spool_sat,
        "mru_rate_hz": (len(mru_t) - 1) / (mru_t[-1] - mru_t[0]) if len(mru_t) > 1 and mru_t[-1] > mru_t[0]
        else float("nan"),
    })
    return out


TIMESERIES_COLUMNS = ("t_s", "heave_m", "pitch_rad", "q1_rad", "q2_rad", "q3_m", "pa1_pa", "pb1_pa", "pa2_pa",
                      "pb2_pa", "pa3_pa", "pb3_pa", "u1_cmd", "u2_cmd", "u3_cmd", "err_x_m", "err_y_m")


def to_timeseries(rec: dict[str, list[tuple[float, dict]]]) -> np.ndarray:
    """The gateway's state samples as rows of :data:`TIMESERIES_COLUMNS` (errors from the
    tracker, nearest sample in time, when present; NaN outside compensate)."""
    states = [d for _, d in rec.get("state", []) if d.get("q") and d.get("pa_pa")]
    trk = sorted((d["t_s"], d["tool_earth_m"]) for _, d in rec.get("tracker", []))
    tt = np.array([t for t, _ in trk]) if trk else np.zeros(0)
    rows = []
    for d in states:
        ex, ey = d.get("error_earth_m") or (None, None)
        if len(tt) and d.get("mode") == "compensate":
            i = int(np.clip(np.searchsorted(tt, d["t_s"]), 0, len(tt) - 1))
            x = trk[i][1]
            ex, ey = x[0] - d["target_earth_m"][0], x[1] - d["target_earth_m"][1]
        rows.append((d["t_s"], d["mru"]["heave_m"], d["mru"]["pitch_rad"], *d["q"],
                     d["pa_pa"][0], d["pb_pa"][0], d["pa_pa"][1], d["pb_pa"][1], d["pa_pa"][2], d["pb_pa"][2],
                     *d["u_cmd"], ex if ex is not None else math.nan, ey if ey is not None else math.nan))
    data = np.array(rows, dtype=float) if rows else np.zeros((0, len(TIMESERIES_COLUMNS)))
    if len(data):
        data[:, 0] -= data[0, 0]
    return data
