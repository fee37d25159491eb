"""hil.gateway.mru: locking on to one source, re-synchronising after a silence, the events
it reports; and the command schema of hil.gateway.loop (unknown fields refused)."""

from __future__ import annotations

import dataclasses

import pytest

from hil.gateway.mru import MruFilter, MruLimits
from tests.helpers import Harness


def sample(seq: int, t_s: float, heave_m: float = 0.0, source: str | None = "mru-a") -> dict:
    d = {"t_s": t_s, "seq": seq, "heave_m": heave_m, "heave_rate_m_s": 0.0, "pitch_rad": 0.0,
         "pitch_rate_rad_s": 0.0}
    if source is not None:
        d["source"] = source
    return d


def feed(f: MruFilter, seqs, t0: float = 1000.0, rx0: float = 0.0, dt: float = 0.01, source="mru-a"):
    return [f.offer(sample(q, t0 + q * dt, source=source), rx0 + i * dt)[0] for i, q in enumerate(seqs)]


def test_a_second_source_is_rejected_and_announced_once():
    events: list[dict] = []
    f = MruFilter(on_event=events.append)
    assert all(feed(f, range(1, 11)))
    ok, why = f.offer(sample(1000, 1000.2, source="intruder"), 0.105)
    assert not ok and "intruder" in why and f.rejected["source"] == 1
    for i in range(5):                      # higher seq, later time: still cannot take the feed over
        f.offer(sample(2000 + i, 1000.3 + i * 0.01, source="intruder"), 0.11 + i * 0.001)
    assert f.rejected["source"] == 6 and f.intruders["intruder"] == 6
    assert f.source == "mru-a" and f.last.seq == 10
    second = [e for e in events if e["event"] == "mru_second_source"]
    assert second == [dict(second[0], locked="mru-a", other="intruder")] and len(second) == 1
    ok, _ = f.offer(sample(11, 1000.11), 0.12)   # the locked-on MRU goes on
    assert ok


def test_a_payload_without_source_is_the_empty_source():
    f = MruFilter()
    assert all(feed(f, range(1, 4), source=None))
    assert f.source == ""
    ok, _ = f.offer(sample(4, 1000.04, source="named"), 0.04)
    assert not ok and f.rejected["source"] == 1


def test_a_bad_source_field_is_malformed():
    f = MruFilter()
    for bad in (5, None, "x" * 65, ["a"]):
        d = sample(1, 1000.0)
        d["source"] = bad
        ok, why = f.offer(d, 0.0)
        assert not ok and why.startswith("mru.source")
    assert f.rejected["malformed"] == 4 and f.accepted == 0


def test_one_corrupt_timestamp_locks_the_feed_out_only_for_resync_s():
    events: list[dict] = []
    f = MruFilter(MruLimits(resync_s=1.0), on_event=events.append)
    assert f.offer(sample(1, 1000.0), 0.0)[0]
    assert f.offer(sample(2, 1e12), 0.01)[0]                  # passes every check, poisons "time"
    results = [f.offer(sample(q, 1000.0 + q / 100), q / 100)[0] for q in range(3, 200)]
    first_ok = results.index(True) + 3
    # the poisoned sample was accepted at rx 0.01 s: the first one more than resync_s later is taken afresh
    assert first_ok == next(q for q in range(3, 200) if q / 100 - 0.01 > 1.0), first_ok
    assert all(results[first_ok - 3:])
    assert f.resyncs == 1 and any(e["event"] == "mru_resync" for e in events)


def test_a_restarted_mru_counting_from_one_comes_back_after_resync_s():
    f = MruFilter(MruLimits(resync_s=0.5))
    assert all(feed(f, range(5000, 5100)))                    # rx 0 .. 0.99 s
    assert not f.offer(sample(1, 1001.5), 1.2)[0]             # 0.21 s after the last: still the old feed
    assert f.offer(sample(2, 1001.6), 1.6)[0]                 # 0.61 s: afresh
    assert f.last.seq == 2 and f.resyncs == 1


def test_a_new_source_takes_over_only_after_the_locked_one_is_silent_for_resync_s():
    f = MruFilter(MruLimits(resync_s=0.5))
    assert all(feed(f, range(1, 11)))                         # last accepted at rx 0.09
    assert not f.offer(sample(1, 1000.5, source="spare"), 0.5)[0]
    assert f.offer(sample(2, 1000.7, source="spare"), 0.7)[0]
    assert f.source == "spare"


def test_rejections_are_announced_at_most_once_a_second():
    events: list[dict] = []
    f = MruFilter(on_event=events.append)
    for i in range(300):                                        # 3 s of NaN at 100 Hz
        d = sample(i + 1, 1000.0 + i / 100)
        d["heave_m"] = float("nan")
        f.offer(d, i / 100)
    rejecting = [e for e in events if e["event"] == "mru_rejecting"]
    assert len(rejecting) == 3 and all(e["reason"] == "nonfinite" for e in rejecting)
    assert rejecting[-1]["rejected"]["nonfinite"] == 201
    assert f.rejected["nonfinite"] == 300


def test_a_failing_event_callback_does_not_break_the_filter():
    def boom(_):
        raise RuntimeError("publisher gone")
    f = MruFilter(on_event=boom)
    assert all(feed(f, range(1, 3)))
    assert not f.offer(sample(1, 999.0, source="x"), 0.02)[0]
    assert f.counters()["intruders"] == {"x": 1}


def test_resync_s_default_is_longer_than_stale_s():
    lim = MruLimits()
    assert lim.resync_s > lim.stale_s
    assert dataclasses.replace(lim, resync_s=2.0).resync_s == 2.0


@pytest.mark.parametrize("name, args, field", [
    ("mode", {"mode": "hold", "junk": 1}, "junk"),
    ("mode", {"mode": "hold", "__class__": "x"}, "__class__"),
    ("reset", {"force": True}, "force"),
])
def test_command_fields_outside_the_schema_are_refused_naming_them(name, args, field):
    h = Harness()
    r = h.loop.command(name, args)
    assert r["accepted"] is False and repr(field) in r["reason"] and r["reason"].startswith(name)
    assert h.loop._commands.empty()


def test_stop_is_never_refused_for_its_arguments():
    h = Harness()
    assert h.loop.command("stop", {"why": "operator", "n": [1, 2]}) == {"accepted": True}
    assert h.loop._commands.get_nowait() == ("stop", None)
