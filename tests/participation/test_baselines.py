from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from participation.base import ModelError
from participation.baselines import (
    KNN,
    ORDINAL_INPUTS,
    GradientBoosting,
    Majority,
    OrdinalLogit,
    PlainBP,
    Ridge,
)
from participation.dataset import Dataset, SessionRecord, build_dataset
from participation.psobp import PSOBP, BPConfig
from tests.participation.records import sweep_records


def _data(xs: list[float], ys: list[float], mode: str = "motomed") -> Dataset:
    """Sessions whose MAV is x (and F_i = x / 2), with score y."""
    records = [
        SessionRecord(
            session_id=i, subject="A", mode=mode, mav_n=x, rms_n=x, var_n2=x * x, zc=10,  # type: ignore[arg-type]
            k_l_mm_per_n_s=7.5, f_i_n=x / 2.0, v_lm_mm_s=70.0, score=int(y),
        )
        for i, (x, y) in enumerate(zip(xs, ys, strict=True))
    ]  # fmt: skip
    return Dataset(tuple(records), np.array(ys, dtype=np.float64))


def test_ridge_without_penalty_recovers_a_linear_rule() -> None:
    xs = [10.0, 14.0, 18.0, 22.0, 26.0, 30.0]
    data = _data(xs, [1.0, 2.0, 3.0, 4.0, 5.0, 5.0])
    exact = Dataset(data.records, 0.1 * np.array(xs) + 1.0)
    predicted = Ridge(inputs=("mav_n",), alpha=0.0).fit(exact).predict(exact)
    np.testing.assert_allclose(predicted, exact.y, atol=1e-9)
    shrunk = Ridge(inputs=("mav_n",), alpha=100.0).fit(exact).predict(exact)
    # The penalty pulls the slope toward 0, never the intercept (the mean is kept).
    assert np.ptp(shrunk) < np.ptp(exact.y)
    assert shrunk.mean() == pytest.approx(exact.y.mean())


def test_knn_averages_the_k_nearest() -> None:
    data = _data([10.0, 11.0, 20.0, 21.0, 40.0], [1.0, 2.0, 4.0, 4.0, 5.0])
    one = KNN(inputs=("mav_n",), k=1).fit(data)
    np.testing.assert_array_equal(one.predict(data), data.y)
    query = _data([10.4], [1.0])
    assert KNN(inputs=("mav_n",), k=2).fit(data).predict(query)[0] == pytest.approx(1.5)
    everyone = KNN(inputs=("mav_n",), k=50).fit(data).predict(query)[0]
    assert everyone == pytest.approx(data.y.mean())


def test_boosting_fits_a_step_and_is_deterministic() -> None:
    xs = [float(v) for v in range(10, 40, 2)]
    ys = [1.0 if x < 25 else 4.0 for x in xs]
    data = _data(xs, ys)
    model = GradientBoosting(inputs=("mav_n", "f_i_n"), n_estimators=50, learning_rate=0.3)
    predicted = model.fit(data).predict(data)
    np.testing.assert_allclose(predicted, ys, atol=0.05)
    np.testing.assert_array_equal(predicted, model.fit(data).predict(data))
    with pytest.raises(ModelError, match="learning_rate"):
        GradientBoosting(learning_rate=0.0)


def test_ordinal_recovers_a_proportional_odds_rule() -> None:
    rng = np.random.default_rng(1)
    xs = rng.uniform(10.0, 40.0, size=400)
    latent = 3.0 * np.log(xs / 20.0) / 0.5 + rng.logistic(size=xs.size)
    ys = 1.0 + np.searchsorted([-3.0, -1.0, 1.0, 3.0], latent)
    data = _data(xs.tolist(), ys.tolist())
    predictor = OrdinalLogit(inputs=("log_mav_n",), penalty=0.0).fit(data)
    assert predictor.classes.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert np.all(np.diff(predictor.thresholds) > 0.0)
    # β is per standard deviation of log MAV: the true 6.0 per unit of log MAV times its sd.
    sd = np.log(xs).std()
    assert predictor.beta[0] == pytest.approx(6.0 * sd, rel=0.2)
    proba = predictor.predict_proba(data)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    assert np.all(proba >= 0.0)
    np.testing.assert_allclose(predictor.predict(data), proba @ predictor.classes)


