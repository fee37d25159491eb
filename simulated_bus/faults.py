"""The virtual CAN bus's fault rules: a faulty medium or transceiver on command (never in the gateway).

One run-time channel, loopback only, every command validated, one JSON answer each. The
virtual bus (:class:`BusFaults`, served by simulated_bus.vbus): a client sends
``< fault JSON >`` instead of ``< open CH >`` (the JSON must not contain ``<`` or
``>``); the server answers one JSON line and closes, as for ``< stats >``.
:func:`send_bus_fault` does this. The bus acts as a faulty medium / transceiver:

    {"op": "drop",    "cob_id": 0x18B, "share": 1.0, "seed": 0}   drop that share of the id's frames
                                                                   (seeded; 1.0: the frames vanish)
    {"op": "delay",   "cob_id": 0x18B, "delay_ms": 5.0}            deliver them that much later
    {"op": "delay",   "cob_id": 0x18B, "before_sync_ms": 0.15, "sync_cob_id": 0x080}
                      hold each until that long before the SYNC after it is due (the bus
                      predicts it from the SYNCs it has carried: their deadline grid, which a
                      late SYNC does not move, plus their period): a TPDO that misses its
                      cycle's read yet is on the bus before the next SYNC, whatever the
                      devices' answer time (delay_ms until two SYNCs have been seen)
    {"op": "dlc",     "cob_id": 0x18B, "dlc": 2}                   truncate / zero-pad them to this DLC
    {"op": "garbage", "cob_id": 0x18B, "count": 50, "rate_hz": 500, "dlc": "same", "seed": 0}
                      inject seeded random payloads on a known id; dlc "same" (default): the
                      length of the id's real frames (8 until one is seen), "random": 0..8 each
                      frame, or a fixed 0..8
    {"op": "flood",   "rate_hz": "capacity", "duration_s": 1.0, "id_min": 0x480, "id_max": 0x4FF,
                      "dlc": 8, "seed": 0}
                      unknown ids at the given rate ("capacity": what the channel's nominal
                      bitrate leaves over its load of the last second); the virtual bus has no
                      arbitration, so unlike a real bus this flood delays nothing by priority
    {"op": "clear"} / {"op": "clear", "cob_id": 0x18B}             end every rule / that id's
    {"op": "list"}                                                 rules and their counters

``cob_id`` is an int (JSON has no hex) 0..0x7FF; ``channel`` (default: the first) may
be given with any op. Every answer carries ``ok`` and ``t_s`` (the bus's time.time()
when the rule took effect); a refused command ``{"ok": false, "error": "<field>: ..."}``.

The simulated rig's node faults (silent, reset, EMCY) are :mod:`simulated_bus.rig_faults`.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hil.core.clock import WALL, Clock
from hil.core.values import is_int, is_number

__all__ = ["BusFaults", "FaultError", "send_bus_fault"]

MAX_DELAY_MS = 10_000.0
MAX_RATE_HZ = 50_000.0
MAX_DURATION_S = 600.0
MAX_COUNT = 10_000_000


class FaultError(ValueError):
    """A refused fault command; the message names the field."""


# --------------------------------------------------------------------------- validation
def check_int(obj: Mapping[str, Any], key: str, lo: int, hi: int, default: int | None = None) -> int:
    v = obj.get(key, default)
    if v is None:
        raise FaultError(f"{key}: required")
    if not is_int(v) or not lo <= v <= hi:
        raise FaultError(f"{key}: {v!r} must be an integer in {lo}..{hi}")
    return v


def check_num(obj: Mapping[str, Any], key: str, lo: float, hi: float, default: float | None = None) -> float:
    v = obj.get(key, default)
    if v is None:
        raise FaultError(f"{key}: required")
    if not is_number(v) or not lo <= v <= hi:
        raise FaultError(f"{key}: {v!r} must be a number in [{lo}, {hi}]")
    return float(v)


def only_fields(obj: Mapping[str, Any], allowed: set[str]) -> None:
    extra = sorted(set(obj) - allowed - {"op"})
    if extra:
        raise FaultError(f"{extra[0]}: unknown field for op {obj.get('op')!r}")


def _hex(data: bytes) -> bytes:
    return data.hex().upper().encode()


# --------------------------------------------------------------------------- the bus side
@dataclass
class _Rule:
    """What the bus does to one COB-id's frames (any combination)."""

    cob_id: int
    drop_share: float = 0.0
    rng: random.Random = field(default_factory=lambda: random.Random(0))
    delay_s: float = 0.0
    before_sync_s: float | None = None     # hold until this long before the predicted next SYNC
    sync_cob_id: int = 0x080
    dlc: int | None = None
    matched: int = 0
    dropped: int = 0
    delayed: int = 0
    rewritten: int = 0

    def info(self) -> dict[str, Any]:
        return {"cob_id": self.cob_id, "drop_share": self.drop_share, "delay_ms": 1e3 * self.delay_s,
                "before_sync_ms": None if self.before_sync_s is None else 1e3 * self.before_sync_s,
                "dlc": self.dlc, "matched": self.matched, "dropped": self.dropped, "delayed": self.delayed,
                "rewritten": self.rewritten}


