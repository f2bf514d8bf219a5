"""Features of the Kalman-filtered man-machine contact force (MCF), Eq. 21 of the paper.

For samples x₁ … x_N (N)::

    MAV = (1/N) Σ |xᵢ|                      mean absolute value (N)
    RMS = √((1/N) Σ xᵢ²)                    root mean square (N)
    VAR = (1/(N−1)) Σ xᵢ²                   as printed: NOT mean-removed (N²)
    ZC  = Σᵢ f(i), f(i) = 1 if xᵢ·xᵢ₊₁ < 0 and |xᵢ − xᵢ₊₁| > threshold

``var`` is Eq. 21's VAR exactly as printed (a power, Σx²/(N−1)); ``var_mean_removed`` is the
usual sample variance, reported beside it. Both need N ≥ 2 and raise :class:`FeatureError`
otherwise, as MAV and RMS do for N = 0: a feature is never a silent NaN.

Zero crossings. Eq. 21's test compares the jump between two consecutive samples with the
threshold. On a 500 Hz filtered force the jump at a real crossing is tiny: a 50 N force at the
MOTomed cadence (0.13 Hz) moves by 2π·0.13·50/500 ≈ 0.08 N per sample, so any threshold large
enough to reject noise rejects every real crossing too, and a threshold small enough to keep
them counts noise chatter around zero. :func:`zero_crossings_eq21` implements the printed form
for reference and comparison. :func:`zero_crossings`, which the product uses, is the
noise-robust form with hysteresis: the signal is "positive" once it exceeds +threshold and
"negative" once it falls below −threshold, and a crossing is counted each time it goes from one
to the other; samples inside the band ±threshold change nothing. A push-pull cycle therefore
gives exactly 2 crossings whatever the sampling rate, as long as the noise cannot swing the signal
across the whole band (2·threshold) while it passes zero: the default 5 N is about 7 σ of the
filtered force's noise (≈ 0.2–0.7 N) and a small fraction of a patient's 50–75 N peaks; on the
raw force, with a few N of noise, use about 10 N.

:class:`FeatureAccumulator` computes the same features while streaming, O(1) time and memory
per sample (running sums, Welford's update for the mean-removed variance, the hysteresis state
for ZC), so a 10-minute session at 500 Hz never needs its samples kept in memory.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

__all__ = [
    "ACCUMULATOR_STATE",
    "DEFAULT_ZC_THRESHOLD_N",
    "FeatureAccumulator",
    "FeatureError",
    "MCFFeatures",
    "compute_features",
    "mav",
    "rms",
    "var",
    "var_mean_removed",
    "zero_crossings",
    "zero_crossings_eq21",
]

DEFAULT_ZC_THRESHOLD_N: Final = 5.0
"""Hysteresis half-width for :func:`zero_crossings` (N)."""


class FeatureError(ValueError):
    """Features were asked of too few samples, non-finite samples or a bad threshold."""


def _samples(x: Iterable[float], minimum: int, feature: str) -> list[float]:
    values = [float(v) for v in x]
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise FeatureError(f"{feature}: sample {i} is not finite ({v!r})")
    if len(values) < minimum:
        raise FeatureError(
            f"{feature} needs at least {minimum} sample{'s' if minimum > 1 else ''}, "
            f"got {len(values)}"
        )
    return values


def _check_threshold(threshold_n: float) -> None:
    if not (math.isfinite(threshold_n) and threshold_n >= 0.0):
        raise FeatureError(f"threshold_n must be a finite number ≥ 0 (N), got {threshold_n!r}")


def mav(x: Iterable[float]) -> float:
    """Mean absolute value of the samples ``x`` (N); needs N ≥ 1."""
    values = _samples(x, 1, "MAV")
    return math.fsum(abs(v) for v in values) / len(values)


def rms(x: Iterable[float]) -> float:
    """Root mean square of the samples ``x`` (N); needs N ≥ 1."""
    values = _samples(x, 1, "RMS")
    return math.sqrt(math.fsum(v * v for v in values) / len(values))


def var(x: Iterable[float]) -> float:
    """Eq. 21's VAR as printed, Σxᵢ²/(N−1) (N²), not mean-removed; needs N ≥ 2."""
    values = _samples(x, 2, "VAR")
    return math.fsum(v * v for v in values) / (len(values) - 1)


def var_mean_removed(x: Iterable[float]) -> float:
    """The sample variance Σ(xᵢ − x̄)²/(N−1) (N²); needs N ≥ 2."""
    values = _samples(x, 2, "mean-removed VAR")
    mean = math.fsum(values) / len(values)
    return math.fsum((v - mean) * (v - mean) for v in values) / (len(values) - 1)


def zero_crossings_eq21(x: Iterable[float], threshold_n: float) -> int:
    """Eq. 21's ZC exactly as printed: the i with xᵢ·xᵢ₊₁ < 0 and |xᵢ − xᵢ₊₁| > threshold.

    Inputs: samples (N), threshold on the consecutive difference (N, ≥ 0). Output: a count.
    Undercounts on densely sampled smooth signals; see the module docstring.
    """
    _check_threshold(threshold_n)
    values = _samples(x, 0, "ZC")
    return sum(1 for a, b in itertools.pairwise(values) if a * b < 0.0 and abs(a - b) > threshold_n)


