"""The paper's Fig. 11 as data: a model trained on 20 of a subject's tasks, tested on the other 10.

:func:`held_out_split` draws the paper's split (a third of the sessions held out, chosen at
random for a seed; the same as the first fold of :func:`participation.evaluate.kfold_splits`),
and :func:`held_out_predictions` fits a fresh predictor on the training part and predicts the
held-out sessions, in their order of record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from participation.base import Model, SeededModel
from participation.dataset import Dataset
from participation.errors import SCORE_MAX, SCORE_MIN, Array
from participation.evaluate import kfold_splits

__all__ = ["HeldOut", "held_out_predictions", "held_out_split"]


def held_out_split(
    n: int, seed: int, folds: int = 3
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """(train, test) indices: 1/``folds`` of ``n`` sessions held out (10 of 30 for 3 folds)."""
    return kfold_splits(n, folds, np.random.default_rng(seed))[0]


@dataclass(frozen=True)
class HeldOut:
    """Predictions of held-out sessions.

    Attributes:
        model: the model's name.
        session_ids: the held-out sessions, in record order.
        actual: their questionnaire scores.
        predicted: the raw predictions (not clipped or rounded).
        n_train: sessions the model learnt from.
    """

    model: str
    session_ids: tuple[int | str, ...]
    actual: Array
    predicted: Array
    n_train: int

    def accuracy(self, within: float) -> float:
        """Share of held-out sessions with |prediction clipped to 1–5 − score| < ``within``."""
        error = np.abs(np.clip(self.predicted, SCORE_MIN, SCORE_MAX) - self.actual)
        return float((error < within).mean())


def held_out_predictions(model: Model, data: Dataset, seed: int = 0) -> HeldOut:
    """Fit ``model`` on two thirds of ``data`` and predict the held-out third.

    Raises:
        ModelError: too few sessions for the split or the model.
    """
    train, test = held_out_split(len(data), seed)
    fitted = model.with_seed(seed) if isinstance(model, SeededModel) else model
    held = data.subset(test)
    predicted = fitted.fit(data.subset(train)).predict(held)
    return HeldOut(
        model=model.name,
        session_ids=tuple(r.session_id for r in held.records),
        actual=held.y.copy(),
        predicted=np.asarray(predicted, dtype=np.float64),
        n_train=len(train),
    )
