"""A scalar Kalman filter for the man-machine contact force (MCF).

The paper filters the MCF "by the Kalman filter" before planning and feature extraction, without
giving its model. We use the simplest model that fits a slowly varying force measured by a
noisy load cell, a random walk observed with white noise::

    x_k = x_{k-1} + w_k,   w_k ~ N(0, q)      (q: process variance per sample, N²)
    z_k = x_k + v_k,       v_k ~ N(0, r)      (r: measurement variance, N²)

    predict:  P⁻ = P + q
    update:   K = P⁻ / (P⁻ + r);  x = x + K (z − x);  P = (1 − K) P⁻

In steady state the gain is constant, K∞ = P⁻∞ / (P⁻∞ + r) with
P⁻∞ = (q + √(q² + 4 q r)) / 2, and the filter is the exponential smoother
y_k = y_{k−1} + K∞ (z_k − y_{k−1}): its low-frequency delay is (1 − K∞)/K∞ samples, its
−3 dB frequency solves cos ω = (1 + a² − 2K∞²) / (2a) with a = 1 − K∞, and white measurement
noise of variance r leaves r·K∞/(2 − K∞) at its output.

Default tuning (500 Hz sampling, a 0–300 N sensor of ±0.3 % F.S.):

- measurement variance r = 1 N²: ±0.3 % of 300 N is ±0.9 N, taken as σ ≈ 1 N;
- process variance q = 0.01 N² per sample (σ_w = 0.1 N per 2 ms, i.e. ≈ 50 N/s): a 50 N
  patient force at the MOTomed cadence (8 cycles/min, 0.13 Hz) changes by at most 0.08 N per
  sample, so the random walk comfortably covers the patient's force.

This gives K∞ ≈ 0.0951, a −3 dB bandwidth of ≈ 7.96 Hz and a delay of ≈ 19.0 ms at 500 Hz
(≈ 7° of phase at 1 Hz, under 1° at the MOTomed cadence), and reduces 1 N of sensor noise to
≈ 0.22 N. The functions :func:`steady_state_gain`, :func:`bandwidth_hz` and :func:`delay_s`
compute these figures for other settings.

The filter starts at its steady-state variance, so its gain is K∞ from the first sample and its
behaviour does not depend on how long it has run; pass ``initial_var_n2`` to start less certain.
Each update is O(1) in plain floats.
"""

from __future__ import annotations

import math
from typing import Final

__all__ = [
    "DEFAULT_MEASUREMENT_VAR_N2",
    "DEFAULT_PROCESS_VAR_N2",
    "FilterError",
    "ScalarKalman",
    "bandwidth_hz",
    "delay_s",
    "steady_state_gain",
]

DEFAULT_PROCESS_VAR_N2: Final = 0.01
"""Random-walk variance of the MCF per sample (N²), for 500 Hz sampling."""

DEFAULT_MEASUREMENT_VAR_N2: Final = 1.0
"""Variance of the force sensor's noise (N²): σ ≈ 1 N for ±0.3 % of 300 N."""


class FilterError(ValueError):
    """A filter was given a non-finite or out-of-range value."""


def _check_variance(name: str, value: float, *, allow_zero: bool = False) -> None:
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        bound = "≥ 0" if allow_zero else "> 0"
        raise FilterError(f"{name} must be a finite number {bound} (N²), got {value!r}")


def steady_state_gain(process_var_n2: float, measurement_var_n2: float) -> float:
    """The Kalman gain K∞ the random-walk filter converges to.

    Inputs: process variance q (N² per sample) and measurement variance r (N²), both > 0.
    Output: K∞ in (0, 1), dimensionless.
    """
    _check_variance("process_var_n2", process_var_n2)
    _check_variance("measurement_var_n2", measurement_var_n2)
    q, r = process_var_n2, measurement_var_n2
    prior = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    return prior / (prior + r)


def _check_gain_and_period(gain: float, period_s: float) -> None:
    if not (math.isfinite(gain) and 0.0 < gain <= 1.0):
        raise FilterError(f"gain must be in (0, 1], got {gain!r}")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise FilterError(f"period_s must be a finite number > 0 (s), got {period_s!r}")


