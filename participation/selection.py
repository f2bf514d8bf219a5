"""Choosing a model by cross-validation, and measuring what that choice is worth (nested CV).

The product picks, for a subject or the pooled sessions, the candidate with the lowest
cross-validated MAE (:func:`choose_by_mae`). Reporting that same MAE as the chosen model's error
is optimistic: the choice was made on the very folds that score it, so the winner of seven
noisy estimates is favoured by its noise. **Nested cross-validation** measures the procedure
instead: every outer fold runs the whole choice — an inner cross-validation of every
candidate — on its training part alone, fits the winner there and predicts the outer test
sessions, which neither the inner folds nor the fit have seen. The difference between the
non-nested MAE of the chosen model and the nested MAE is the optimism of choosing.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from participation.base import Model, ModelError, SeededModel
from participation.dataset import Dataset
from participation.evaluate import (
    CVConfig,
    CVResult,
    MetricSummary,
    cross_validate,
    kfold_splits,
    summarise,
)

__all__ = [
    "NESTED_CONFIG",
    "NestedResult",
    "SelectionEstimate",
    "choose_by_mae",
    "estimate_selection",
    "nested_cross_validate",
    "nested_minimum",
    "select_model",
]


NESTED_CONFIG: Final = CVConfig(repeats=2)
"""Default outer protocol of the nested cross-validation: 2 × repeated 3-fold."""


def choose_by_mae(scored: Sequence[tuple[float, str]]) -> tuple[float, str]:
    """The (MAE, model) pair with the lowest MAE; ties go to the name first in sort order.

    Raises:
        ModelError: nothing to choose from.
    """
    if not scored:
        raise ModelError("no candidate model to choose from")
    return min(scored)


def select_model(models: Sequence[Model], data: Dataset, config: CVConfig) -> str:
    """The name of the candidate with the lowest cross-validated MAE on ``data``.

    A candidate that cannot be fitted on these sessions (too few for it) is not eligible.

    Raises:
        ModelError: no candidate could be cross-validated on ``data``.
    """
    scored = []
    failures = []
    for model in models:
        try:
            result = cross_validate(model, data, config)
        except ModelError as exc:
            failures.append(f"{model.name}: {exc}")
            continue
        scored.append((summarise(result, config).metrics["mae"].value, model.name))
    if not scored:
        raise ModelError("no candidate could be cross-validated: " + "; ".join(failures))
    return choose_by_mae(scored)[1]


@dataclass(frozen=True)
class NestedResult:
    """Out-of-fold predictions of the selection procedure.

    Attributes:
        result: the predictions as a :class:`CVResult` named ``"selected"`` (repeats, n).
        choices: the model chosen in each outer fold, repeat by repeat.
    """

    result: CVResult
    choices: tuple[tuple[str, ...], ...]

    def choice_counts(self) -> dict[str, int]:
        """How often each model won an outer fold."""
        return dict(Counter(name for repeat in self.choices for name in repeat))


def nested_minimum(folds: int) -> int:
    """Fewest sessions for nested ``folds``-fold CV: every inner fold gets a test session."""
    return folds * folds


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def nested_cross_validate(
    models: Sequence[Model],
    data: Dataset,
    outer: CVConfig = NESTED_CONFIG,
    inner_repeats: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> NestedResult:
    """Nested K-fold cross-validation of "choose the lowest-MAE model, then fit it".

    Args:
        models: the candidates.
        data: sessions with scores.
        outer: folds, repeats and seed of the outer cross-validation.
        inner_repeats: repeats of each inner cross-validation (same K as the outer).
        progress: called with (outer folds done, outer folds in all).

    Raises:
        ModelError: too few sessions for the outer or the inner folds, or no candidate.
    """
    if not models:
        raise ModelError("nested cross-validation needs at least one candidate model")
    n = len(data)
    needed = nested_minimum(outer.folds)
    if n < needed:
        raise ModelError(
            f"nested {outer.folds}-fold cross-validation needs at least {needed} sessions, got {n}"
        )
    predictions = np.empty((outer.repeats, n))
    rng = np.random.default_rng(outer.seed)
    choices: list[tuple[str, ...]] = []
    total = outer.repeats * outer.folds
    done = 0
    for repeat in range(outer.repeats):
        chosen_here: list[str] = []
        for fold, (train, test) in enumerate(kfold_splits(n, outer.folds, rng)):
            training = data.subset(train)
            inner = CVConfig(
                folds=outer.folds,
                repeats=inner_repeats,
                seed=_seed(outer.seed, repeat, fold, 1),
                confidence=outer.confidence,
                bootstrap=1,
            )
            name = select_model(models, training, inner)
            model = next(m for m in models if m.name == name)
            if isinstance(model, SeededModel):
                model = model.with_seed(_seed(outer.seed, repeat, fold, 2))
            predictions[repeat, test] = model.fit(training).predict(data.subset(test))
            chosen_here.append(name)
            done += 1
            if progress is not None:
                progress(done, total)
        choices.append(tuple(chosen_here))
    return NestedResult(
        CVResult(model="selected", y=data.y.copy(), predictions=predictions), tuple(choices)
    )


@dataclass(frozen=True)
class SelectionEstimate:
    """The model chosen on all of a scope's sessions and two estimates of its error.

    Attributes:
        chosen: the model the whole-data cross-validation chose.
        non_nested: that model's metrics on the folds that chose it (optimistic).
        nested: the selection procedure's metrics under nested cross-validation.
        choices: how often each model won an outer fold.
    """

    chosen: str
    non_nested: MetricSummary
    nested: MetricSummary
    choices: dict[str, int]

    @property
    def optimism_mae(self) -> float:
        """Nested MAE minus the non-nested MAE of the chosen model (score points)."""
        return self.nested.metrics["mae"].value - self.non_nested.metrics["mae"].value

    def as_dict(self) -> dict[str, Any]:
        return {
            "chosen": self.chosen,
            "non_nested": {k: iv.as_dict() for k, iv in self.non_nested.metrics.items()},
            "nested": {k: iv.as_dict() for k, iv in self.nested.metrics.items()},
            "nested_repeats": self.nested.repeats,
            "optimism_mae": self.optimism_mae,
            "choices": dict(self.choices),
        }


def estimate_selection(
    chosen: str,
    non_nested: MetricSummary,
    models: Sequence[Model],
    data: Dataset,
    outer: CVConfig = NESTED_CONFIG,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> SelectionEstimate:
    """A :class:`SelectionEstimate` for ``chosen`` (already picked on ``data``) by nested CV."""
    nested = nested_cross_validate(models, data, outer, progress=progress)
    return SelectionEstimate(
        chosen=chosen,
        non_nested=non_nested,
        nested=summarise(nested.result, outer),
        choices=nested.choice_counts(),
    )
