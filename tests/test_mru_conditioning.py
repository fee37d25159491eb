"""The gateway's MRU conditioning (hil.gateway.mru_conditioning, in hil.gateway.mru.MruFilter) and
the offline closed loop fed by a preset (hil.tools.mru_sim): virtual time only, deterministic."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil.core.clock import SimClock
from hil.core.conditioning import MruConditioning
from hil.core.errors import ConfigError
from hil.core.params import MruLimits, load_config
from hil.gateway.mru import MruFilter
from hil.gateway.mru_conditioning import MruConditioner, oscillator_bank
from hil.tools.mru_sim import conditioning_for, run_mru
from simulated_bus.mru_presets import preset

CFG = load_config()
ON = dataclasses.replace(CFG.mru.conditioning, enabled=True)
# three components inside the band (heave m, rad/s, phase)
WAVE = ((0.04, 0.55, 0.3), (0.02, 0.9, 1.7), (0.01, 1.6, 4.0))


def wave(t: float) -> tuple[float, float]:
    return (sum(a * math.sin(w * t + p) for a, w, p in WAVE), sum(a * w * math.cos(w * t + p) for a, w, p in WAVE))


def feed(cond: MruConditioner, rate_hz: float, seconds: float, noise: tuple[float, float], latency_s: float = 0.0,
         seed: int = 0):
    """Samples of WAVE (heave; pitch = heave / 2 rad) with white noise, each describing the motion
    ``latency_s`` before its stamp; returns [(t, estimate at t, truth at t)] per sample."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(round(seconds * rate_hz)):
        t = k / rate_hz
        h, hd = wave(t - latency_s)
        nh, nhd, np_, npd = rng.standard_normal(4)
        cond.update(t, t, h + noise[0] * nh, hd + noise[1] * nhd, 0.5 * h + 0.5 * noise[0] * np_,
                    0.5 * hd + 0.5 * noise[1] * npd)
        out.append((t, cond.snapshot.at(latency_s), wave(t)))
    return out


def test_conditioning_is_off_by_default_and_the_filter_predicts_as_before():
    assert CFG.mru.conditioning.enabled is False
    f = MruFilter(CFG.mru)
    assert f.conditioner is None and f.counters()["conditioning"] == {"enabled": False}
    f.offer({"t_s": 10.0, "seq": 1, "heave_m": 0.01, "heave_rate_m_s": 0.1, "pitch_rad": 0.0,
             "pitch_rate_rad_s": 0.02}, 10.0)
    assert f.predict(10.02, 10.02) == pytest.approx((0.01 + 0.1 * 0.02, 0.1, 0.02 * 0.02, 0.02))


