"""Wave spectra (24)-(26) and the random-phase, random-frequency series (27)-(28).

docs/paper.md, departure 6: each component's frequency is drawn
inside its bin (not at the bin centre), each phase in [0, 2 pi), from a seeded
generator; A = 172.53 H^2 / T^4, B = 689.97 / T^4.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from hil.core.params import default_config
from simulated_bus.waves import WaveSeries, jonswap, pierson_moskowitz, spectrum_for

SEA = default_config().sea
H, T = SEA.significant_height_m, SEA.mean_period_s
W_MIN, W_MAX, N = SEA.omega_min_rad_s, SEA.omega_max_rad_s, SEA.components

# A fine grid over the whole spectrum: S(w) is ~0 below 0.1 rad/s (exp(-B / w^4))
# and its tail beyond 40 rad/s holds A / (4 * 40^4) ~ 6e-8 m^2.
GRID = np.linspace(1e-3, 40.0, 800_001)


def m0_quad(spec, lo=0.0, hi=np.inf) -> float:
    return quad(lambda w: float(spec(np.array([w]))[0]), lo, hi, limit=400, epsabs=1e-12)[0]


def band_integral(spec, lo=W_MIN, hi=W_MAX) -> float:
    """Integral of S over [lo, hi] on a fine grid (one vectorised evaluation of S)."""
    w = np.linspace(lo, hi, 200_001)
    return float(np.trapezoid(spec(w), w))


def series(seed: int, spectrum: str = "pm") -> WaveSeries:
    return WaveSeries.from_spectrum(spectrum_for(spectrum, H, T, SEA.jonswap_gamma), W_MIN, W_MAX, N, seed)


# --------------------------------------------------------------------------- spectra


@pytest.mark.parametrize("h13, tbar", [(2.5, 8.0), (1.0, 5.0), (4.0, 11.0)])
def test_pm_zeroth_moment_is_h_squared_over_16(h13, tbar):
    m0 = m0_quad(lambda w: pierson_moskowitz(w, h13, tbar))
    assert m0 == pytest.approx(h13**2 / 16.03, rel=0.01)
    # closed form A / (4 B) (Gamma(1) = 1)
    a, b = 172.53 * h13**2 / tbar**4, 689.97 / tbar**4
    assert m0 == pytest.approx(a / (4.0 * b), rel=1e-6)


@pytest.mark.parametrize("h13, tbar", [(2.5, 8.0), (1.0, 5.0)])
def test_pm_t_is_the_mean_period_t1(h13, tbar):
    """(25)-(26) with T the mean period T1 = 2 pi m0 / m1 (ITTC form)."""
    s = pierson_moskowitz(GRID, h13, tbar)
    m0 = np.trapezoid(s, GRID)
    m1 = np.trapezoid(GRID * s, GRID)
    assert 2.0 * math.pi * m0 / m1 == pytest.approx(tbar, rel=0.01)


def test_pm_peak_frequency():
    s = pierson_moskowitz(GRID, H, T)
    b = 689.97 / T**4
    assert GRID[np.argmax(s)] == pytest.approx((0.8 * b) ** 0.25, abs=1e-3)


def test_pm_vanishes_at_and_below_zero_frequency():
    s = pierson_moskowitz(np.array([-1.0, 0.0, 1e-4]), H, T)
    assert np.all(np.isfinite(s))
    assert s[0] == 0.0 and s[1] == 0.0 and s[2] == pytest.approx(0.0, abs=1e-300)


def test_jonswap_same_m0_higher_peak_than_pm():
    pm = pierson_moskowitz(GRID, H, T)
    js = jonswap(GRID, H, T, 3.3)
    m0_pm = np.trapezoid(pm, GRID)
    m0_js = np.trapezoid(js, GRID)
    assert m0_js == pytest.approx(m0_pm, rel=1e-3)
    assert m0_js == pytest.approx(H**2 / 16.03, rel=0.01)
    assert js.max() > 1.5 * pm.max()
    # the enhancement sits at the PM peak
    assert GRID[np.argmax(js)] == pytest.approx(GRID[np.argmax(pm)], rel=0.02)


def test_jonswap_with_gamma_one_is_pm():
    w = np.linspace(0.2, 3.0, 500)
    assert np.allclose(jonswap(w, H, T, 1.0), pierson_moskowitz(w, H, T), rtol=1e-6, atol=0.0)


def test_spectrum_for_rejects_unknown_name():
    with pytest.raises(ValueError, match="sea.spectrum"):
        spectrum_for("bretschneider", H, T)


# --------------------------------------------------------------------------- the series (27)-(28)


def test_amplitudes_are_sqrt_2_s_dw_at_the_drawn_frequency():
    s = series(3)
    dw = (W_MAX - W_MIN) / N
    expect = np.sqrt(2.0 * pierson_moskowitz(s.omega_rad_s, H, T) * dw)
    assert np.allclose(s.amplitude_m, expect, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("spectrum", ["pm", "jonswap"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_series_variance_matches_the_band_integral_of_s(seed, spectrum):
    spec = spectrum_for(spectrum, H, T, SEA.jonswap_gamma)
    band = band_integral(spec)
    if spectrum == "pm":
        assert band == pytest.approx(m0_quad(spec, W_MIN, W_MAX), rel=1e-6)
    assert series(seed, spectrum).variance_m2 == pytest.approx(band, rel=0.02)


@pytest.fixture(scope="module")
def three_hour_records():
    """Three-hour records sampled at 2 Hz, three seeds: (series, elevation)."""
    t = np.arange(0.0, 3 * 3600.0, 0.5)
    out = []
    for seed in (0, 1, 2):
        s = series(seed)
        out.append((s, s.elevation(t)))
    return out


def test_sample_variance_of_a_long_record(three_hour_records):
    band = m0_quad(spectrum_for("pm", H, T), W_MIN, W_MAX)
    for s, z in three_hour_records:
        assert z.var() == pytest.approx(band, rel=0.03)
        assert z.var() == pytest.approx(s.variance_m2, rel=0.03)
        assert abs(z.mean()) < 0.05 * z.std()


def zero_upcrossing_heights(z: np.ndarray) -> np.ndarray:
    up = np.flatnonzero((z[:-1] < 0.0) & (z[1:] >= 0.0))
    return np.array([np.ptp(z[a:b + 1]) for a, b in zip(up[:-1], up[1:])])


def test_significant_height_from_the_record(three_hour_records):
    for _, z in three_hour_records:
        assert 4.0 * z.std() == pytest.approx(H, rel=0.10)
        heights = np.sort(zero_upcrossing_heights(z))
        assert heights.size > 1000  # ~ 3 h / 7.6 s
        h13 = heights[-(heights.size // 3):].mean()
        assert h13 == pytest.approx(H, rel=0.10)


def test_zero_upcrossing_period_matches_the_spectral_tz(three_hour_records):
    """Tz = 2 pi sqrt(m0 / m2) over the simulated band."""
    spec = spectrum_for("pm", H, T)
    m0 = m0_quad(spec, W_MIN, W_MAX)
    m2 = quad(lambda w: w * w * float(spec(np.array([w]))[0]), W_MIN, W_MAX, limit=400)[0]
    tz = 2.0 * math.pi * math.sqrt(m0 / m2)
    for _, z in three_hour_records:
        n_up = np.count_nonzero((z[:-1] < 0.0) & (z[1:] >= 0.0))
        assert 3 * 3600.0 / n_up == pytest.approx(tz, rel=0.05)


def test_same_seed_same_series_different_seed_different():
    a, b, c = series(7), series(7), series(8)
    for name in ("amplitude_m", "omega_rad_s", "phase_rad"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    t = np.linspace(0.0, 300.0, 601)
    assert np.array_equal(a.elevation(t), b.elevation(t))
    assert not np.allclose(a.omega_rad_s, c.omega_rad_s)
    assert not np.allclose(a.phase_rad, c.phase_rad)
    za, zc = a.elevation(t), c.elevation(t)
    assert np.max(np.abs(za - zc)) > 0.1 * H
    assert abs(np.corrcoef(za, zc)[0, 1]) < 0.5


@pytest.mark.parametrize("seed", [0, 11])
def test_frequencies_inside_their_bins_but_not_at_the_centres(seed):
    s = series(seed)
    dw = (W_MAX - W_MIN) / N
    n = np.arange(N)
    lo, hi = W_MIN + n * dw, W_MIN + (n + 1) * dw
    assert np.all(s.omega_rad_s >= lo - 1e-12) and np.all(s.omega_rad_s <= hi + 1e-12)
    offset = (s.omega_rad_s - (lo + hi) / 2.0) / dw          # uniform on [-1/2, 1/2]
    assert np.max(np.abs(offset)) > 0.4
    assert np.count_nonzero(np.abs(offset) < 1e-9) == 0
    assert np.std(offset) == pytest.approx(1.0 / math.sqrt(12.0), rel=0.2)
    assert abs(np.mean(offset)) < 0.1
    # phases uniform on [0, 2 pi)
    assert np.all((s.phase_rad >= 0.0) & (s.phase_rad < 2.0 * math.pi))
    assert np.mean(s.phase_rad) == pytest.approx(math.pi, abs=0.4)


def test_derivatives_against_central_finite_differences():
    s = series(5)
    t = np.linspace(3.0, 400.0, 157)
    h = 1e-2

    def z(tt):
        return s.elevation(tt)

    d = s.derivatives(t, 3)
    assert np.array_equal(d[0], z(t))
    fd1 = (z(t + h) - z(t - h)) / (2 * h)
    fd2 = (z(t + h) - 2 * z(t) + z(t - h)) / h**2
    fd3 = (z(t + 2 * h) - 2 * z(t + h) + 2 * z(t - h) - z(t - 2 * h)) / (2 * h**3)
    for k, fd in ((1, fd1), (2, fd2), (3, fd3)):
        scale = np.std(d[k])
        assert scale > 0.0
        assert np.max(np.abs(d[k] - fd)) < 2e-3 * scale, k


def test_derivatives_shape_and_lower_orders():
    s = series(5)
    t = np.array([0.0, 1.0, 2.5])
    d3 = s.derivatives(t, 3)
    d1 = s.derivatives(t, 1)
    assert d3.shape == (4, 3) and d1.shape == (2, 3)
    assert np.allclose(d3[:2], d1, rtol=0.0, atol=1e-14)
    # at t = 0: zeta = sum a cos(eps), zeta' = -sum a w sin(eps)
    assert d3[0, 0] == pytest.approx(np.sum(s.amplitude_m * np.cos(s.phase_rad)), abs=1e-12)
    assert d3[1, 0] == pytest.approx(-np.sum(s.amplitude_m * s.omega_rad_s * np.sin(s.phase_rad)), abs=1e-12)