def _level(v: float, threshold_n: float) -> int:
    if v > threshold_n:
        return 1
    if v < -threshold_n:
        return -1
    return 0


def zero_crossings(x: Iterable[float], threshold_n: float = DEFAULT_ZC_THRESHOLD_N) -> int:
    """Zero crossings with hysteresis: moves from below −threshold to above +threshold or back.

    Inputs: samples (N), hysteresis half-width (N, ≥ 0; 0 counts plain sign changes, skipping
    exact zeros). Output: the number of crossings (2 per push-pull cycle).
    """
    _check_threshold(threshold_n)
    values = _samples(x, 0, "ZC")
    side = 0
    count = 0
    for v in values:
        level = _level(v, threshold_n)
        if level not in (0, side):
            if side != 0:
                count += 1
            side = level
    return count


@dataclass(frozen=True, slots=True)
class MCFFeatures:
    """Eq. 21 features of one MCF record.

    ``var_n2`` is VAR as printed (Σx²/(N−1)); ``var_mean_removed_n2`` the sample variance;
    ``zc`` the hysteresis zero-crossing count of :func:`zero_crossings`.
    """

    mav_n: float
    rms_n: float
    var_n2: float
    var_mean_removed_n2: float
    zc: int
    n_samples: int

    def __reduce__(self) -> tuple[type[MCFFeatures], tuple[float, float, float, float, int, int]]:
        # Pickled by value (worker processes return summaries): a compiled frozen dataclass
        # cannot be restored attribute by attribute.
        return MCFFeatures, (
            self.mav_n, self.rms_n, self.var_n2, self.var_mean_removed_n2, self.zc,
            self.n_samples,
        )  # fmt: skip


def compute_features(
    x: Iterable[float], zc_threshold_n: float = DEFAULT_ZC_THRESHOLD_N
) -> MCFFeatures:
    """All four features of the samples ``x`` (N), with the ZC hysteresis ``zc_threshold_n`` (N).

    Needs N ≥ 2 (VAR divides by N − 1); raises :class:`FeatureError` otherwise or on a
    non-finite sample.
    """
    _check_threshold(zc_threshold_n)
    values = _samples(x, 2, "MCF features")
    return MCFFeatures(
        mav_n=mav(values),
        rms_n=rms(values),
        var_n2=var(values),
        var_mean_removed_n2=var_mean_removed(values),
        zc=zero_crossings(values, zc_threshold_n),
        n_samples=len(values),
    )


ACCUMULATOR_STATE: tuple[str, ...] = (
    "_m2", "_mean", "_n", "_side", "_sum_abs", "_sum_sq", "_threshold_n", "_zc",
)  # fmt: skip
"""The attributes holding a ``FeatureAccumulator``'s whole state, for checkpoints
(``controller.link.tally``): a compiled class has no ``__slots__`` to read them from. Not
``Final``: mypyc drops the value of a ``Final`` tuple (docs/realtime.md)."""


class FeatureAccumulator:
    """Streaming Eq. 21 features: ``add`` one sample at a time (O(1)), read ``features()``.

    ``features()`` equals :func:`compute_features` on the same samples up to float rounding.
    """

    __slots__ = ("_m2", "_mean", "_n", "_side", "_sum_abs", "_sum_sq", "_threshold_n", "_zc")

    def __init__(self, zc_threshold_n: float = DEFAULT_ZC_THRESHOLD_N) -> None:
        _check_threshold(zc_threshold_n)
        self._threshold_n = float(zc_threshold_n)
        self._n = 0
        self._sum_abs = 0.0
        self._sum_sq = 0.0
        self._mean = 0.0
        self._m2 = 0.0
        self._side = 0
        self._zc = 0

    @property
    def n_samples(self) -> int:
        """How many samples have been added."""
        return self._n

    @property
    def zc_threshold_n(self) -> float:
        """The zero-crossing hysteresis half-width (N)."""
        return self._threshold_n

    def reset(self) -> None:
        """Forget every sample."""
        self._n = 0
        self._sum_abs = self._sum_sq = self._mean = self._m2 = 0.0
        self._side = self._zc = 0

    def add(self, x_n: float) -> None:
        """Add one sample (N); raises :class:`FeatureError` if it is not finite."""
        if not math.isfinite(x_n):
            raise FeatureError(f"sample {self._n} is not finite ({x_n!r})")
        self._n += 1
        self._sum_abs += abs(x_n)
        self._sum_sq += x_n * x_n
        delta = x_n - self._mean
        self._mean += delta / self._n
        self._m2 += delta * (x_n - self._mean)
        level = _level(x_n, self._threshold_n)
        if level not in (0, self._side):
            if self._side != 0:
                self._zc += 1
            self._side = level

    def extend(self, xs: Iterable[float]) -> None:
        """Add every sample of ``xs`` (N) in order."""
        for x_n in xs:
            self.add(float(x_n))

    def features(self) -> MCFFeatures:
        """The features of the samples so far; needs at least 2 (raises :class:`FeatureError`)."""
        n = self._n
        if n < 2:
            raise FeatureError(f"MCF features need at least 2 samples, got {n}")
        return MCFFeatures(
            mav_n=self._sum_abs / n,
            rms_n=math.sqrt(self._sum_sq / n),
            var_n2=self._sum_sq / (n - 1),
            var_mean_removed_n2=max(0.0, self._m2) / (n - 1),
            zc=self._zc,
            n_samples=n,
        )
