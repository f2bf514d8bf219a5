"""What every participation model is, and the package's errors.

A *model* is an immutable description (its inputs and hyperparameters, a seed) that can be
fitted to a :class:`~participation.dataset.Dataset` any number of times; fitting returns a
*predictor* holding the learnt state. Cross-validation therefore fits a fresh predictor per
fold from the same model, and nothing learnt on one fold (weights, input scaling) can leak
into another.

Errors::

    ParticipationError (ValueError)
     ├── DatasetError      records that cannot make a dataset (missing or non-finite values)
     └── ModelError        a model that cannot be fitted or used as asked
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from participation.dataset import Dataset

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

Array = npt.NDArray[np.float64]

SCORE_MIN = 1.0
"""Lowest questionnaire score (boredom)."""
SCORE_MAX = 5.0
"""Highest questionnaire score (frustration)."""


class ParticipationError(ValueError):
    """Base of the participation package's errors; the message names the field or option."""


class DatasetError(ParticipationError):
    """Session records that cannot make a dataset: a missing score where one is needed, a
    non-finite or non-positive feature, an unknown column."""


class ModelError(ParticipationError):
    """A model that cannot be fitted as asked (too few sessions, a bad hyperparameter)."""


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
