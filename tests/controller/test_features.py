from __future__ import annotations

import math
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.features import (
    ACCUMULATOR_STATE,
    FeatureAccumulator,
    FeatureError,
    MCFFeatures,
    compute_features,
    mav,
    rms,
    var,
    var_mean_removed,
    zero_crossings,
    zero_crossings_eq21,
)
from controller.kalman import ScalarKalman

# Hand-computed: Σ|x| = 14, Σx² = 54, mean 0.4, Σ(x − mean)² = 54 − 5·0.16 = 53.2.
SMALL = [3.0, -4.0, 0.0, 5.0, -2.0]

RATE_HZ = 500.0
MOTOMED_HZ = 8.0 / 60.0


def test_hand_computed_values() -> None:
    assert mav(SMALL) == pytest.approx(2.8)
    assert rms(SMALL) == pytest.approx(math.sqrt(10.8))
    assert var(SMALL) == pytest.approx(13.5)
    assert var_mean_removed(SMALL) == pytest.approx(13.3)


def test_var_is_not_mean_removed() -> None:
    constant = [10.0, 10.0, 10.0]
    assert var(constant) == pytest.approx(150.0)
    assert var_mean_removed(constant) == 0.0


@pytest.mark.parametrize(("threshold_n", "expected"), [(0.0, 2), (5.0, 2), (6.9, 2), (7.0, 0)])
def test_eq21_zero_crossings_by_hand(threshold_n: float, expected: int) -> None:
    # Pairs (3, −4) and (5, −2) change sign with a jump of 7; pairs touching 0 have product 0.
    assert zero_crossings_eq21(SMALL, threshold_n) == expected


@pytest.mark.parametrize(("threshold_n", "expected"), [(0.0, 3), (1.5, 3), (2.5, 2), (3.5, 1)])
def test_hysteresis_zero_crossings_by_hand(threshold_n: float, expected: int) -> None:
    # 2.5: + (3), − (−4), + (5), −2 stays inside the band. 3.5: 3 inside, − (−4), + (5).
    assert zero_crossings(SMALL, threshold_n) == expected


def test_samples_inside_the_band_never_count() -> None:
    assert zero_crossings([4.0, -4.0, 4.0, -4.0], 5.0) == 0
    assert zero_crossings([6.0, 4.0, -4.0, 4.0, 6.0], 5.0) == 0
    assert zero_crossings([6.0, 4.0, -4.0, -6.0], 5.0) == 1


def _motomed_force(cycles: int, noise_n: float, seed: int) -> list[float]:
    rng = random.Random(seed)
    n = round(cycles * RATE_HZ / MOTOMED_HZ)
    return [
        50.0 * math.cos(2 * math.pi * MOTOMED_HZ * k / RATE_HZ) + rng.gauss(0.0, noise_n)
        for k in range(n)
    ]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sinusoid_at_motomed_cadence_gives_two_crossings_per_cycle(seed: int) -> None:
    raw = _motomed_force(cycles=5, noise_n=3.0, seed=seed)
    # Raw: 3 N of noise needs a band wider than its swings (2·10 N ≈ 7 σ).
    assert zero_crossings(raw, 10.0) == 10
    filt = ScalarKalman()
    filtered = [filt.update(z) for z in raw]
    assert zero_crossings(filtered, 5.0) == 10


def test_eq21_form_miscounts_the_same_signal() -> None:
    """Why the product uses hysteresis: the printed test fails in both directions."""
    raw = _motomed_force(cycles=5, noise_n=3.0, seed=1)
    filt = ScalarKalman()
    filtered = [filt.update(z) for z in raw]
    # Filtered: a real crossing moves ≈ 0.08 N per sample, so a 1 N jump threshold drops them.
    assert zero_crossings_eq21(filtered, 1.0) < 10
    # Raw and noisy: with no threshold, chatter around zero is counted many times over.
    assert zero_crossings_eq21(raw, 0.0) > 20


def test_compute_features_bundle() -> None:
    features = compute_features(SMALL, zc_threshold_n=2.5)
    assert features.mav_n == pytest.approx(2.8)
    assert features.rms_n == pytest.approx(math.sqrt(10.8))
    assert features.var_n2 == pytest.approx(13.5)
    assert features.var_mean_removed_n2 == pytest.approx(13.3)
    assert (features.zc, features.n_samples) == (2, 5)