def test_ordinal_uses_only_the_categories_it_saw() -> None:
    data = _data([10.0, 12.0, 30.0, 32.0], [2.0, 2.0, 4.0, 4.0])
    predictor = OrdinalLogit(inputs=("mav_n",)).fit(data)
    assert predictor.classes.tolist() == [2.0, 4.0]
    predicted = predictor.predict(data)
    assert np.all((predicted >= 2.0) & (predicted <= 4.0))
    assert predicted[0] < 3.0 < predicted[-1]
    constant = OrdinalLogit(inputs=("mav_n",)).fit(_data([10.0, 30.0], [3.0, 3.0]))
    np.testing.assert_array_equal(constant.predict(data), 3.0)


def test_default_ordinal_inputs() -> None:
    assert ORDINAL_INPUTS == ("log_rms_n", "log_k_l", "mode_cpm")
    assert OrdinalLogit().inputs == ORDINAL_INPUTS


def test_majority_is_the_most_frequent_score() -> None:
    assert Majority().fit(_data([1.0] * 5, [1, 2, 2, 3, 5])).predict(_data([9.0], [1]))[0] == 2.0
    # A tie goes to the score nearest the median (here 3 and 4 tie; the median is 3.5 → 3).
    tied = _data([1.0] * 6, [1.0, 3.0, 3.0, 4.0, 4.0, 5.0])
    assert Majority().fit(tied).predict(tied)[0] == 3.0


def test_plain_bp_is_not_pso_bp() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    plain = PlainBP(seed=1, bp=BPConfig(epochs=20))
    first = plain.fit(data).predict(data)
    np.testing.assert_array_equal(first, plain.fit(data).predict(data))
    assert not np.array_equal(first, plain.with_seed(2).fit(data).predict(data))
    assert plain.name == "bp" and PSOBP().name == "pso-bp"
    assert math.isfinite(float(first.sum()))


def test_models_refuse_too_little_data() -> None:
    one = _data([10.0], [3.0])
    with pytest.raises(ModelError, match="ridge needs at least 2"):
        Ridge().fit(one)
    with pytest.raises(ModelError, match="ordinal needs at least 2"):
        OrdinalLogit().fit(one)
    with pytest.raises(ModelError, match="k must be ≥ 1"):
        KNN(k=0)


BEFORE = Path(__file__).parent / "data" / "baselines_before_libraries.json"
"""Predictions of the hand-written numpy baselines, stored just before they were replaced by
scikit-learn and statsmodels: three 40/20 splits of two subjects' sweeps."""


@pytest.mark.parametrize(
    ("model", "max_error", "mean_error"),
    [
        (Ridge(), 1e-9, 1e-9),
        (KNN(), 0.0, 0.0),
        # Trees: two of the three splits agree to the last bit; on the third, scikit-learn's
        # random feature order breaks ties between equally good splits differently.
        (GradientBoosting(), 0.1, 0.03),
        (OrdinalLogit(), 1e-6, 1e-6),
    ],
    ids=lambda v: getattr(v, "name", ""),
)
def test_library_models_reproduce_the_hand_written_ones(
    model: Ridge | KNN | GradientBoosting | OrdinalLogit, max_error: float, mean_error: float
) -> None:
    with BEFORE.open(encoding="utf-8") as f:
        before = json.load(f)
    data = build_dataset(
        sweep_records("A", preferred_n=25.0, seed=1)
        + sweep_records("B", preferred_n=18.0, seed=2, start_id=100)
    )
    errors = []
    for split in before["splits"]:
        train, test = np.array(split["train"]), np.array(split["test"])
        predicted = model.fit(data.subset(train)).predict(data.subset(test))
        errors.append(np.abs(predicted - np.array(split["predictions"][model.name])))
    every = np.concatenate(errors)
    assert every.max() <= max_error
    assert every.mean() <= mean_error