def bandwidth_hz(gain: float, period_s: float) -> float:
    """−3 dB frequency of the exponential smoother y += gain·(z − y) sampled every ``period_s``.

    Inputs: gain in (0, 1], sample period in s. Output: frequency in Hz (the Nyquist frequency
    when the smoother never falls to −3 dB, i.e. for gains close to 1).
    """
    _check_gain_and_period(gain, period_s)
    a = 1.0 - gain
    nyquist_hz = 0.5 / period_s
    if a == 0.0:
        return nyquist_hz
    cos_w = (1.0 + a * a - 2.0 * gain * gain) / (2.0 * a)
    if cos_w <= -1.0:
        return nyquist_hz
    return math.acos(min(1.0, cos_w)) / (2.0 * math.pi * period_s)


def delay_s(gain: float, period_s: float) -> float:
    """Low-frequency delay (group delay at 0 Hz) of the smoother y += gain·(z − y).

    Inputs: gain in (0, 1], sample period in s. Output: delay in s, (1 − gain)/gain periods.
    """
    _check_gain_and_period(gain, period_s)
    return (1.0 - gain) / gain * period_s


class ScalarKalman:
    """Random-walk Kalman filter for one force channel (see the module docstring).

    Inputs: process variance (N² per sample), measurement variance (N²), the initial estimate
    (N) and, optionally, the initial estimate variance (N²; default: the steady-state value, so
    the gain is constant from the first sample). Raises :class:`FilterError` on a non-finite or
    non-positive setting.
    """

    __slots__ = ("_gain", "_initial_var_n2", "_p_n2", "_q_n2", "_r_n2", "_x_n")

    def __init__(
        self,
        process_var_n2: float = DEFAULT_PROCESS_VAR_N2,
        measurement_var_n2: float = DEFAULT_MEASUREMENT_VAR_N2,
        initial_n: float = 0.0,
        initial_var_n2: float | None = None,
    ) -> None:
        gain = steady_state_gain(process_var_n2, measurement_var_n2)
        if initial_var_n2 is None:
            initial_var_n2 = gain * measurement_var_n2  # the steady-state posterior (1 − K∞)·P⁻∞
        _check_variance("initial_var_n2", initial_var_n2, allow_zero=True)
        self._q_n2 = float(process_var_n2)
        self._r_n2 = float(measurement_var_n2)
        self._initial_var_n2 = float(initial_var_n2)
        self._x_n = 0.0
        self._p_n2 = 0.0
        self._gain = 0.0
        self.reset(initial_n)

    @property
    def value(self) -> float:
        """The current force estimate (N)."""
        return self._x_n

    @property
    def gain(self) -> float:
        """The gain the next update will use (dimensionless, in (0, 1))."""
        return self._gain

    @property
    def variance_n2(self) -> float:
        """The variance of the current estimate (N²)."""
        return self._p_n2

    @property
    def process_var_n2(self) -> float:
        """The process (random-walk) variance per sample (N²)."""
        return self._q_n2

    @property
    def measurement_var_n2(self) -> float:
        """The measurement noise variance (N²)."""
        return self._r_n2

    def _update_gain(self) -> None:
        prior = self._p_n2 + self._q_n2
        self._gain = prior / (prior + self._r_n2)

    def reset(self, value_n: float = 0.0) -> None:
        """Restart the filter at ``value_n`` (N) with the initial variance."""
        if not math.isfinite(value_n):
            raise FilterError(f"value_n must be finite (N), got {value_n!r}")
        self._x_n = float(value_n)
        self._p_n2 = self._initial_var_n2
        self._update_gain()

    def update(self, z_n: float) -> float:
        """Fold in one measurement ``z_n`` (N) and return the new estimate (N).

        Raises :class:`FilterError` on a non-finite measurement and leaves the state unchanged,
        so one bad sample cannot poison the estimate.
        """
        if not math.isfinite(z_n):
            raise FilterError(f"z_n must be finite (N), got {z_n!r}")
        gain = self._gain
        self._x_n += gain * (z_n - self._x_n)
        self._p_n2 = (1.0 - gain) * (self._p_n2 + self._q_n2)
        self._update_gain()
        return self._x_n
