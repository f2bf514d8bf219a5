from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from participation.base import Array, ModelError
from participation.baselines import Majority, OrdinalLogit
from participation.dataset import Dataset, build_dataset
from participation.evaluate import (
    METRICS,
    MODEL_NAMES,
    PAPER_RESULTS,
    CVConfig,
    CVResult,
    best_model,
    cross_validate,
    evaluate,
    format_table,
    kfold_splits,
    make_models,
    round_scores,
    session_metrics,
    summarise,
    wilson_interval,
)
from tests.participation.records import sweep_records


@dataclass
class _Spy:
    """A model that records what it was fitted on and predicts each session's id."""

    seed: int = 0
    fitted: list[set[object]] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)

    @property
    def name(self) -> str:
        return "spy"

    @property
    def inputs(self) -> tuple[str, ...]:
        return ("mav_n",)

    def with_seed(self, seed: int) -> _Spy:
        self.seeds.append(seed)
        return self

    def fit(self, data: Dataset) -> _Spy:
        self.fitted.append({r.session_id for r in data.records})
        return self

    def predict(self, data: Dataset) -> Array:
        # Predictions that reveal, per session, which fit made them.
        return np.array([float(len(self.fitted))] * len(data))


def _two_subjects() -> Dataset:
    return build_dataset(
        sweep_records("A", preferred_n=25.0, seed=1)
        + sweep_records("B", preferred_n=18.0, seed=2, start_id=100)
    )