def test_too_few_samples_is_a_clear_error() -> None:
    for func in (var, var_mean_removed, compute_features):
        with pytest.raises(FeatureError, match="at least 2 samples, got 1"):
            func([1.0])
    for func in (mav, rms):
        with pytest.raises(FeatureError, match="at least 1 sample, got 0"):
            func([])
    acc = FeatureAccumulator()
    acc.add(1.0)
    with pytest.raises(FeatureError, match="at least 2 samples, got 1"):
        acc.features()
    assert zero_crossings([], 5.0) == 0
    assert zero_crossings_eq21([1.0], 5.0) == 0


def test_non_finite_samples_and_bad_thresholds_are_rejected() -> None:
    with pytest.raises(FeatureError, match="sample 1 is not finite"):
        rms([1.0, math.nan, 2.0])
    with pytest.raises(FeatureError, match="sample 2 is not finite"):
        FeatureAccumulator().extend([1.0, 2.0, math.inf])
    for bad in (-1.0, math.nan):
        with pytest.raises(FeatureError, match="threshold_n"):
            zero_crossings(SMALL, bad)
        with pytest.raises(FeatureError, match="threshold_n"):
            zero_crossings_eq21(SMALL, bad)
        with pytest.raises(FeatureError, match="threshold_n"):
            FeatureAccumulator(bad)


def test_accumulator_rejects_bad_sample_without_changing_state() -> None:
    acc = FeatureAccumulator(2.5)
    acc.extend(SMALL)
    before = acc.features()
    with pytest.raises(FeatureError):
        acc.add(math.nan)
    assert acc.features() == before


def test_accumulator_reset() -> None:
    acc = FeatureAccumulator(2.5)
    acc.extend([100.0, -100.0, 100.0])
    acc.reset()
    assert acc.n_samples == 0
    acc.extend(SMALL)
    assert acc.features() == compute_features(SMALL, 2.5)


def _assert_features_close(a: MCFFeatures, b: MCFFeatures, scale_n: float) -> None:
    assert a.n_samples == b.n_samples
    assert a.zc == b.zc
    assert a.mav_n == pytest.approx(b.mav_n, rel=1e-9, abs=1e-9)
    assert a.rms_n == pytest.approx(b.rms_n, rel=1e-9, abs=1e-9)
    assert a.var_n2 == pytest.approx(b.var_n2, rel=1e-9, abs=1e-9)
    # Welford vs two-pass: the rounding is relative to the signal's power, not its variance.
    tolerance = 1e-9 * max(1.0, scale_n * scale_n)
    assert a.var_mean_removed_n2 == pytest.approx(b.var_mean_removed_n2, abs=tolerance)


@given(
    x=st.lists(
        st.floats(min_value=-300.0, max_value=300.0, allow_nan=False), min_size=2, max_size=300
    ),
    threshold_n=st.floats(min_value=0.0, max_value=50.0),
)
def test_streaming_equals_batch(x: list[float], threshold_n: float) -> None:
    acc = FeatureAccumulator(threshold_n)
    for value in x:
        acc.add(value)
    scale_n = max(abs(v) for v in x)
    _assert_features_close(acc.features(), compute_features(x, threshold_n), scale_n)


@given(
    x=st.lists(st.floats(min_value=-300.0, max_value=300.0), min_size=2, max_size=300),
    split=st.integers(min_value=0, max_value=300),
)
def test_streaming_is_independent_of_how_samples_are_fed(x: list[float], split: int) -> None:
    whole = FeatureAccumulator(5.0)
    whole.extend(x)
    parts = FeatureAccumulator(5.0)
    parts.extend(x[:split])
    parts.extend(x[split:])
    assert parts.features() == whole.features()


@given(x=st.lists(st.floats(min_value=-300.0, max_value=300.0), max_size=100))
def test_feature_invariants(x: list[float]) -> None:
    if len(x) >= 2:
        f = compute_features(x, 0.0)
        assert 0.0 <= f.mav_n <= f.rms_n + 1e-9
        assert f.var_mean_removed_n2 <= f.var_n2 + 1e-9
    assert zero_crossings(x, 0.0) >= zero_crossings(x, 10.0)
    assert zero_crossings_eq21(x, 0.0) <= max(0, len(x) - 1)


def test_accumulator_state_names_its_whole_state() -> None:
    # The journal's checkpoints copy these attributes (controller.link.tally).
    slots = getattr(FeatureAccumulator, "__slots__", None)  # the sources have them
    if slots is not None:
        assert set(slots) == set(ACCUMULATOR_STATE)
    original = FeatureAccumulator()
    original.extend([1.0, -8.0, 3.0, 9.0, -0.5])
    copy = FeatureAccumulator(5.0)
    for name in ACCUMULATOR_STATE:
        setattr(copy, name, getattr(original, name))
    assert copy.features() == original.features()
    assert copy.zc_threshold_n == original.zc_threshold_n