@dataclass
class _Injection:
    """Frames the bus sends itself: garbage on a known id, or a flood of unknown ids."""

    kind: str
    rate_hz: float
    t0: float
    end: float                 # monotonic end (inf: until count)
    count: int                 # frames to send at most
    ids: tuple[int, int]
    dlc: int | str             # a length, "same" (the id's real frames) or "random" (0..8 each)
    rng: random.Random
    sent: int = 0

    def due(self, now: float) -> int:
        n = int((min(now, self.end) - self.t0) * self.rate_hz) - self.sent
        return max(0, min(n, self.count - self.sent))

    def done(self, now: float) -> bool:
        return self.sent >= self.count or now >= self.end

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "rate_hz": self.rate_hz, "ids": list(self.ids), "sent": self.sent,
                "count": self.count if self.count < MAX_COUNT else None}


class BusFaults:
    """The virtual bus's fault rules, per channel (pure bookkeeping: the server calls
    :meth:`filter` per frame while :attr:`active`, and :meth:`due` each loop turn)."""

    def __init__(self, clock: Clock = WALL) -> None:
        self.clock = clock                 # the answers' t_s (UNIX time); frame times are the caller's
        self.rules: dict[tuple[str, int], _Rule] = {}
        self.last_len: dict[tuple[str, int], int] = {}     # payload length of garbage targets' real frames
        self.injections: dict[str, list[_Injection]] = {}
        self.active = False
        self.commands = 0
        self.refused = 0
        self.injected = 0
        self.dropped = 0
        self.delayed = 0
        # (channel, SYNC id) -> [last, period, grid] (monotonic s): see _saw_sync
        self._syncs: dict[tuple[str, int], list[float]] = {}

    def _update_active(self) -> None:
        self.active = bool(self.rules) or any(self.injections.values())
        keep = {(c, r.sync_cob_id) for (c, _), r in self.rules.items() if r.before_sync_s is not None}
        self._syncs = {k: v for k, v in self._syncs.items() if k in keep}
        for k in keep:
            self._syncs.setdefault(k, [math.nan, math.nan, math.nan])

    def _saw_sync(self, sy: list[float], now: float) -> None:
        """A SYNC passed: the period is a running average of the intervals (weight 0.1 for
        the newest; an interval over 1.5 periods, a skipped cycle, does not count). ``grid``
        is the master's deadline this SYNC stands for: a SYNC is never early, only late (the
        loop's lateness, the hop to the bus), so a SYNC before the grid's next point moves the
        grid to it at once, a later one by 1 % of its lateness (the clocks' drift). A late
        SYNC therefore does not push the prediction of the next one late with it."""
        last, period, grid = sy
        if grid != grid or period != period:
            sy[2] = now
        else:                                    # by the period known before this SYNC
            expected = grid + max(1, round((now - grid) / period)) * period
            sy[2] = now if now <= expected else expected + 0.01 * (now - expected)
        dt = now - last
        if dt == dt and dt > 0.0:
            if period != period:
                sy[1] = dt
            elif dt < 1.5 * period:
                sy[1] = period + 0.1 * (dt - period)
        sy[0] = now

    # ---------------------------------------------------------------- commands
    def command(self, obj: Any, channels: tuple[str, ...], now: float,
                load_frac: Mapping[str, float] | None = None, bitrate: int = 1_000_000) -> dict[str, Any]:
        """Apply one command (see the module docstring); returns the answer (never raises)."""
        try:
            ans = self._command(obj, channels, now, load_frac or {}, bitrate)
        except FaultError as exc:
            self.refused += 1
            return {"ok": False, "error": str(exc)}
        self.commands += 1
        self._update_active()
        ans.update(ok=True, t_s=self.clock.time())
        return ans

    def _command(self, obj: Any, channels: tuple[str, ...], now: float, load_frac: Mapping[str, float],
                 bitrate: int) -> dict[str, Any]:
        if not isinstance(obj, dict):
            raise FaultError(f"command: a JSON object expected, got {type(obj).__name__}")
        op = obj.get("op")
        ch = obj.get("channel", channels[0])
        if ch not in channels:
            raise FaultError(f"channel: {ch!r} is not one of {', '.join(channels)}")
        common = {"channel"}
        if op == "list":
            only_fields(obj, common)
            return {"rules": [r.info() for (c, _), r in self.rules.items() if c == ch],
                    "injections": [i.info() for i in self.injections.get(ch, [])],
                    "injected": self.injected, "dropped": self.dropped, "delayed": self.delayed}
        if op == "clear":
            only_fields(obj, common | {"cob_id"})
            if "cob_id" in obj:
                cob = check_int(obj, "cob_id", 0, 0x7FF)
                self.rules.pop((ch, cob), None)
                self.injections[ch] = [i for i in self.injections.get(ch, []) if i.ids != (cob, cob)]
            else:
                for k in [k for k in self.rules if k[0] == ch]:
                    del self.rules[k]
                self.injections[ch] = []
            return {}
        if op in ("drop", "delay", "dlc"):
            cob = check_int(obj, "cob_id", 0, 0x7FF)
            rule = self.rules.get((ch, cob)) or _Rule(cob)
            if op == "drop":
                only_fields(obj, common | {"cob_id", "share", "seed"})
                rule.drop_share = check_num(obj, "share", 0.0, 1.0, 1.0)
                rule.rng = random.Random(check_int(obj, "seed", 0, 2**63 - 1, 0))
            elif op == "delay":
                only_fields(obj, common | {"cob_id", "delay_ms", "before_sync_ms", "sync_cob_id"})
                if "before_sync_ms" in obj:
                    rule.before_sync_s = check_num(obj, "before_sync_ms", 0.0, MAX_DELAY_MS) / 1e3
                    rule.sync_cob_id = check_int(obj, "sync_cob_id", 0, 0x7FF, 0x080)
                    if rule.sync_cob_id == cob:
                        raise FaultError(f"sync_cob_id: {cob:#x} is the delayed id itself")
                    rule.delay_s = check_num(obj, "delay_ms", 0.0, MAX_DELAY_MS, 0.0) / 1e3
                else:
                    if "sync_cob_id" in obj:
                        raise FaultError("sync_cob_id: only with before_sync_ms")
                    rule.before_sync_s = None
                    rule.delay_s = check_num(obj, "delay_ms", 0.0, MAX_DELAY_MS) / 1e3
            else:
                only_fields(obj, common | {"cob_id", "dlc"})
                rule.dlc = check_int(obj, "dlc", 0, 8)
            self.rules[(ch, cob)] = rule
            return {"rule": rule.info()}
        if op == "garbage":
            only_fields(obj, common | {"cob_id", "count", "rate_hz", "dlc", "seed"})
            cob = check_int(obj, "cob_id", 0, 0x7FF)
            dlc_opt = obj.get("dlc", "same")
            dlc: int | str = dlc_opt if dlc_opt in ("same", "random") else check_int(obj, "dlc", 0, 8)
            inj = _Injection("garbage", check_num(obj, "rate_hz", 0.1, MAX_RATE_HZ, 500.0), now, float("inf"),
                             check_int(obj, "count", 1, MAX_COUNT, 100), (cob, cob), dlc,
                             random.Random(check_int(obj, "seed", 0, 2**63 - 1, 0)))
            self.injections.setdefault(ch, []).append(inj)
            self.last_len.setdefault((ch, cob), 8)
            return {"injection": inj.info()}
        if op == "flood":
            only_fields(obj, common | {"rate_hz", "duration_s", "id_min", "id_max", "dlc", "seed"})
            dlc = check_int(obj, "dlc", 0, 8, 8)
            lo, hi = check_int(obj, "id_min", 0, 0x7FF, 0x480), check_int(obj, "id_max", 0, 0x7FF, 0x4FF)
            if hi < lo:
                raise FaultError(f"id_max: {hi:#x} is below id_min {lo:#x}")
            rate = obj.get("rate_hz", "capacity")
            if rate == "capacity":
                from devices.busload import frame_bits

                free = max(0.0, 1.0 - float(load_frac.get(ch, 0.0)))
                rate_hz = max(1.0, free * bitrate / frame_bits(dlc, False))
            else:
                rate_hz = check_num(obj, "rate_hz", 0.1, MAX_RATE_HZ)
            dur = check_num(obj, "duration_s", 0.001, MAX_DURATION_S, 1.0)
            inj = _Injection("flood", rate_hz, now, now + dur, MAX_COUNT, (lo, hi), dlc,
                             random.Random(check_int(obj, "seed", 0, 2**63 - 1, 0)))
            self.injections.setdefault(ch, []).append(inj)
            return {"injection": inj.info()}
        raise FaultError(f"op: {op!r} is not one of drop, delay, dlc, garbage, flood, clear, list")

    # ---------------------------------------------------------------- per frame
    def filter(self, channel: str, cob_id: int, hexdata: bytes, now: float) -> tuple[float, bytes] | None:
        """What happens to one frame: None (dropped), or (due, hex payload): due 0.0 = now,
        else the monotonic time to deliver it. ``hexdata``: upper-case hex of the payload."""
        key = (channel, cob_id)
        if key in self.last_len:
            self.last_len[key] = len(hexdata) // 2
        sy = self._syncs.get(key)
        if sy is not None:
            self._saw_sync(sy, now)
        rule = self.rules.get(key)
        if rule is None:
            return 0.0, hexdata
        rule.matched += 1
        if rule.drop_share > 0.0 and (rule.drop_share >= 1.0 or rule.rng.random() < rule.drop_share):
            rule.dropped += 1
            self.dropped += 1
            return None
        if rule.dlc is not None and rule.dlc != len(hexdata) // 2:
            hexdata = (hexdata + b"00" * 8)[:2 * rule.dlc]
            rule.rewritten += 1
        if rule.before_sync_s is not None:
            _, period, grid = self._syncs[(channel, rule.sync_cob_id)]
            nxt = grid + period                            # the next SYNC (nan: fewer than two seen)
            if nxt == nxt:
                while nxt - rule.before_sync_s <= now:      # that SYNC is (nearly) due: the one after it
                    nxt += period
                rule.delayed += 1
                self.delayed += 1
                return nxt - rule.before_sync_s, hexdata
        if rule.delay_s > 0.0:
            rule.delayed += 1
            self.delayed += 1
            return now + rule.delay_s, hexdata
        return 0.0, hexdata

    # ---------------------------------------------------------------- injections
    def due(self, now: float) -> dict[str, list[tuple[int, bytes]]]:
        """Frames to inject now, by channel: (COB-id, upper-case hex payload)."""
        out: dict[str, list[tuple[int, bytes]]] = {}
        changed = False
        for ch, injs in self.injections.items():
            frames: list[tuple[int, bytes]] = []
            for inj in injs:
                n = inj.due(now)
                rng = inj.rng
                for _ in range(n):
                    cob = inj.ids[0] if inj.ids[0] == inj.ids[1] else rng.randint(*inj.ids)
                    if inj.dlc == "random":
                        k = rng.randint(0, 8)
                    elif inj.dlc == "same":
                        k = self.last_len.get((ch, cob), 8)
                    else:
                        k = inj.dlc
                    frames.append((cob, _hex(rng.randbytes(k))))
                inj.sent += n
            if frames:
                out[ch] = frames
                self.injected += len(frames)
            before = len(injs)
            injs[:] = [i for i in injs if not i.done(now)]
            changed |= len(injs) != before
        if changed:
            self._update_active()
        return out

    def next_due(self, now: float) -> float | None:
        """Seconds until the next injected frame is due (None: no injection)."""
        best = None
        for injs in self.injections.values():
            for inj in injs:
                t = inj.t0 + (inj.sent + 1) / inj.rate_hz - now
                best = t if best is None else min(best, t)
        return None if best is None else max(0.0, best)


def send_bus_fault(host: str, port: int, command: Mapping[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one fault command to a virtual bus server; returns its JSON answer."""
    text = json.dumps(dict(command), separators=(",", ":"))
    if "<" in text or ">" in text:
        raise FaultError("command: the JSON must not contain '<' or '>'")
    from simulated_bus.vbus_client import control_request

    buf = control_request(host, port, b"< fault " + text.encode() + b" >", timeout_s)
    if not buf.startswith(b"{"):
        raise ConnectionError(f"bus at {host}:{port} answered {buf[:120]!r} to a fault command "
                              "(a server without fault injection?)")
    return json.loads(buf)
