"""What every participation model is.

A *model* is an immutable description (its inputs and hyperparameters, a seed) that can be
fitted to a :class:`~participation.dataset.Dataset` any number of times; fitting returns a
*predictor* holding the learnt state. Cross-validation therefore fits a fresh predictor per
fold from the same model, and nothing learnt on one fold (weights, input scaling) can leak
into another.

The scalars, the array type and the error tree live in :mod:`participation.errors` (which
:mod:`participation.dataset` imports too, so the two modules no longer import each other);
they are re-exported here for the modules and scripts that import them from ``base``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from participation.dataset import Dataset
from participation.errors import (
    SCORE_MAX,
    SCORE_MIN,
    Array,
    DatasetError,
    ModelError,
    ParticipationError,
)

__all__ = [
    "SCORE_MAX",
    "SCORE_MIN",
    "Array",
    "DatasetError",
    "Model",
    "ModelError",
    "ParticipationError",
    "Predictor",
    "SeededModel",
]


class Predictor(Protocol):
    """A fitted model."""

    def predict(self, data: Dataset) -> Array:
        """Predicted questionnaire scores of ``data``'s sessions (raw, not rounded), shape (n,)."""
        ...


class Model(Protocol):
    """An unfitted model: a name, the input columns it reads, and ``fit``."""

    @property
    def name(self) -> str:
        """Short identifier used in tables and JSON (``pso-bp``, ``ridge`` …)."""
        ...

    @property
    def inputs(self) -> tuple[str, ...]:
        """The dataset columns the model reads (see ``participation.dataset.COLUMNS``)."""
        ...

    def fit(self, data: Dataset) -> Predictor:
        """Learn from ``data`` (sessions with scores); returns the predictor.

        Raises:
            ModelError: too few sessions for the model.
        """
        ...


@runtime_checkable
class SeededModel(Model, Protocol):
    """A model with randomness in its fit: cross-validation gives each fit its own seed."""

    def with_seed(self, seed: int) -> SeededModel:
        """The same model with another seed."""
        ...