def test_wilson_interval_known_values() -> None:
    low, high = wilson_interval(0.6, 10)
    assert (low, high) == (pytest.approx(0.3127, abs=1e-4), pytest.approx(0.8318, abs=1e-4))
    assert wilson_interval(1.0, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    assert wilson_interval(0.0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert wilson_interval(0.5, 0) == (0.0, 1.0)


def test_paper_results_are_its_three_subjects() -> None:
    assert [v["within_025"] for v in PAPER_RESULTS.values()] == [0.6, 0.8, 0.7]
    assert all(v["within_05"] == 1.0 and v["n_test"] == 10 for v in PAPER_RESULTS.values())


def test_three_folds_of_thirty_are_the_papers_20_10_split() -> None:
    splits = kfold_splits(30, 3, np.random.default_rng(0))
    tests = [set(test.tolist()) for _, test in splits]
    assert [len(t) for t in tests] == [10, 10, 10]
    assert set().union(*tests) == set(range(30))
    for train, test in splits:
        assert len(train) == 20
        assert not set(train.tolist()) & set(test.tolist())
    with pytest.raises(ModelError, match="at least 3 sessions"):
        kfold_splits(2, 3, np.random.default_rng(0))


def test_every_fit_sees_only_its_training_part() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    spy = _Spy()
    result = cross_validate(spy, data, CVConfig(folds=3, repeats=4, seed=5))  # type: ignore[arg-type]
    assert len(spy.fitted) == 12
    assert len(set(spy.seeds)) == 12  # every fold fits with its own seed
    ids = [r.session_id for r in data.records]
    for repeat in range(4):
        # Each session is predicted once per repeat by a fit whose training part excludes it.
        for i, session_id in enumerate(ids):
            fit_index = int(result.predictions[repeat, i]) - 1
            assert session_id not in spy.fitted[fit_index]
            assert fit_index // 3 == repeat
        assert len({int(p) for p in result.predictions[repeat]}) == 3


def test_round_scores_and_session_metrics() -> None:
    np.testing.assert_array_equal(round_scores(np.array([0.2, 2.5, 3.49, 7.0])), [1, 3, 3, 5])
    y = np.array([3.0, 3.0, 1.0, 5.0])
    predictions = np.array([3.2, 2.6, 2.2, 9.0])
    m = session_metrics(y, predictions)
    np.testing.assert_array_equal(m["within_025"], [1, 0, 0, 1])  # 9 clips to 5
    np.testing.assert_array_equal(m["within_05"], [1, 1, 0, 1])
    np.testing.assert_array_equal(m["exact_rounded"], [1, 1, 0, 1])
    np.testing.assert_array_equal(m["within_1_rounded"], [1, 1, 1, 1])
    np.testing.assert_allclose(m["mae"], [0.2, 0.4, 1.2, 0.0])
    np.testing.assert_allclose(m["mae_rounded"], [0.0, 0.0, 1.0, 0.0])


def test_summary_averages_repeats_per_session_and_counts_sessions_for_intervals() -> None:
    y = np.array([1.0, 2.0, 3.0, 4.0])
    predictions = np.array([[1.0, 2.0, 3.0, 1.0], [1.0, 2.0, 1.0, 1.0]])
    summary = summarise(CVResult("x", y, predictions), CVConfig(bootstrap=500))
    exact = summary.metrics["exact_rounded"]
    assert exact.value == pytest.approx((3 / 4 + 2 / 4) / 2)
    assert (exact.low, exact.high) == pytest.approx(wilson_interval(exact.value, 4))
    mae = summary.metrics["mae"]
    assert mae.value == pytest.approx((3 / 4 + 5 / 4) / 2)
    assert mae.low <= mae.value <= mae.high
    assert summary.n_sessions == 4 and summary.repeats == 2


def test_evaluate_rows_per_subject_and_pooled() -> None:
    data = _two_subjects()
    seen: list[tuple[str, str]] = []
    models = (OrdinalLogit(inputs=("log_rms_n",)), Majority())
    config = CVConfig(repeats=2, bootstrap=200)
    result = evaluate(data, models, config, progress=lambda m, s: seen.append((m, s)))
    assert [(r.subject, r.model) for r in result.rows] == [
        ("A", "ordinal"), ("A", "majority"), ("B", "ordinal"), ("B", "majority"),
        ("pooled", "ordinal"), ("pooled", "majority"),
    ]  # fmt: skip
    assert seen == [(r.model, r.subject) for r in result.rows]
    assert result.row("ordinal", "pooled").summary.n_sessions == 60
    assert result.row("majority", "A").scope == "subject"
    # The model that reads the signal the scores come from beats chance by a wide margin.
    for subject in ("A", "B"):
        learnt = result.row("ordinal", subject).summary.metrics["mae"]
        chance = result.row("majority", subject).summary.metrics["mae"]
        assert learnt.high < chance.value
    assert best_model(result, "A") == "ordinal"
    assert best_model(result, "A", metric="exact_rounded") == "ordinal"
    table = format_table(result)
    assert len(table.splitlines()) == 2 + len(result.rows)
    out = json.loads(json.dumps(result.as_dict()))
    assert len(out["rows"]) == 6
    assert set(METRICS) <= set(out["rows"][0])
    assert out["protocol"]["folds"] == 3


def test_small_subjects_are_skipped_and_nothing_left_is_an_error() -> None:
    data = build_dataset(
        sweep_records("A", preferred_n=25.0) + sweep_records("B", preferred_n=25.0)[:4]
    )
    result = evaluate(data, (Majority(),), CVConfig(repeats=1, bootstrap=10), pooled=False)
    assert [r.subject for r in result.rows] == ["A"]
    tiny = build_dataset(sweep_records("B", preferred_n=25.0)[:4])
    with pytest.raises(ModelError, match="6 sessions with a questionnaire score"):
        evaluate(tiny, (Majority(),), CVConfig(repeats=1))


def test_models_by_name() -> None:
    assert MODEL_NAMES == ("pso-bp", "bp", "ridge", "knn", "boosting", "ordinal", "majority")
    assert [m.name for m in make_models(["ridge", "pso-bp"])] == ["ridge", "pso-bp"]
    assert make_models(["pso-bp"], include_params=False)[0].inputs == (
        "mav_n", "rms_n", "var_n2", "zc",
    )  # fmt: skip
    with pytest.raises(ModelError, match="unknown model 'svm'"):
        make_models(["svm"])
    with pytest.raises(ModelError, match="unknown metric"):
        best_model(evaluate(_two_subjects(), (Majority(),), CVConfig(repeats=1)), metric="r2")
