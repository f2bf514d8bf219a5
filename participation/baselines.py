"""Baselines for the participation model, on the libraries researchers already trust.

- :class:`PlainBP` — the PSO-BP network and training from random (Nguyen–Widrow) initial
  weights: what the swarm is supposed to improve on (the project's own, like PSO-BP).
- :class:`Ridge` — scikit-learn's ``Ridge`` on ``StandardScaler``-standardised inputs.
- :class:`KNN` — scikit-learn's ``KNeighborsRegressor`` (brute force, Euclidean) on
  standardised inputs.
- :class:`GradientBoosting` — scikit-learn's ``GradientBoostingRegressor`` (least squares,
  depth-limited trees, no subsampling).
- :class:`OrdinalLogit` — statsmodels' ``OrderedModel`` (proportional odds, cumulative logit),
  P(score ≤ j) = σ(θ_j − x·β), fitted by BFGS with a small L2 penalty on β; by default on log
  RMS, log k_l and the mode. It treats the score as what it is: ordered categories.
- :class:`Majority` — the most frequent training score, always: the chance level every other
  model must beat before any claim is made for it.

All fit their input scaling on the data they are fitted on (the training folds). They replaced
hand-written numpy versions; ``tests/participation/test_baselines.py`` checks each against the
old one's predictions, stored before the switch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from sklearn.ensemble import GradientBoostingRegressor
from sklearn.linear_model import Ridge as SkRidge
from sklearn.neighbors import KNeighborsRegressor
from sklearn.preprocessing import StandardScaler
from statsmodels.miscmodels.ordinal_model import OrderedModel

from participation.base import Array, ModelError
from participation.dataset import PAPER_INPUTS, Dataset
from participation.psobp import (
    DEFAULT_BP,
    BPConfig,
    NetworkPredictor,
    ProgressCallback,
    fit_plain_bp,
)

__all__ = [
    "KNN",
    "ORDINAL_INPUTS",
    "GradientBoosting",
    "Majority",
    "OrdinalLogit",
    "OrdinalPredictor",
    "PlainBP",
    "Ridge",
]

ORDINAL_INPUTS: Final = ("log_rms_n", "log_k_l", "mode_cpm")
"""The ordinal model's default inputs: log RMS of the MCF, log k_l, and the mode."""


def _require(data: Dataset, minimum: int, model: str) -> None:
    if len(data) < minimum:
        raise ModelError(f"{model} needs at least {minimum} sessions with a score, got {len(data)}")


# -- plain BP -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlainBP:
    """The 7-9-1 network trained by BP (Table 3) from random initial weights."""

    inputs: tuple[str, ...] = PAPER_INPUTS
    bp: BPConfig = DEFAULT_BP
    seed: int = 0
    progress: ProgressCallback | None = field(default=None, compare=False, repr=False)

    @property
    def name(self) -> str:
        return "bp"

    def fit(self, data: Dataset) -> NetworkPredictor:
        """BP from Nguyen–Widrow weights drawn with ``seed``."""
        return fit_plain_bp(data, self.inputs, self.bp, self.seed, self.progress)

    def with_seed(self, seed: int) -> PlainBP:
        return PlainBP(self.inputs, self.bp, seed, self.progress)


# -- library models -----------------------------------------------------------------------------


class SklearnPredictor:
    """A fitted scikit-learn regressor (with its scaler, if any) reading ``inputs``."""

    def __init__(self, inputs: tuple[str, ...], estimator: Any, scaler: Any | None) -> None:
        self.inputs = inputs
        self.estimator = estimator
        self.scaler = scaler

    def predict(self, data: Dataset) -> Array:
        x = data.matrix(self.inputs)
        if self.scaler is not None:
            x = self.scaler.transform(x)
        return np.asarray(self.estimator.predict(x), dtype=np.float64)


def _fit_scaled(inputs: tuple[str, ...], estimator: Any, data: Dataset) -> SklearnPredictor:
    x = data.matrix(inputs)
    scaler = StandardScaler().fit(x)
    estimator.fit(scaler.transform(x), data.y)
    return SklearnPredictor(inputs, estimator, scaler)


