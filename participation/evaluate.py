"""Repeated K-fold cross-validation of participation models, per subject and pooled.

**Protocol.** The paper trains on 20 of each subject's 30 tasks and tests on the other 10.
K = 3 folds on a subject's ~30 sessions is that split, made for every session in turn; it is
repeated with fresh shuffles (default 10 times), so each session is predicted once per repeat
by a model that never saw it. Every fold fits a fresh predictor, input scaling included, on its
training part only. A model with randomness in its fit (the networks) gets its own seed per
fold. Per subject: a model per subject, on that subject's sessions. Pooled: one model on every
subject's sessions, without the subject as an input.

**Metrics** (of the raw predictions clipped to the score range [1, 5], and of the same rounded
to the nearest integer score):

- ``within_025`` / ``within_05``: share of predictions with |predicted − actual| < 0.25 / 0.5
  (the paper's criteria, strict as printed);
- ``exact_rounded``: share of rounded predictions equal to the score (for an integer output
  the paper's ±0.25 and ±0.5 criteria both mean exactly this — which is why ±0.25 rewards
  integer outputs and raw and rounded are reported side by side);
- ``within_1_rounded``: share within one category;
- ``mae`` and ``mae_rounded``: mean absolute error, score points.

**Confidence intervals** (95 % by default). A metric is first averaged per session over the
repeats, then over sessions. Accuracies get a Wilson score interval with n = the number of
distinct sessions (repeats are not independent data, so they do not shrink it). MAEs get a
percentile bootstrap over sessions. The paper's own figures (6/10, 8/10, 7/10 within ±0.25;
10/10 within ±0.5) come with their Wilson intervals in :data:`PAPER_RESULTS`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any, Final, Literal

import numpy as np

from participation.base import SCORE_MAX, SCORE_MIN, Array, Model, ModelError, SeededModel
from participation.baselines import KNN, GradientBoosting, Majority, OrdinalLogit, PlainBP, Ridge
from participation.dataset import Dataset, paper_inputs
from participation.psobp import PSOBP

__all__ = [
    "METRICS",
    "MODEL_NAMES",
    "PAPER_RESULTS",
    "CVConfig",
    "CVResult",
    "Evaluation",
    "EvaluationRow",
    "Interval",
    "MetricSummary",
    "best_model",
    "cross_validate",
    "default_models",
    "evaluate",
    "format_table",
    "kfold_splits",
    "make_models",
    "round_scores",
    "session_metrics",
    "summarise",
    "wilson_interval",
]

logger = logging.getLogger(__name__)

Scope = Literal["subject", "pooled"]

ACCURACY_METRICS: Final = ("within_025", "within_05", "exact_rounded", "within_1_rounded")
ERROR_METRICS: Final = ("mae", "mae_rounded")
METRICS: Final = ACCURACY_METRICS + ERROR_METRICS
"""Every metric reported, in table order."""

POOLED: Final = "pooled"


def wilson_interval(p_hat: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``p_hat`` observed on ``n`` trials."""
    if n <= 0:
        return (0.0, 1.0)
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    denominator = 1.0 + z * z / n
    centre = (p_hat + z * z / (2.0 * n)) / denominator
    half = z * math.sqrt(p_hat * (1.0 - p_hat) / n + z * z / (4.0 * n * n)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


PAPER_RESULTS: Final[Mapping[str, Mapping[str, float]]] = {
    f"subject {i}": {"within_025": hits / 10.0, "within_05": 1.0, "n_test": 10}
    for i, hits in ((1, 6), (2, 8), (3, 7))
}
"""Tian et al. (2024) Fig. 11: 10 test tasks per subject, accuracy within ±0.25 and ±0.5."""


def round_scores(predictions: Array) -> Array:
    """Predictions clipped to [1, 5] and rounded half up to integer scores."""
    return np.floor(np.clip(predictions, SCORE_MIN, SCORE_MAX) + 0.5)


def session_metrics(y: Array, predictions: Array) -> dict[str, Array]:
    """Per-session values of every metric (0/1 hits, absolute errors) for raw predictions.

    Raw predictions are clipped to [1, 5] first; rounded ones are :func:`round_scores`.
    """
    raw = np.clip(predictions, SCORE_MIN, SCORE_MAX)
    rounded = round_scores(predictions)
    error = np.abs(raw - y)
    error_rounded = np.abs(rounded - y)
    return {
        "within_025": (error < 0.25).astype(np.float64),
        "within_05": (error < 0.5).astype(np.float64),
        "exact_rounded": (error_rounded == 0.0).astype(np.float64),
        "within_1_rounded": (error_rounded <= 1.0).astype(np.float64),
        "mae": error,
        "mae_rounded": error_rounded,
    }


@dataclass(frozen=True)
class CVConfig:
    """Cross-validation settings.

    Attributes:
        folds: K (3: the paper's 20/10 split of 30 tasks).
        repeats: reshuffled repetitions.
        seed: seeds the shuffles, the per-fold model seeds and the bootstrap.
        confidence: of the intervals.
        bootstrap: bootstrap resamples for the MAE intervals.
    """

    folds: int = 3
    repeats: int = 10
    seed: int = 0
    confidence: float = 0.95
    bootstrap: int = 2000

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise ModelError(f"folds must be ≥ 2, got {self.folds}")
        if self.repeats < 1:
            raise ModelError(f"repeats must be ≥ 1, got {self.repeats}")
        if not 0.0 < self.confidence < 1.0:
            raise ModelError(f"confidence must be in (0, 1), got {self.confidence}")
        if self.bootstrap < 1:
            raise ModelError(f"bootstrap must be ≥ 1, got {self.bootstrap}")


def kfold_splits(
    n: int, folds: int, rng: np.random.Generator
) -> list[tuple[np.ndarray[Any, np.dtype[np.intp]], np.ndarray[Any, np.dtype[np.intp]]]]:
    """One shuffled K-fold partition of ``n`` items: (train, test) index arrays per fold.

    Raises:
        ModelError: fewer items than folds.
    """
    if n < folds:
        raise ModelError(f"{folds}-fold cross-validation needs at least {folds} sessions, got {n}")
    order = rng.permutation(n)
    parts = np.array_split(order, folds)
    return [
        (np.sort(np.concatenate(parts[:i] + parts[i + 1 :])).astype(np.intp),
         np.sort(part).astype(np.intp))
        for i, part in enumerate(parts)
    ]  # fmt: skip


@dataclass(frozen=True)
class CVResult:
    """Out-of-fold predictions of one model on one dataset.

    Attributes:
        model: the model's name.
        y: the scores, (n,).
        predictions: raw out-of-fold predictions, (repeats, n).
    """

    model: str
    y: Array
    predictions: Array


def _fold_seed(seed: int, repeat: int, fold: int) -> int:
    return int(np.random.SeedSequence([seed, repeat, fold]).generate_state(1)[0])


def cross_validate(
    model: Model,
    data: Dataset,
    config: CVConfig = CVConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> CVResult:
    """Repeated K-fold out-of-fold predictions of ``model`` on ``data``.

    Args:
        model: the model (refitted from scratch on every training part).
        data: sessions with scores.
        config: folds, repeats, seed.
        progress: called with (fits done, fits in all) after every fit.

    Raises:
        ModelError: too few sessions for the folds or the model.
    """
    n = len(data)
    predictions = np.empty((config.repeats, n))
    rng = np.random.default_rng(config.seed)
    total = config.repeats * config.folds
    done = 0
    for repeat in range(config.repeats):
        for fold, (train, test) in enumerate(kfold_splits(n, config.folds, rng)):
            fold_model = model
            if isinstance(model, SeededModel):
                fold_model = model.with_seed(_fold_seed(config.seed, repeat, fold))
            predictor = fold_model.fit(data.subset(train))
            predictions[repeat, test] = predictor.predict(data.subset(test))
            done += 1
            if progress is not None:
                progress(done, total)
    return CVResult(model=model.name, y=data.y.copy(), predictions=predictions)


@dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval."""

    value: float
    low: float
    high: float

    def as_dict(self) -> dict[str, float]:
        return {"value": self.value, "low": self.low, "high": self.high}


@dataclass(frozen=True)
class MetricSummary:
    """Every metric of one CV result with its interval, and the size it rests on."""

    n_sessions: int
    repeats: int
    metrics: Mapping[str, Interval]


def summarise(result: CVResult, config: CVConfig = CVConfig()) -> MetricSummary:
    """Metrics of a CV result with confidence intervals (see the module docstring)."""
    per_repeat = [session_metrics(result.y, p) for p in result.predictions]
    n = result.y.size
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 7919]))
    resamples = rng.integers(0, n, size=(config.bootstrap, n))
    alpha = (1.0 - config.confidence) / 2.0
    metrics: dict[str, Interval] = {}
    for name in METRICS:
        per_session = np.mean([m[name] for m in per_repeat], axis=0)
        value = float(per_session.mean())
        if name in ACCURACY_METRICS:
            low, high = wilson_interval(value, n, config.confidence)
        else:
            boot = per_session[resamples].mean(axis=1)
            low, high = (float(q) for q in np.quantile(boot, [alpha, 1.0 - alpha]))
        metrics[name] = Interval(value, low, high)
    return MetricSummary(n_sessions=n, repeats=result.predictions.shape[0], metrics=metrics)


@dataclass(frozen=True)
class EvaluationRow:
    """One model on one subject (``scope`` "subject") or on all sessions ("pooled")."""

    model: str
    scope: Scope
    subject: str
    summary: MetricSummary

    def as_dict(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "scope": self.scope,
            "subject": self.subject,
            "n_sessions": self.summary.n_sessions,
            "repeats": self.summary.repeats,
            **{name: iv.as_dict() for name, iv in self.summary.metrics.items()},
        }


@dataclass(frozen=True)
class Evaluation:
    """Rows for every model × (subject, pooled), and how they were obtained."""

    rows: tuple[EvaluationRow, ...]
    config: CVConfig
    models: Mapping[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready object: the protocol, the models and one row per model and subject."""
        return {
            "protocol": {
                "folds": self.config.folds,
                "repeats": self.config.repeats,
                "seed": self.config.seed,
                "confidence": self.config.confidence,
                "bootstrap": self.config.bootstrap,
                "accuracy_interval": "wilson over sessions",
                "error_interval": "percentile bootstrap over sessions",
            },
            "models": dict(self.models),
            "paper": {k: dict(v) for k, v in PAPER_RESULTS.items()},
            "rows": [row.as_dict() for row in self.rows],
        }

    def row(self, model: str, subject: str) -> EvaluationRow:
        """The row of ``model`` on ``subject`` (or ``"pooled"``); KeyError if absent."""
        for row in self.rows:
            if row.model == model and row.subject == subject:
                return row
        raise KeyError(f"no row for model {model!r} on {subject!r}")


def default_models(seed: int = 0, include_params: bool = True) -> tuple[Model, ...]:
    """PSO-BP and every baseline, with the settings the README's table uses.

    ``include_params`` gives the networks, ridge, kNN and boosting the 3 FPVC parameters as
    inputs besides the 4 features (the 7-9-1 network); the ordinal model always reads its own
    three columns, and the majority model none.
    """
    inputs = paper_inputs(include_params)
    return (
        PSOBP(inputs=inputs, seed=seed),
        PlainBP(inputs=inputs, seed=seed),
        Ridge(inputs=inputs),
        KNN(inputs=inputs),
        GradientBoosting(inputs=inputs),
        OrdinalLogit(),
        Majority(),
    )


MODEL_NAMES: Final = tuple(model.name for model in default_models())
"""pso-bp, bp, ridge, knn, boosting, ordinal, majority."""


def make_models(
    names: Sequence[str] | None = None, seed: int = 0, include_params: bool = True
) -> tuple[Model, ...]:
    """The named models of :func:`default_models`, in the order given (None: all).

    Raises:
        ModelError: an unknown name.
    """
    models = {model.name: model for model in default_models(seed, include_params)}
    if names is None:
        return tuple(models.values())
    unknown = [name for name in names if name not in models]
    if unknown:
        raise ModelError(f"unknown model {unknown[0]!r}; known: {', '.join(MODEL_NAMES)}")
    return tuple(models[name] for name in names)


def _describe(model: Model) -> str:
    return f"{type(model).__name__}(inputs={', '.join(model.inputs) or 'none'})"


def evaluate(
    data: Dataset,
    models: Sequence[Model] | None = None,
    config: CVConfig = CVConfig(),
    *,
    pooled: bool = True,
    min_sessions: int | None = None,
    progress: Callable[[str, str], None] | None = None,
) -> Evaluation:
    """Cross-validate every model per subject and (``pooled``) on all sessions together.

    Args:
        data: sessions with scores of one or more subjects.
        models: the models (default :func:`default_models`).
        config: the CV protocol.
        pooled: also evaluate one model over all subjects.
        min_sessions: subjects with fewer sessions are skipped (default 2·folds), with a log line.
        progress: called with (model, subject) before each cross-validation.

    Returns:
        the rows, subjects in order of appearance, then pooled; models in the order given.

    Raises:
        ModelError: no subject has enough sessions.
    """
    chosen = tuple(models) if models is not None else default_models(config.seed)
    needed = min_sessions if min_sessions is not None else 2 * config.folds
    groups: list[tuple[Scope, str, Dataset]] = []
    for subject in data.subjects:
        subset = data.for_subject(subject)
        if len(subset) < needed:
            logger.info("subject %s: %d sessions with a score, fewer than %d: skipped",
                        subject, len(subset), needed)  # fmt: skip
            continue
        groups.append(("subject", subject, subset))
    if pooled and len(data) >= needed:
        groups.append(("pooled", POOLED, data))
    if not groups:
        raise ModelError(
            f"no subject has the {needed} sessions with a questionnaire score that "
            f"{config.folds}-fold cross-validation needs (got {len(data)} in all)"
        )
    rows = []
    for scope, subject, subset in groups:
        for model in chosen:
            if progress is not None:
                progress(model.name, subject)
            result = cross_validate(model, subset, config)
            rows.append(EvaluationRow(model.name, scope, subject, summarise(result, config)))
    return Evaluation(tuple(rows), config, {m.name: _describe(m) for m in chosen})


def best_model(evaluation: Evaluation, subject: str = POOLED, metric: str = "mae") -> str:
    """The model with the best ``metric`` on ``subject`` (lowest error, highest accuracy).

    Raises:
        ModelError: no row for that subject, or an unknown metric.
    """
    if metric not in METRICS:
        raise ModelError(f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    rows = [row for row in evaluation.rows if row.subject == subject]
    if not rows:
        raise ModelError(f"the evaluation has no rows for {subject!r}")
    sign = 1.0 if metric in ERROR_METRICS else -1.0
    return min(rows, key=lambda row: sign * row.summary.metrics[metric].value).model


def _pct(iv: Interval) -> str:
    return f"{100 * iv.value:.0f} % ({100 * iv.low:.0f}–{100 * iv.high:.0f})"


def _err(iv: Interval) -> str:
    return f"{iv.value:.2f} ({iv.low:.2f}–{iv.high:.2f})"


def format_table(evaluation: Evaluation) -> str:
    """A Markdown table: one line per model and subject, metrics with their intervals."""
    header = (
        "| subject | model | n | within ±0.25 | within ±0.5 | rounded exact | rounded ±1 "
        "| MAE | MAE rounded |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    for row in evaluation.rows:
        m = row.summary.metrics
        lines.append(
            f"| {row.subject} | {row.model} | {row.summary.n_sessions} | {_pct(m['within_025'])} "
            f"| {_pct(m['within_05'])} | {_pct(m['exact_rounded'])} "
            f"| {_pct(m['within_1_rounded'])} | {_err(m['mae'])} | {_err(m['mae_rounded'])} |"
        )
    return "\n".join(lines)
