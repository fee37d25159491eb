"""The rig's sensors: encoder quantisation, INT16 measuring amplifiers, seeded noise."""

import dataclasses
import math

import numpy as np
import pytest

from hil.core.params import default_config
from simulated_bus.sensors import INT16_FULL_SCALE, SensorModel

M = default_config().manipulator
QUIET = dataclasses.replace(M, pot_noise_m=0.0, pressure_noise_pa=0.0)
STEP = 2.0 * math.pi / M.encoder_counts_per_rev


def state(q=(1.5, 1.3, 0.05), p=(3e6, 5e6, 2e6, 5e6, 3e6, 5e6)) -> list[float]:
    return list(q) + [0.0, 0.0, 0.0] + list(p) + [0.0] * 6


def test_int16_full_scale():
    assert INT16_FULL_SCALE == 2**15 - 1


def test_encoder_quantisation_step_is_2pi_over_counts():
    s = SensorModel(M, seed=0)
    assert s.rad_per_count == pytest.approx(STEP, rel=1e-15)
    rng = np.random.default_rng(1)
    for q1, q2 in rng.uniform(M.q_min[0], M.q_max[0], (500, 2)):
        e1, e2, _, _ = s.raw(state((q1, q2, 0.05)))
        assert isinstance(e1, int) and isinstance(e2, int)
        (m1, m2, _), _ = s.measure(state((q1, q2, 0.05)))
        assert abs(m1 - q1) <= 0.5 * STEP + 1e-15
        assert abs(m2 - q2) <= 0.5 * STEP + 1e-15
        assert m1 == pytest.approx(e1 * STEP, abs=1e-15)
    # one count apart: the smallest change the encoder reports is one step
    q = 1.7
    base = s.measure(state((q, q, 0.05)))[0][0]
    up = s.measure(state((q + STEP, q, 0.05)))[0][0]
    assert up - base == pytest.approx(STEP, rel=1e-9)
    tiny = s.measure(state((q + 0.2 * STEP, q, 0.05)))[0][0]
    assert tiny == base


def test_encoders_are_noise_free():
    s = SensorModel(M, seed=0)
    readings = {s.raw(state((1.234, 2.0, 0.05)))[:2] for _ in range(200)}
    assert len(readings) == 1


def test_pot_round_trip_at_the_range_ends():
    s = SensorModel(QUIET, seed=0)
    lsb = QUIET.pot_range_m / INT16_FULL_SCALE
    for q3, raw in ((0.0, 0), (QUIET.pot_range_m, INT16_FULL_SCALE), (0.5 * QUIET.pot_range_m, 16384)):
        _, _, pot, _ = s.raw(state((1.5, 1.3, q3)))
        assert pot == raw
        (_, _, m3), _ = s.measure(state((1.5, 1.3, q3)))
        assert m3 == pytest.approx(q3, abs=0.5 * lsb + 1e-15)
    (_, _, m3), _ = s.measure(state((1.5, 1.3, QUIET.pot_range_m)))
    assert m3 == pytest.approx(QUIET.pot_range_m, rel=1e-12)


def test_pressure_round_trip_at_the_range_ends():
    s = SensorModel(QUIET, seed=0)
    full = QUIET.pressure_range_pa
    lsb = full / INT16_FULL_SCALE
    p = (0.0, full, 0.5 * full, 1e5, 0.0, full)
    _, _, _, raw = s.raw(state(p=p))
    assert raw[:6] == (0, INT16_FULL_SCALE, round(0.5 * INT16_FULL_SCALE), round(1e5 / lsb), 0, INT16_FULL_SCALE)
    _, pm = s.measure(state(p=p))
    assert len(pm) == 7
    for got, want in zip(pm[:6], p):
        assert got == pytest.approx(want, abs=0.5 * lsb + 1e-9)
    assert pm[1] == pytest.approx(full, rel=1e-12)
    # the 7th channel is the supply pressure
    assert pm[6] == pytest.approx(QUIET.supply_pa, abs=0.5 * lsb)


def test_clipping_to_int16_beyond_the_range():
    s = SensorModel(QUIET, seed=0)
    full = QUIET.pressure_range_pa
    p = (1.2 * full, 10 * full, -10 * full, -1e5, 1e12, -1e12)
    _, _, pot_hi, raw = s.raw(state((1.5, 1.3, 1.5 * QUIET.pot_range_m), p))
    assert raw[:6] == (INT16_FULL_SCALE, INT16_FULL_SCALE, -INT16_FULL_SCALE - 1,
                       round(-1e5 / (full / INT16_FULL_SCALE)), INT16_FULL_SCALE, -INT16_FULL_SCALE - 1)
    assert pot_hi == INT16_FULL_SCALE
    _, _, pot_lo, _ = s.raw(state((1.5, 1.3, -5.0 * QUIET.pot_range_m)))
    assert pot_lo == -INT16_FULL_SCALE - 1
    (_, _, m3), pm = s.measure(state((1.5, 1.3, 1.5 * QUIET.pot_range_m), p))
    assert m3 == pytest.approx(QUIET.pot_range_m, rel=1e-12)
    assert pm[0] == pytest.approx(full, rel=1e-12)
    assert all(-32768 <= r <= 32767 for r in raw)


def readings(seed: int, n: int, manip=M) -> np.ndarray:
    s = SensorModel(manip, seed=seed)
    x = state()
    rows = []
    for _ in range(n):
        (q1, q2, q3), p = s.measure(x)
        rows.append((q1, q2, q3) + p)
    return np.array(rows)


def test_noise_is_seeded():
    a = readings(42, 300)
    b = readings(42, 300)
    c = readings(43, 300)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:, 2], c[:, 2])
    assert not np.array_equal(a[:, 3:], c[:, 3:])
    # the stream does not restart: consecutive readings differ
    assert np.unique(a[:, 3]).size > 30  # +-13 LSB of noise


def test_noise_std_matches_the_configuration():
    n = 20_000
    r = readings(7, n)
    x = state()
    lsb_pot = M.pot_range_m / INT16_FULL_SCALE
    lsb_p = M.pressure_range_pa / INT16_FULL_SCALE
    # noise, plus the uniform quantisation error lsb^2 / 12
    sd_pot = math.sqrt(M.pot_noise_m**2 + lsb_pot**2 / 12)
    sd_p = math.sqrt(M.pressure_noise_pa**2 + lsb_p**2 / 12)
    assert M.pot_noise_m > 0 and M.pressure_noise_pa > 0
    assert np.std(r[:, 2]) == pytest.approx(sd_pot, rel=0.10)
    assert abs(np.mean(r[:, 2]) - x[2]) < 4 * sd_pot / math.sqrt(n) + lsb_pot
    truth = x[6:12] + [M.supply_pa]
    for k in range(7):
        col = r[:, 3 + k]
        assert np.std(col) == pytest.approx(sd_p, rel=0.10), k
        assert abs(np.mean(col) - truth[k]) < 4 * sd_p / math.sqrt(n) + lsb_p, k
    # channels draw independent noise
    assert abs(np.corrcoef(r[:, 3], r[:, 4])[0, 1]) < 0.05
    # the encoders carry no noise
    assert np.ptp(r[:, 0]) == 0.0 and np.ptp(r[:, 1]) == 0.0


def test_quiet_sensors_are_exactly_quantised():
    r = readings(7, 50, QUIET)
    assert np.ptp(r, axis=0).max() == 0.0
