"""The Stewart platform simulator: MRU samples on Zenoh, in real time, from the wave
generator (``hil platform``).

The platform's motion is a pure function of time since an epoch (UNIX time, s)
and the sea state's seed (simulated_bus.platform). The rig process (``hil rig
--platform --epoch E``) drives its base with the same function of the same clock,
so the gateway sees the platform exactly as the rig feels it. Each sample is the
motion at its own time ``t_s`` (UNIX time), published ``latency_s`` later, with
optional Gaussian noise (seeded) on each field, and a ``source`` naming this
publisher (``stewart-<pid>`` unless given).

Every sample passes through a fault injector (simulated_bus.mru_faults) before it
is put on the key; faults are switched at run time through the queryable
``hil/<rig>/sim/mru_fault`` (``fault_control=True``, the default). With no fault set
the output is the sample as computed. With a ``sink`` (``hil platform --format F --udp``,
simulated_bus.mru_udp) each sample goes to it instead, in a real MRU's format, and nothing is
put on Zenoh (no fault injection either). With ``mru`` (a preset of simulated_bus.mru_presets,
``hil platform --mru``) the samples are that unit's outputs instead (simulated_bus.mru_model:
its heave filter, noise, bias, latency and dropouts), stamped with their send time.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from hil.core.params import SeaState
from hil.link import zenoh_link as zl
from simulated_bus.mru_faults import Emit, MruFaultInjector, fault_key, parse_fault
from simulated_bus.mru_model import MRU_SEED_OFFSET, MruModel
from simulated_bus.mru_presets import MruPreset
from simulated_bus.platform import PlatformMotion

__all__ = ["StewartSimulator", "mru_sample"]


def mru_sample(motion: PlatformMotion, t_motion_s: float, epoch_s: float, seq: int,
               noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
               rng: np.random.Generator | None = None) -> dict:
    """The MRU payload for the platform motion at ``t_motion_s`` after the epoch."""
    p = motion.sample(np.array([t_motion_s]))
    vals = [float(p.heave_m[0]), float(p.heave_rate_m_s[0]), float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0])]
    if rng is not None:
        vals = [v + s * float(rng.standard_normal()) if s > 0 else v for v, s in zip(vals, noise)]
    return {"t_s": epoch_s + t_motion_s, "seq": seq, "heave_m": vals[0], "heave_rate_m_s": vals[1],
            "pitch_rad": vals[2], "pitch_rate_rad_s": vals[3]}


class StewartSimulator:
    """Publishes ``hil/<rig>/mru`` at ``rate_hz`` until stopped, through the fault injector
    ``self.faults``; serves ``hil/<rig>/sim/mru_fault`` if ``fault_control``.

    Counters: ``seq`` (samples computed), ``put_errors`` (puts Zenoh refused),
    ``fault_requests`` / ``fault_refused`` (requests on the fault key, refused ones).
    """

    def __init__(self, session, keys: zl.Keys, sea: SeaState, base_offset_m: float, seed: int, epoch_s: float,
                 rate_hz: float = 100.0, latency_s: float = 0.0,
                 noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0), *,
                 fault_control: bool = True, source: str | None = None,
                 sink: Callable[[dict], None] | None = None, mru: MruPreset | None = None) -> None:
        self.motion = PlatformMotion(sea, base_offset_m, seed)
        # a datasheet MRU's outputs instead of the exact motion (simulated_bus.mru_model)
        self.model = MruModel(mru, self.motion, seed + MRU_SEED_OFFSET, rate_hz) if mru is not None else None
        self._sink = sink                 # instead of Zenoh: each sample to sink (simulated_bus.mru_udp)
        self.session = session
        self.keys = keys
        self.epoch_s = epoch_s
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self.noise = noise
        self.source = source if source is not None else f"stewart-{os.getpid()}"
        self.rng = np.random.default_rng(seed + 7) if any(n > 0 for n in noise) else None
        self.faults = MruFaultInjector(rate_hz)
        self._pubs = [self._declare()] if sink is None else []
        self.seq = 0
        self.put_errors = 0
        self.fault_requests = self.fault_refused = 0
        self._stop = threading.Event()
        self._queryable = (session.declare_queryable(fault_key(keys.prefix), self._on_fault)
                           if fault_control and sink is None else None)

    def _declare(self):
        return self.session.declare_publisher(self.keys.mru, encoding=zenoh.Encoding.APPLICATION_JSON, express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_fault(self, query: zenoh.Query) -> None:
        """The fault queryable (Zenoh's thread): set a fault or report; one JSON reply, never raises."""
        try:
            self.fault_requests += 1
            try:
                zb = query.payload
                if zb is not None and len(zb) > 0:
                    enc = query.encoding
                    req = zl.decode_json(zb.to_bytes(), str(enc) if enc is not None else "")
                    if req:                                  # {} (or no payload) asks for the status
                        self.faults.set(parse_fault(req), time.time())
                reply = {"accepted": True, "fault": self.faults.spec.as_dict(), "stats": self.faults.stats(),
                         "seq": self.seq, "source": self.source}
            except ValueError as exc:
                self.fault_refused += 1
                reply = {"accepted": False, "reason": str(exc)}
            query.reply(query.key_expr, zl.encode_json(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001 - never into Zenoh's thread
            self.fault_refused += 1
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass

    def _put(self, e: Emit) -> None:
        try:
            while len(self._pubs) <= e.publisher:
                self._pubs.append(self._declare())        # the second source: a publisher of its own
            self._pubs[e.publisher].put(e.payload, encoding=zenoh.Encoding(e.encoding))
        except zenoh.ZError:
            self.put_errors += 1

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        """Undeclare the fault queryable and the publishers (run() does this when it ends)."""
        for ent in [self._queryable, *self._pubs]:
            if ent is None:
                continue
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._queryable = None
        self._pubs = []

    def run(self, duration_s: float | None = None) -> int:
        """Publish until stop() or ``duration_s``; returns the number of samples computed."""
        start = time.time()
        next_t = start
        try:
            while not self._stop.is_set():
                now = time.time()
                if duration_s is not None and now - start >= duration_s:
                    break
                t_motion = now - self.latency_s - self.epoch_s
                self.seq += 1
                if self.model is None:
                    batch = [mru_sample(self.motion, t_motion, self.epoch_s, self.seq, self.noise, self.rng)]
                else:
                    batch = [o.payload(self.epoch_s, "") for o in self.model.due(now - self.epoch_s)]
                    self.seq = self.model.measured
                for sample in batch:
                    sample["source"] = self.source
                    if self._sink is not None:
                        self._sink(sample)
                    else:
                        for e in self.faults.apply(sample):
                            self._put(e)
                next_t += self.period_s
                delay = next_t - time.time()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.time()
        finally:
            self.close()
        return self.seq
