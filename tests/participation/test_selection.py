from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from participation import selection
from participation.base import Array, Model, ModelError
from participation.baselines import KNN, Majority, Ridge
from participation.dataset import Dataset, build_dataset
from participation.evaluate import CVConfig, cross_validate, summarise
from participation.selection import (
    choose_by_mae,
    estimate_selection,
    nested_cross_validate,
    select_model,
)
from tests.participation.records import sweep_records


@dataclass
class _Recorder:
    """A constant model that records the sessions of every fit and of every prediction."""

    label: str
    value: float
    log: list[tuple[str, str, frozenset[object]]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.label

    @property
    def inputs(self) -> tuple[str, ...]:
        return ()

    def fit(self, data: Dataset) -> _Recorder:
        self.log.append((self.label, "fit", frozenset(r.session_id for r in data.records)))
        return self

    def predict(self, data: Dataset) -> Array:
        self.log.append((self.label, "predict", frozenset(r.session_id for r in data.records)))
        return np.full(len(data), self.value)


def _data() -> Dataset:
    return build_dataset(sweep_records("A", preferred_n=25.0, seed=3))


def test_choose_by_mae_takes_the_lowest_and_breaks_ties_by_name() -> None:
    assert choose_by_mae([(0.5, "ridge"), (0.4, "knn"), (0.4, "bp")]) == (0.4, "bp")
    with pytest.raises(ModelError, match="no candidate"):
        choose_by_mae([])


def test_nested_choice_never_sees_the_outer_test_sessions(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    data = _data()
    log: list[tuple[str, str, frozenset[object]]] = []
    real_select = selection.select_model

    def marked_select(models: list[Model], training: Dataset, config: CVConfig) -> str:
        log.append(("-", "choose", frozenset(r.session_id for r in training.records)))
        return real_select(models, training, config)

    monkeypatch.setattr(selection, "select_model", marked_select)
    candidates = [_Recorder("low", 2.0, log), _Recorder("high", 4.0, log)]
    outer = CVConfig(folds=3, repeats=2, seed=4)
    nested = nested_cross_validate(candidates, data, outer)  # type: ignore[arg-type]
    everything = frozenset(r.session_id for r in data.records)
    marks = [i for i, entry in enumerate(log) if entry[1] == "choose"]
    assert len(marks) == outer.repeats * outer.folds
    tested: list[frozenset[object]] = []
    for mark, end in zip(marks, [*marks[1:], len(log)], strict=True):
        training = log[mark][2]
        outer_test = everything - training
        segment = log[mark + 1 : end]
        # The inner cross-validation and the final fit learn from the training part only ...
        fits = [sessions for _, kind, sessions in segment if kind == "fit"]
        assert len(fits) == 2 * 3 + 1
        assert all(sessions <= training for sessions in fits)
        # ... and the outer test sessions are predicted once, by the fit made last.
        assert segment[-1][1] == "predict" and segment[-1][2] == outer_test
        assert all(not (sessions & outer_test) for _, _, sessions in segment[:-1])
        tested.append(outer_test)
    for repeat in range(outer.repeats):
        assert frozenset().union(*tested[3 * repeat : 3 * repeat + 3]) == everything
    assert nested.result.predictions.shape == (2, len(everything))
    assert len(nested.choices) == 2 and all(len(r) == 3 for r in nested.choices)
    assert set(np.unique(nested.result.predictions)) <= {2.0, 4.0}


def test_nested_estimate_reflects_the_choice_made_in_each_fold() -> None:
    data = _data()
    models = [Ridge(), KNN(), Majority()]
    config = CVConfig(folds=3, repeats=2, seed=0)
    chosen = select_model(models, data, CVConfig(repeats=2, seed=0))
    non_nested = summarise(
        cross_validate(next(m for m in models if m.name == chosen), data, config), config
    )
    estimate = estimate_selection(chosen, non_nested, models, data, config)
    assert estimate.chosen == chosen
    assert sum(estimate.choices.values()) == 6
    assert set(estimate.choices) <= {"ridge", "knn", "majority"}
    assert estimate.nested.n_sessions == len(data)
    out = estimate.as_dict()
    assert out["optimism_mae"] == pytest.approx(
        out["nested"]["mae"]["value"] - out["non_nested"]["mae"]["value"]
    )


def test_choosing_among_noise_is_optimistic_and_nested_cv_says_so() -> None:
    """Candidates that predict pure noise: the best of them looks good on the folds that chose
    it, while the nested estimate stays at the noise level."""
    data = _data()
    rng = np.random.default_rng(11)
    guesses = [rng.uniform(1.0, 5.0, size=len(data)) for _ in range(12)]

    @dataclass
    class Lookup:
        index: int

        @property
        def name(self) -> str:
            return f"guess-{self.index:02d}"

        @property
        def inputs(self) -> tuple[str, ...]:
            return ()

        def fit(self, train: Dataset) -> Lookup:
            return self

        def predict(self, part: Dataset) -> Array:
            position = {r.session_id: i for i, r in enumerate(data.records)}
            return guesses[self.index][[position[r.session_id] for r in part.records]]

    models = [Lookup(i) for i in range(12)]
    config = CVConfig(folds=3, repeats=1, seed=0)
    scored = [
        (summarise(cross_validate(m, data, config), config).metrics["mae"].value, m.name)
        for m in models  # type: ignore[arg-type]
    ]
    best_mae, _ = choose_by_mae(scored)
    mean_mae = float(np.mean([mae for mae, _ in scored]))
    nested = summarise(nested_cross_validate(models, data, config).result, config)  # type: ignore[arg-type]
    assert best_mae < mean_mae
    assert nested.metrics["mae"].value > best_mae


def test_too_few_sessions_for_nested_cv_is_a_clear_error() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0)[:8])
    with pytest.raises(ModelError, match="at least 9 sessions, got 8"):
        nested_cross_validate([Majority()], data)
    with pytest.raises(ModelError, match="at least one candidate"):
        nested_cross_validate([], data)