@dataclass(frozen=True)
class Ridge:
    """Ridge regression on standardised inputs; the intercept is not penalised.

    Attributes:
        inputs: dataset columns.
        alpha: L2 penalty (in units of the standardised inputs' sum of squares).
    """

    inputs: tuple[str, ...] = PAPER_INPUTS
    alpha: float = 1.0

    def __post_init__(self) -> None:
        if not self.alpha >= 0.0:
            raise ModelError(f"ridge alpha must be ≥ 0, got {self.alpha}")

    @property
    def name(self) -> str:
        return "ridge"

    def fit(self, data: Dataset) -> SklearnPredictor:
        _require(data, 2, "ridge")
        # alpha = 0 is ordinary least squares; scikit-learn's solver for it is lstsq.
        solver = "svd" if self.alpha > 0.0 else "lsqr"
        return _fit_scaled(self.inputs, SkRidge(alpha=self.alpha, solver=solver), data)


@dataclass(frozen=True)
class KNN:
    """Mean score of the ``k`` nearest training sessions in standardised inputs (Euclidean)."""

    inputs: tuple[str, ...] = PAPER_INPUTS
    k: int = 5

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ModelError(f"knn k must be ≥ 1, got {self.k}")

    @property
    def name(self) -> str:
        return "knn"

    def fit(self, data: Dataset) -> SklearnPredictor:
        _require(data, 1, "knn")
        # Brute force: exact distances, ties broken by training order (reproducible).
        estimator = KNeighborsRegressor(n_neighbors=min(self.k, len(data)), algorithm="brute")
        return _fit_scaled(self.inputs, estimator, data)


@dataclass(frozen=True)
class GradientBoosting:
    """Least-squares gradient boosting of regression trees (deterministic: no subsampling).

    Attributes:
        inputs: dataset columns (trees need no scaling).
        n_estimators: trees.
        learning_rate: shrinkage of each tree.
        max_depth: depth of each tree.
        min_samples_leaf: fewest training sessions in a leaf.
    """

    inputs: tuple[str, ...] = PAPER_INPUTS
    n_estimators: int = 100
    learning_rate: float = 0.1
    max_depth: int = 2
    min_samples_leaf: int = 3

    def __post_init__(self) -> None:
        if self.n_estimators < 1 or self.max_depth < 1 or self.min_samples_leaf < 1:
            raise ModelError("boosting needs n_estimators ≥ 1, max_depth ≥ 1, min_samples_leaf ≥ 1")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ModelError(f"boosting learning_rate must be in (0, 1], got {self.learning_rate}")

    @property
    def name(self) -> str:
        return "boosting"

    def fit(self, data: Dataset) -> SklearnPredictor:
        _require(data, 1, "boosting")
        estimator = GradientBoostingRegressor(
            loss="squared_error",
            n_estimators=self.n_estimators,
            learning_rate=self.learning_rate,
            max_depth=self.max_depth,
            min_samples_leaf=self.min_samples_leaf,
            subsample=1.0,
            # Fixed: the trees consider the features in a random order, which breaks ties
            # between equally good splits.
            random_state=0,
        )
        estimator.fit(data.matrix(self.inputs), data.y)
        return SklearnPredictor(self.inputs, estimator, None)


# -- ordinal (cumulative logit) -----------------------------------------------------------------


class _PenalisedOrderedModel(OrderedModel):  # type: ignore[misc]
    """statsmodels' proportional-odds model with ``penalty``·|β|² taken off the log-likelihood
    (keeps β finite when the training categories are separable, as small folds can be)."""

    penalty = 0.0

    def loglike(self, params: Array) -> float:
        beta = params[: self.k_vars]
        return float(super().loglike(params)) - self.penalty * float(beta @ beta)


