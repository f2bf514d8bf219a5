from __future__ import annotations

import math
import random

import numpy as np
import pytest

from controller.kalman import (
    DEFAULT_MEASUREMENT_VAR_N2,
    DEFAULT_PROCESS_VAR_N2,
    FilterError,
    ScalarKalman,
    bandwidth_hz,
    delay_s,
    steady_state_gain,
)

PERIOD_S = 0.002


def _riccati_gain(q: float, r: float, steps: int = 20_000) -> float:
    """The gain reached by iterating the Kalman recursion from a vague start."""
    p = 1e6
    gain = 1.0
    for _ in range(steps):
        prior = p + q
        gain = prior / (prior + r)
        p = (1.0 - gain) * prior
    return gain


def _fit_sinusoid(t_s: np.ndarray, y: np.ndarray, freq_hz: float) -> tuple[float, float]:
    """Least-squares amplitude and phase (rad) of y ≈ A·sin(2πft + φ) + c."""
    w = 2.0 * math.pi * freq_hz
    basis = np.column_stack([np.sin(w * t_s), np.cos(w * t_s), np.ones_like(t_s)])
    (a, b, _), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return math.hypot(a, b), math.atan2(b, a)


def _run(filt: ScalarKalman, samples: np.ndarray) -> np.ndarray:
    return np.array([filt.update(float(z)) for z in samples])


def test_steady_state_gain_matches_the_riccati_recursion() -> None:
    for q, r in [(0.01, 1.0), (0.04, 1.0), (1e-4, 4.0), (2.0, 0.5)]:
        assert steady_state_gain(q, r) == pytest.approx(_riccati_gain(q, r), rel=1e-9)


def test_default_tuning_figures_stated_in_the_docstring() -> None:
    gain = steady_state_gain(DEFAULT_PROCESS_VAR_N2, DEFAULT_MEASUREMENT_VAR_N2)
    assert gain == pytest.approx(0.0951, abs=5e-5)
    assert bandwidth_hz(gain, PERIOD_S) == pytest.approx(7.96, abs=0.01)
    assert delay_s(gain, PERIOD_S) == pytest.approx(0.0190, abs=5e-5)


def test_default_filter_starts_at_its_steady_state_gain() -> None:
    filt = ScalarKalman()
    k_inf = steady_state_gain(DEFAULT_PROCESS_VAR_N2, DEFAULT_MEASUREMENT_VAR_N2)
    for z in (3.0, -2.0, 50.0):
        assert filt.gain == pytest.approx(k_inf, rel=1e-12)
        filt.update(z)


def test_vague_start_trusts_the_first_sample_then_converges() -> None:
    filt = ScalarKalman(initial_var_n2=1e6)
    first = filt.update(40.0)
    assert first == pytest.approx(40.0, rel=1e-5)
    for _ in range(2000):
        filt.update(40.0)
    assert filt.gain == pytest.approx(steady_state_gain(0.01, 1.0), rel=1e-6)


def test_measured_bandwidth_is_minus_3_db() -> None:
    filt = ScalarKalman()
    f_c = bandwidth_hz(filt.gain, PERIOD_S)
    t_s = np.arange(2000) * PERIOD_S
    y = _run(filt, np.sin(2 * math.pi * f_c * t_s))
    amplitude, _ = _fit_sinusoid(t_s[500:], y[500:], f_c)
    assert amplitude == pytest.approx(1.0 / math.sqrt(2.0), rel=0.01)


def test_patient_force_band_passes_with_small_lag() -> None:
    """50 N at 1 Hz: amplitude within 1 %, delay ≈ the stated 19 ms."""
    filt = ScalarKalman()
    freq_hz = 1.0
    t_s = np.arange(3000) * PERIOD_S
    y = _run(filt, 50.0 * np.sin(2 * math.pi * freq_hz * t_s))
    amplitude, phase = _fit_sinusoid(t_s[500:], y[500:], freq_hz)
    assert amplitude == pytest.approx(50.0, rel=0.01)
    lag_s = -phase / (2 * math.pi * freq_hz)
    assert lag_s == pytest.approx(delay_s(filt.gain, PERIOD_S), rel=0.05)
    assert 0.015 < lag_s < 0.023


def test_ramp_is_followed_with_the_predicted_constant_lag() -> None:
    slope_n_s = 40.0
    filt = ScalarKalman()
    last = 0.0
    for k in range(3000):
        last = filt.update(slope_n_s * k * PERIOD_S)
    truth = slope_n_s * 2999 * PERIOD_S
    assert truth - last == pytest.approx(slope_n_s * delay_s(filt.gain, PERIOD_S), rel=1e-6)


def test_white_noise_is_reduced_as_predicted() -> None:
    rng = random.Random(7)
    filt = ScalarKalman()
    out = np.array([filt.update(rng.gauss(0.0, 1.0)) for _ in range(40_000)])
    gain = filt.gain
    assert float(np.std(out[1000:])) == pytest.approx(math.sqrt(gain / (2 - gain)), rel=0.05)


def test_non_finite_measurement_is_rejected_and_state_kept() -> None:
    filt = ScalarKalman(initial_n=5.0)
    filt.update(7.0)
    value, variance, gain = filt.value, filt.variance_n2, filt.gain
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(FilterError, match="z_n"):
            filt.update(bad)
    assert (filt.value, filt.variance_n2, filt.gain) == (value, variance, gain)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"process_var_n2": 0.0}, "process_var_n2"),
        ({"process_var_n2": -1.0}, "process_var_n2"),
        ({"measurement_var_n2": math.nan}, "measurement_var_n2"),
        ({"measurement_var_n2": math.inf}, "measurement_var_n2"),
        ({"initial_var_n2": -0.5}, "initial_var_n2"),
    ],
)
def test_bad_settings_name_the_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(FilterError, match=field):
        ScalarKalman(**kwargs)


def test_reset_restarts_at_the_value_with_the_initial_variance() -> None:
    filt = ScalarKalman(initial_var_n2=100.0)
    for z in (10.0, 20.0, 30.0):
        filt.update(z)
    filt.reset(12.5)
    assert filt.value == 12.5
    assert filt.variance_n2 == 100.0
    assert filt.gain == pytest.approx((100.0 + 0.01) / (100.0 + 0.01 + 1.0))
    with pytest.raises(FilterError, match="value_n"):
        filt.reset(math.nan)


def test_helpers_reject_bad_gain_and_period() -> None:
    with pytest.raises(FilterError, match="gain"):
        bandwidth_hz(0.0, PERIOD_S)
    with pytest.raises(FilterError, match="period_s"):
        delay_s(0.1, 0.0)
    assert bandwidth_hz(1.0, PERIOD_S) == pytest.approx(250.0)
