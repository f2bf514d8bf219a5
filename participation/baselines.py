"""Baselines for the participation model, each as simple as it can honestly be (numpy only).

- :class:`PlainBP` — the PSO-BP network and training from random (Nguyen–Widrow) initial
  weights: what the swarm is supposed to improve on.
- :class:`Ridge` — linear least squares with an L2 penalty on standardised inputs.
- :class:`KNN` — mean score of the k nearest training sessions (standardised inputs).
- :class:`GradientBoosting` — least-squares boosting of depth-limited regression trees.
- :class:`OrdinalLogit` — the proportional-odds (cumulative logit) model,
  P(score ≤ j) = σ(θ_j − x·β), by penalised maximum likelihood; by default on log RMS,
  log k_l and the mode. It treats the score as what it is: ordered categories.
- :class:`Majority` — the most frequent training score, always: the chance level every other
  model must beat before any claim is made for it.

All fit their input scaling on the data they are fitted on (the training folds).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from participation.base import Array, ModelError
from participation.dataset import PAPER_INPUTS, Dataset, StandardScaler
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
    "ordinal_objective",
    "unpack_ordinal",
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


# -- ridge --------------------------------------------------------------------------------------


class LinearPredictor:
    """score = intercept + standardised(x) · coef."""

    def __init__(
        self, inputs: tuple[str, ...], scaler: StandardScaler, coef: Array, intercept: float
    ) -> None:
        self.inputs = inputs
        self.scaler = scaler
        self.coef = coef
        self.intercept = intercept

    def predict(self, data: Dataset) -> Array:
        z = self.scaler.transform(data.matrix(self.inputs))
        return np.asarray(self.intercept + z @ self.coef, dtype=np.float64)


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

    def fit(self, data: Dataset) -> LinearPredictor:
        _require(data, 2, "ridge")
        x = data.matrix(self.inputs)
        scaler = StandardScaler.fit(x)
        z = scaler.transform(x)
        mean = float(np.mean(data.y))
        gram = z.T @ z + self.alpha * np.eye(z.shape[1])
        coef = np.linalg.lstsq(gram, z.T @ (data.y - mean), rcond=None)[0]
        return LinearPredictor(self.inputs, scaler, np.asarray(coef, np.float64), mean)


# -- k nearest neighbours -----------------------------------------------------------------------


class KNNPredictor:
    def __init__(
        self, inputs: tuple[str, ...], scaler: StandardScaler, z: Array, y: Array, k: int
    ) -> None:
        self.inputs = inputs
        self.scaler = scaler
        self.z = z
        self.y = y
        self.k = k

    def predict(self, data: Dataset) -> Array:
        q = self.scaler.transform(data.matrix(self.inputs))
        d2 = ((q[:, None, :] - self.z[None, :, :]) ** 2).sum(axis=2)
        # A stable sort breaks distance ties by training order, so predictions are reproducible.
        nearest = np.argsort(d2, axis=1, kind="stable")[:, : self.k]
        return np.asarray(self.y[nearest].mean(axis=1), dtype=np.float64)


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

    def fit(self, data: Dataset) -> KNNPredictor:
        _require(data, 1, "knn")
        x = data.matrix(self.inputs)
        scaler = StandardScaler.fit(x)
        return KNNPredictor(
            self.inputs, scaler, scaler.transform(x), data.y.copy(), min(self.k, len(data))
        )


# -- gradient boosting --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Tree:
    """A regression tree as arrays (a leaf points to itself); ``depth`` levels deep."""

    feature: npt.NDArray[np.intp]
    threshold: Array
    left: npt.NDArray[np.intp]
    right: npt.NDArray[np.intp]
    value: Array
    depth: int

    @property
    def n_nodes(self) -> int:
        return int(self.value.size)

    def predict(self, x: Array) -> Array:
        node = np.zeros(x.shape[0], dtype=np.intp)
        rows = np.arange(x.shape[0])
        # Every path is at most ``depth`` splits long; leaves map to themselves.
        for _ in range(self.depth):
            go_left = x[rows, self.feature[node]] <= self.threshold[node]
            node = np.where(go_left, self.left[node], self.right[node])
        return np.asarray(self.value[node], dtype=np.float64)


def _best_split(x: Array, r: Array, min_leaf: int) -> tuple[int, float, float] | None:
    """(feature, threshold, gain) of the split that most reduces the squared error, or None."""
    n = r.size
    total = float(r.sum())
    base = total * total / n
    best: tuple[int, float, float] | None = None
    for j in range(x.shape[1]):
        order = np.argsort(x[:, j], kind="stable")
        xs = x[order, j]
        cs = np.cumsum(r[order])
        sizes = np.arange(1, n)
        left_sum = cs[:-1]
        gain = left_sum**2 / sizes + (total - left_sum) ** 2 / (n - sizes) - base
        valid = (sizes >= min_leaf) & (n - sizes >= min_leaf) & (xs[1:] > xs[:-1])
        if not valid.any():
            continue
        gain = np.where(valid, gain, -np.inf)
        i = int(np.argmax(gain))
        if gain[i] > 1e-12 and (best is None or gain[i] > best[2]):
            best = (j, float(0.5 * (xs[i] + xs[i + 1])), float(gain[i]))
    return best


def _fit_tree(x: Array, r: Array, max_depth: int, min_leaf: int) -> _Tree:
    feature: list[int] = []
    threshold: list[float] = []
    left: list[int] = []
    right: list[int] = []
    value: list[float] = []
    reached = 0

    def grow(idx: npt.NDArray[np.intp], depth: int) -> int:
        nonlocal reached
        node = len(feature)
        reached = max(reached, depth)
        # A leaf: any feature, and both children itself.
        feature.append(0)
        threshold.append(0.0)
        left.append(node)
        right.append(node)
        value.append(float(r[idx].mean()))
        if depth >= max_depth or idx.size < 2 * min_leaf:
            return node
        split = _best_split(x[idx], r[idx], min_leaf)
        if split is None:
            return node
        j, t, _ = split
        go_left = x[idx, j] <= t
        feature[node] = j
        threshold[node] = t
        left[node] = grow(idx[go_left], depth + 1)
        right[node] = grow(idx[~go_left], depth + 1)
        return node

    grow(np.arange(r.size, dtype=np.intp), 0)
    return _Tree(
        np.array(feature, dtype=np.intp),
        np.array(threshold),
        np.array(left, dtype=np.intp),
        np.array(right, dtype=np.intp),
        np.array(value),
        reached,
    )


class BoostingPredictor:
    def __init__(
        self, inputs: tuple[str, ...], base: float, rate: float, trees: tuple[_Tree, ...]
    ) -> None:
        self.inputs = inputs
        self.base = base
        self.rate = rate
        self.trees = trees

    def predict(self, data: Dataset) -> Array:
        x = data.matrix(self.inputs)
        out = np.full(x.shape[0], self.base)
        for tree in self.trees:
            out += self.rate * tree.predict(x)
        return out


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
        if self.n_estimators < 0 or self.max_depth < 0 or self.min_samples_leaf < 1:
            raise ModelError("boosting needs n_estimators ≥ 0, max_depth ≥ 0, min_samples_leaf ≥ 1")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ModelError(f"boosting learning_rate must be in (0, 1], got {self.learning_rate}")

    @property
    def name(self) -> str:
        return "boosting"

    def fit(self, data: Dataset) -> BoostingPredictor:
        _require(data, 1, "boosting")
        x = data.matrix(self.inputs)
        base = float(np.mean(data.y))
        current = np.full(len(data), base)
        trees = []
        for _ in range(self.n_estimators):
            tree = _fit_tree(x, data.y - current, self.max_depth, self.min_samples_leaf)
            if tree.n_nodes == 1:
                break  # no split reduces the error any more: every later tree would be a stump
            trees.append(tree)
            current += self.learning_rate * tree.predict(x)
        return BoostingPredictor(self.inputs, base, self.learning_rate, tuple(trees))


# -- ordinal (cumulative logit) -----------------------------------------------------------------


def _sigmoid(u: Array) -> Array:
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * u)), dtype=np.float64)


def _minimize(
    fun: Callable[[Array], tuple[float, Array]],
    x0: Array,
    max_iter: int = 200,
    tolerance: float = 1e-8,
) -> Array:
    """BFGS with a backtracking (Armijo) line search; returns the minimiser found."""
    x = np.array(x0, dtype=np.float64)
    f, g = fun(x)
    h = np.eye(x.size)
    for _ in range(max_iter):
        if float(np.linalg.norm(g)) < tolerance:
            break
        direction = -h @ g
        slope = float(g @ direction)
        if slope >= 0.0:
            h = np.eye(x.size)
            direction = -g
            slope = -float(g @ g)
        step = 1.0
        while True:
            x_new = x + step * direction
            f_new, g_new = fun(x_new)
            if math.isfinite(f_new) and f_new <= f + 1e-4 * step * slope:
                break
            step *= 0.5
            if step < 1e-12:
                return x
        s = x_new - x
        yk = g_new - g
        sy = float(s @ yk)
        if sy > 1e-12:
            rho = 1.0 / sy
            i = np.eye(x.size)
            h = (i - rho * np.outer(s, yk)) @ h @ (i - rho * np.outer(yk, s)) + rho * np.outer(s, s)
        x, f, g = x_new, f_new, g_new
    return x


def unpack_ordinal(params: Array, n_inputs: int) -> tuple[Array, Array]:
    """(β, ordered thresholds θ) from the unconstrained parameters [β, θ₁, log increments]."""
    increments = np.exp(params[n_inputs + 1 :])
    theta = params[n_inputs] + np.concatenate(([0.0], np.cumsum(increments)))
    return params[:n_inputs], theta


def ordinal_objective(
    params: Array, z: Array, k: npt.NDArray[np.intp], n_cut: int, penalty: float
) -> tuple[float, Array]:
    """Penalised negative log-likelihood of the cumulative-logit model and its gradient.

    Args:
        params: [β (p), θ₁, log(θ_{j+1} − θ_j) for j = 1 … n_cut − 1].
        z: standardised inputs (n, p); k: category index of each session (0 … n_cut).
        n_cut: thresholds (categories − 1).
        penalty: weight of |β|².
    """
    p = z.shape[1]
    beta, theta = unpack_ordinal(params, p)
    increments = np.exp(params[p + 1 :])
    eta = z @ beta
    has_upper, has_lower = k < n_cut, k > 0
    upper = np.where(has_upper, theta[np.minimum(k, n_cut - 1)], np.inf) - eta
    lower = np.where(has_lower, theta[np.maximum(k - 1, 0)], -np.inf) - eta
    fu, fl = _sigmoid(upper), _sigmoid(lower)
    prob = np.maximum(fu - fl, 1e-300)
    du, dl = fu * (1.0 - fu), fl * (1.0 - fl)
    nll = -float(np.sum(np.log(prob))) + penalty * float(beta @ beta)
    g_beta = z.T @ ((du - dl) / prob) + 2.0 * penalty * beta
    g_theta = np.zeros(n_cut)
    np.add.at(g_theta, k[has_upper], -(du / prob)[has_upper])
    np.add.at(g_theta, k[has_lower] - 1, (dl / prob)[has_lower])
    # θ_j = θ₁ + Σ_{m ≤ j} exp(d_m): ∂/∂θ₁ sums every θ_j, ∂/∂d_m those with j ≥ m.
    g_d = increments * np.cumsum(g_theta[::-1])[::-1][1:]
    return nll, np.concatenate((g_beta, [g_theta.sum()], g_d))


class OrdinalPredictor:
    """A fitted proportional-odds model over the score categories seen in training."""

    def __init__(
        self,
        inputs: tuple[str, ...],
        scaler: StandardScaler,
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
        cumulative = _sigmoid(self.thresholds[None, :] - eta[:, None])
        padded = np.hstack((np.zeros((len(data), 1)), cumulative, np.ones((len(data), 1))))
        return np.asarray(np.diff(padded, axis=1), dtype=np.float64)

    def predict(self, data: Dataset) -> Array:
        """The expected score under the predicted category probabilities."""
        return np.asarray(self.predict_proba(data) @ self.classes, dtype=np.float64)


@dataclass(frozen=True)
class OrdinalLogit:
    """Cumulative-logit (proportional odds) regression, P(score ≤ c_j) = σ(θ_j − z·β).

    Fitted by maximum likelihood with an L2 penalty ``penalty``·|β|² on standardised inputs
    ``z`` (it keeps β finite when the training categories are separable). The categories are
    those present in the training data; thresholds are kept ordered by fitting their log
    increments.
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
        scaler = StandardScaler.fit(x)
        z = scaler.transform(x)
        classes = np.unique(data.y)
        if classes.size == 1:
            return OrdinalPredictor(self.inputs, scaler, classes, np.zeros(z.shape[1]), np.empty(0))
        k = np.searchsorted(classes, data.y)
        n_cut = classes.size - 1
        p = z.shape[1]
        cumulative = np.cumsum(np.bincount(k, minlength=classes.size))[:-1] / len(data)
        theta0 = np.log(cumulative / (1.0 - cumulative))
        x0 = np.concatenate((np.zeros(p), [theta0[0]], np.log(np.maximum(np.diff(theta0), 1e-3))))
        penalty = self.penalty
        solution = _minimize(lambda params: ordinal_objective(params, z, k, n_cut, penalty), x0)
        beta, theta = unpack_ordinal(solution, p)
        return OrdinalPredictor(self.inputs, scaler, classes, beta, theta)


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