class OrdinalPredictor:
    """A fitted proportional-odds model over the score categories seen in training."""

    def __init__(
        self,
        inputs: tuple[str, ...],
        scaler: Any,
        classes: Array,
        beta: Array,
        thresholds: Array,
    ) -> None:
        self.inputs = inputs
        self.scaler = scaler
        self.classes = classes
        self.beta = beta
        self.thresholds = thresholds

    def predict_proba(self, data: Dataset) -> Array:
        """P(score = class) per session, shape (n, len(classes)); rows sum to 1."""
        eta = self.scaler.transform(data.matrix(self.inputs)) @ self.beta
        if self.classes.size == 1:
            return np.ones((len(data), 1))
        cumulative = 0.5 * (1.0 + np.tanh(0.5 * (self.thresholds[None, :] - eta[:, None])))
        padded = np.hstack((np.zeros((len(data), 1)), cumulative, np.ones((len(data), 1))))
        return np.asarray(np.diff(padded, axis=1), dtype=np.float64)

    def predict(self, data: Dataset) -> Array:
        """The expected score under the predicted category probabilities."""
        return np.asarray(self.predict_proba(data) @ self.classes, dtype=np.float64)


@dataclass(frozen=True)
class OrdinalLogit:
    """Cumulative-logit (proportional odds) regression, P(score ≤ c_j) = σ(θ_j − z·β).

    statsmodels' ``OrderedModel`` fitted by BFGS with an L2 penalty ``penalty``·|β|² on
    standardised inputs ``z``. The categories are those present in the training data; the
    thresholds stay ordered (statsmodels fits their log increments).
    """

    inputs: tuple[str, ...] = ORDINAL_INPUTS
    penalty: float = 0.01

    def __post_init__(self) -> None:
        if not self.penalty >= 0.0:
            raise ModelError(f"ordinal penalty must be ≥ 0, got {self.penalty}")

    @property
    def name(self) -> str:
        return "ordinal"

    def fit(self, data: Dataset) -> OrdinalPredictor:
        _require(data, 2, "ordinal")
        x = data.matrix(self.inputs)
        scaler = StandardScaler().fit(x)
        z = scaler.transform(x)
        classes = np.unique(data.y)
        if classes.size == 1:
            return OrdinalPredictor(self.inputs, scaler, classes, np.zeros(z.shape[1]), np.empty(0))
        k = np.searchsorted(classes, data.y)
        beta = np.zeros(z.shape[1])
        # A column constant in training (one mode only, say) carries no information, and
        # statsmodels refuses it as a second intercept: its coefficient stays 0.
        varying = np.flatnonzero(np.ptp(z, axis=0) > 0.0)
        if varying.size == 0:
            # No covariate: the maximum-likelihood thresholds are the logits of the
            # cumulative shares of the categories.
            cumulative = np.cumsum(np.bincount(k, minlength=classes.size))[:-1] / len(data)
            thresholds = np.log(cumulative / (1.0 - cumulative))
            return OrdinalPredictor(self.inputs, scaler, classes, beta, thresholds)
        model = _PenalisedOrderedModel(k, z[:, varying], distr="logit")
        model.penalty = self.penalty
        result = model.fit(method="bfgs", disp=False, maxiter=1000, gtol=1e-8, skip_hessian=True)
        params = np.asarray(result.params, dtype=np.float64)
        beta[varying] = params[: varying.size]
        thresholds = np.asarray(model.transform_threshold_params(params)[1:-1], np.float64)
        return OrdinalPredictor(self.inputs, scaler, classes, beta, thresholds)


# -- majority -----------------------------------------------------------------------------------


class ConstantPredictor:
    def __init__(self, value: float) -> None:
        self.value = value

    def predict(self, data: Dataset) -> Array:
        return np.full(len(data), self.value)


@dataclass(frozen=True)
class Majority:
    """Always the most frequent training score (ties: the one nearest the median, then the
    lower): the chance level."""

    inputs: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return "majority"

    def fit(self, data: Dataset) -> ConstantPredictor:
        _require(data, 1, "majority")
        values, counts = np.unique(data.y, return_counts=True)
        tied = values[counts == counts.max()]
        median = float(np.median(data.y))
        best = min(tied.tolist(), key=lambda v: (abs(v - median), v))
        return ConstantPredictor(float(best))