@pytest.mark.parametrize("over,field", [
    ({"oscillators": 0}, "mru.conditioning.oscillators"),
    ({"band_rad_s": [3.0, 0.5]}, "mru.conditioning.band_rad_s"),
    ({"latency_s": -0.01}, "mru.conditioning.latency_s"),
    ({"heave_std_m": 0.0}, "mru.conditioning.heave_std_m"),
    ({"enabled": 1}, "mru.conditioning.enabled"),
    ({"latencyy_s": 0.01}, "latencyy_s"),
])
def test_bad_conditioning_settings_name_the_field(over, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(overrides={"mru": {"conditioning": over}})


def test_oscillators_span_the_band_geometrically():
    w, dw = oscillator_bank((0.2, 3.0), 12)
    assert len(w) == 12 and dw.sum() == pytest.approx(2.8)
    assert 0.2 < w[0] < w[-1] < 3.0
    assert np.allclose(w[1:] / w[:-1], (3.0 / 0.2) ** (1 / 12))


def test_the_filter_removes_most_of_the_white_noise_of_a_harmonic_motion():
    """2 mm / 2 mm/s of white noise at 200 Hz on three components in band: after 10 s the estimate's
    error RMS is below a fifth of the noise (a filter that passed the samples would score 1)."""
    cond = MruConditioner(dataclasses.replace(ON, heave_noise_m=0.002, heave_rate_noise_m_s=0.002,
                                              pitch_noise_rad=0.001, pitch_rate_noise_rad_s=0.001))
    out = feed(cond, 200.0, 25.0, (0.002, 0.002))
    err = np.array([est[0] - tru[0] for t, est, tru in out if t >= 10.0])
    assert float(np.sqrt(np.mean(err ** 2))) < 0.002 / 5.0
    pitch = np.array([est[2] - 0.5 * tru[0] for t, est, tru in out if t >= 10.0])
    assert float(np.sqrt(np.mean(pitch ** 2))) < 0.001 / 5.0


def test_prediction_across_the_latency_removes_the_delay():
    """A noise-free feed 20 ms late: the conditioned estimate at the stamp time is within 2 % of
    the delay's error amplitude, the raw sample is off by the delay's error (about |h_dot| L)."""
    cond = MruConditioner(dataclasses.replace(ON, latency_s=0.02))
    out = feed(cond, 100.0, 25.0, (0.0, 0.0), latency_s=0.02)
    tail = [(est, tru) for t, est, tru in out if t >= 10.0]
    pred = np.array([e[0] - tr[0] for e, tr in tail])
    late = np.array([wave(t - 0.02)[0] - wave(t)[0] for t, _, _ in out if t >= 10.0])
    assert float(np.sqrt(np.mean(pred ** 2))) < 0.02 * float(np.sqrt(np.mean(late ** 2)))


def test_a_known_heave_filter_is_undone():
    """The feed's heave is WAVE through H(s) = s^2 / (s^2 + 2 zeta w_c s + w_c^2) (each component
    scaled and turned by H(jw), exactly, in steady state). Told the filter, the conditioner's
    estimate is near the true heave: its error under a quarter of the filter's own (H is undone at
    the oscillators' frequencies, within 9 % of each component's: neighbours are 1.18x apart, and
    H's error goes as 1 / w); not told, it follows the filtered heave."""
    wc, zeta = 0.05, 0.7071067811865476           # a corner six times a real unit's: the error is large

    def h_of(w: float) -> complex:
        jw = 1j * w
        return jw * jw / (jw * jw + 2 * zeta * wc * jw + wc * wc)

    def filtered(t: float) -> tuple[float, float]:
        z = [a * h_of(w) * np.exp(1j * (w * t + p - math.pi / 2)) for a, w, p in WAVE]     # sin = cos(. - pi/2)
        return float(sum(v.real for v in z)), float(sum((-w * v.imag) for v, (_, w, _) in zip(z, WAVE)))

    results = {}
    for known in (False, True):
        cond = MruConditioner(dataclasses.replace(ON, band_rad_s=(0.4, 3.0),
                                                  heave_filter_corner_rad_s=wc if known else 0.0))
        errs, ferrs = [], []
        for k in range(2500):
            t = k / 100.0
            hf, hdf = filtered(t)
            cond.update(t, t, hf, hdf, 0.0, 0.0)
            if t >= 10.0:
                errs.append(cond.snapshot.at(0.0)[0] - wave(t)[0])
                ferrs.append(hf - wave(t)[0])
        results[known] = float(np.sqrt(np.mean(np.square(errs))))
        filter_error = float(np.sqrt(np.mean(np.square(ferrs))))
    assert filter_error > 0.002                                          # the filter's error is there
    assert results[True] < 0.25 * filter_error
    assert abs(results[False] - filter_error) < 0.05 * filter_error     # not told: the filtered heave


def test_a_perfect_feed_is_taken_as_it_is():
    cond = MruConditioner(ON)
    out = feed(cond, 100.0, 20.0, (0.0, 0.0))
    err = max(abs(est[0] - tru[0]) for t, est, tru in out if t >= 1.0)
    assert err < 5e-6                      # the noise floor assumed for a perfect feed is 1 um


def test_mru_filter_uses_the_conditioner_and_reports_it():
    clock = SimClock(epoch_s=0.0)
    lim = dataclasses.replace(MruLimits(), conditioning=dataclasses.replace(ON, latency_s=0.02))
    f = MruFilter(lim, clock=clock)
    for k in range(300):
        t = k / 100.0
        h, hd = wave(t - 0.02)
        assert f.offer({"t_s": t, "seq": k + 1, "heave_m": h, "heave_rate_m_s": hd, "pitch_rad": 0.5 * h,
                        "pitch_rate_rad_s": 0.5 * hd}, t)[0]
    now = 2.99 + 0.004
    got = f.predict(now, now)
    assert got[0] == pytest.approx(wave(now)[0], abs=2e-5)          # across 4 ms of age and 20 ms of latency
    c = f.counters()["conditioning"]
    assert c["enabled"] and c["latency_s"] == 0.02 and c["updates"] == 300 and c["oscillators"] == 12
    assert set(c["heave"]) == {"level", "innovation_rms", "peak_period_s"}
    assert 2 * math.pi / 3.0 < c["heave"]["peak_period_s"] < 2 * math.pi / 0.2      # an oscillator of the band


def test_a_resync_starts_the_conditioner_afresh():
    f = MruFilter(dataclasses.replace(MruLimits(resync_s=0.5), conditioning=ON))
    for k in range(10):
        f.offer({"t_s": k * 0.01, "seq": k + 1, "heave_m": 0.0, "heave_rate_m_s": 0.0, "pitch_rad": 0.0,
                 "pitch_rate_rad_s": 0.0}, k * 0.01)
    f.offer({"t_s": 5.0, "seq": 1, "heave_m": 0.05, "heave_rate_m_s": 0.0, "pitch_rad": 0.0,
             "pitch_rate_rad_s": 0.0}, 5.0)
    assert f.resyncs == 1 and f.conditioner.resets == 1
    assert f.predict(5.0, 5.0)[0] == pytest.approx(0.05, abs=1e-5)   # the new feed, not the old state


def test_commissioning_settings_come_from_the_preset():
    p = preset("ellipse")
    c = conditioning_for(p, CFG)
    assert c.enabled and c.latency_s == p.latency_s and c.heave_noise_m == p.heave_noise_m
    assert c.band_rad_s == (CFG.sea.omega_min_rad_s, CFG.sea.omega_max_rad_s)
    assert isinstance(c, MruConditioning)


# --------------------------------------------------------------------------- the closed loop

SHORT = load_config(overrides={"sim": {"seed": 1}})
RUN = dict(duration_s=14.0, compensate_at_s=2.0, measure_from_s=6.0)


def test_ideal_preset_is_todays_feed_cycle_for_cycle():
    """Item 5: --mru ideal changes nothing: the tool-point trajectory of the feed hil platform sends
    without --mru, within numpy's rounding (1e-15 m in the motion, 1e-12 m after 5000 cycles)."""
    run = dict(duration_s=8.0, compensate_at_s=1.0, measure_from_s=4.0)
    a = run_mru(SHORT, "ideal", False, **run)
    b = run_mru(SHORT, "ideal", False, todays_feed=True, **run)
    assert float(np.abs(a["points"] - b["points"]).max()) < 1e-12
    assert a["error_rms_mm"] == pytest.approx(b["error_rms_mm"], abs=1e-9)
    assert a["floor_rms_mm"] == 0.0 and a["safe_state"] is None


def _fluctuation_mm(r: dict) -> float:
    e = r["points"][r["window"]] - np.array(r["target_earth_m"])
    return 1e3 * float(np.sqrt(np.mean(np.sum((e - e.mean(axis=0)) ** 2, axis=1))))


def test_conditioning_removes_the_noise_and_the_latency_of_a_feed():
    """mru5's white noise (2 mm, 2 mm/s, ...) and 10 ms latency alone, both removable: with the
    conditioning the tool point errs by under a quarter of the MRU's own error at the tool point
    and half the unconditioned error, and its fluctuation is under 0.6 of the unconditioned one."""
    p = dataclasses.replace(preset("mru5"), heave_period_max_s=None, pitch_bias_rad=0.0, dropout_prob=0.0)
    off = run_mru(SHORT, p, False, **RUN)
    on = run_mru(SHORT, p, True, **RUN)
    assert off["safe_state"] is None and on["safe_state"] is None
    assert on["floor_rms_mm"] == off["floor_rms_mm"] > 1.0           # the same MRU outputs
    assert on["error_rms_mm"] < on["floor_rms_mm"] / 4.0
    assert on["error_rms_mm"] < off["error_rms_mm"] / 2.0
    assert _fluctuation_mm(on) < 0.6 * _fluctuation_mm(off)
    assert on["conditioner"]["updates"] == on["mru_accepted"]


def test_a_datasheet_mru_conditioned_stays_below_its_own_floor():
    """The whole mru5 budget (heave filter and pitch bias too, which no gateway can remove): the
    conditioned tool-point error stays below the MRU's own error at the tool point (issue 25's 1.0x)."""
    on = run_mru(SHORT, "mru5", True, **RUN)
    assert on["safe_state"] is None
    assert on["error_rms_mm"] < on["floor_rms_mm"]


def test_hil_sim_mru_runs_the_fed_loop_and_measures_a_short_run_after_the_ramp(capsys):
    import json

    from hil.tools.cli import main

    assert main(["sim", "--mru", "stewart", "--mru-conditioning", "--duration", "6", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mru"] == "stewart" and out["conditioning"] is True and out["safe_state"] is None
    assert out["measured_from_s"] == 2.0 + SHORT.loop.ramp_s                 # after the loop's ramp, not inside it
    assert out["conditioner"]["enabled"] and out["floor_rms_mm"] < out["error_rms_mm"] < 1.0


def test_hil_sim_can_takes_the_preset_as_the_whole_systems_feed():
    """hil sim --can --mru: the model's outputs reach the gateway's filter at their send times (the
    recorded samples are the model's, in order, at 200 Hz), and the run compensates without a fault."""
    from devices.config import default_rig_config
    from hil.tools.mru_sim import system_with_mru
    from simulated_bus.mru_model import MRU_SEED_OFFSET, MruModel

    s = system_with_mru(SHORT, default_rig_config(), [], "mru5", conditioning=True)
    out = s.run(4.0)
    assert out["faults"] == [] and s.mru.conditioner is not None
    got = [d for _, d in s.rec["mru"]]
    want = [o.payload(s.clock.epoch_s, "mru-model")
            for o in MruModel(preset("mru5"), s.platform, SHORT.sim.seed + MRU_SEED_OFFSET).series(4.0)]
    assert got[:len(want)] == want                     # (the system runs on a little while it stops)
    assert s.mru.accepted == len(got) and s.mru.conditioner.updates == len(got)
