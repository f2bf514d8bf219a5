"""Recommend FPVC parameters for a subject's next session, aiming at a questionnaire score.

The score models read the session's MCF features, which a session that has not happened yet
does not have. So a recommendation chains two models fitted on the subject's own sessions:

1. a **feature response** (:class:`FeatureResponse`): how the subject's log MAV, log RMS and
   log VAR follow the parameters — ridge regression on log k_l, F_i, log V_lm (each with its
   square: the responses bend, e.g. effort saturates at high V_lm) and the mode; ZC is the
   subject's mean per mode. Its residuals (the session-to-session scatter the parameters do
   not explain) are kept;
2. the **score model** (any :class:`~participation.base.Model`, in the product the one
   cross-validation chose).

Each candidate parameter set gets the predicted features plus every kept residual row in turn
(the same rows for all candidates), each scored by the score model: the mean of those scores
is the prediction, their spread the uncertainty from the features; ``model_error_sd`` (e.g.
the model's cross-validated RMSE) adds the score model's own error. The candidate with the
lowest expected squared distance to the target, plus a small cost of changing the current
parameters (:data:`DEFAULT_CHANGE_PENALTY`), wins.

**Search space** — what "validated" means here: a grid (``steps`` per parameter) over the
ranges of :class:`SearchSpace` (inside ``FPVCParams``' own bounds), narrowed to the range the
subject's sessions cover (no extrapolation: a parameter never varied stays at its value), with
V_lm at most the speed cap ``v_max_mm_s`` and the device's ``max_pedal_speed_mm_s``. The result
is an ``FPVCParams`` (validated again) — a suggestion for the therapist, not a command.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from sklearn.preprocessing import StandardScaler

from controller.device import HardLimits
from controller.fpvc import DEFAULT_PARAMS, FPVCParams
from participation.base import SCORE_MAX, SCORE_MIN, Array, Model, ModelError
from participation.dataset import PARAM_COLUMNS, Dataset, Mode, SessionRecord

__all__ = [
    "DEFAULT_CHANGE_PENALTY",
    "DEFAULT_SPACE",
    "DEFAULT_TARGET",
    "FeatureResponse",
    "Recommendation",
    "SearchSpace",
    "recommend",
]

DEFAULT_TARGET: Final = 3.0
"""Score 3, "excitement": engaged, neither bored nor overwhelmed."""

MIN_HISTORY: Final = 5
"""Fewest answered sessions of the subject a recommendation rests on."""

DEFAULT_CHANGE_PENALTY: Final = 0.1
"""Changing one parameter across its whole searched range costs as much as an RMS score
error of √0.1 ≈ 0.3: among parameter sets that hit the target about equally, the smallest
change from the current ones wins (one knob rather than three, where one suffices)."""

_LOG_FEATURES: Final = ("log_mav_n", "log_rms_n", "log_var_n2")
_RESPONSE_ALPHA: Final = 0.1


@dataclass(frozen=True)
class SearchSpace:
    """Ranges searched for each parameter (mm/(N·s), N, mm/s) and grid steps per parameter."""

    k_l_mm_per_n_s: tuple[float, float] = (1.0, 20.0)
    f_i_n: tuple[float, float] = (0.0, 30.0)
    v_lm_mm_s: tuple[float, float] = (10.0, 200.0)
    steps: int = 9

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ModelError(f"steps must be ≥ 1, got {self.steps}")
        for name in PARAM_COLUMNS:
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ModelError(f"search range of {name} must be finite, low ≤ high")
            # The bounds must be parameters the planner accepts (raises ValidationError).
            FPVCParams(**{name: low})
            FPVCParams(**{name: high})


DEFAULT_SPACE: Final = SearchSpace()


def _param_design(k_l: Array, f_i: Array, v_lm: Array, mode_cpm: Array) -> Array:
    lk, lv = np.log(k_l), np.log(v_lm)
    return np.column_stack((lk, lk * lk, f_i, f_i * f_i, lv, lv * lv, mode_cpm))


@dataclass(frozen=True)
class FeatureResponse:
    """A subject's MCF features as a function of the FPVC parameters and mode.

    Attributes:
        scaler: standardises the parameter design.
        coef: (design columns, 3) ridge coefficients for log MAV, log RMS, log VAR.
        intercept: (3,) the mean log features.
        residuals: (n, 4) in-sample residuals of the 3 log features and of ZC.
        zc_mean: mean ZC per mode (and "all").
    """

    scaler: Any
    coef: Array
    intercept: Array
    residuals: Array
    zc_mean: Mapping[str, float]

    @classmethod
    def fit(cls, history: Dataset, alpha: float = _RESPONSE_ALPHA) -> FeatureResponse:
        """Fit to a subject's sessions (their features, parameters and modes)."""
        if len(history) < 2:
            raise ModelError(f"a feature response needs at least 2 sessions, got {len(history)}")
        p = history.matrix((*PARAM_COLUMNS, "mode_cpm"))
        design = _param_design(p[:, 0], p[:, 1], p[:, 2], p[:, 3])
        scaler = StandardScaler().fit(design)
        z = scaler.transform(design)
        logs = history.matrix(_LOG_FEATURES)
        intercept = logs.mean(axis=0)
        gram = z.T @ z + alpha * np.eye(z.shape[1])
        coef = np.linalg.lstsq(gram, z.T @ (logs - intercept), rcond=None)[0]
        zc = history.matrix(("zc",))[:, 0]
        modes = np.array(history.modes)
        zc_mean = {"all": float(zc.mean())}
        for mode in ("motomed", "cpm"):
            if np.any(modes == mode):
                zc_mean[mode] = float(zc[modes == mode].mean())
        zc_fit = np.array([zc_mean.get(m, zc_mean["all"]) for m in modes])
        residuals = np.column_stack((logs - (intercept + z @ coef), zc - zc_fit))
        return cls(scaler, np.asarray(coef), intercept, residuals, zc_mean)

    def predict_logs(self, k_l: Array, f_i: Array, v_lm: Array, mode: Mode) -> Array:
        """Mean log MAV, log RMS, log VAR (ln N, ln N, ln N²) per parameter set, (n, 3)."""
        mode_cpm = np.full(k_l.shape, 1.0 if mode == "cpm" else 0.0)
        z = self.scaler.transform(_param_design(k_l, f_i, v_lm, mode_cpm))
        return np.asarray(self.intercept + z @ self.coef, dtype=np.float64)

    def zc_for(self, mode: Mode) -> float:
        """The subject's mean ZC in ``mode`` (all sessions' mean if it never ran that mode)."""
        return self.zc_mean.get(mode, self.zc_mean["all"])


@dataclass(frozen=True)
class Recommendation:
    """Parameters for the next session, and what the model expects of them.

    Attributes:
        params: the suggested FPVC parameters (the current ones with k_l, F_i, V_lm changed).
        mode: the mode it is for.
        target: the score aimed at.
        predicted_score: mean predicted score (clipped to 1–5).
        score_sd: its uncertainty, score points (feature scatter and ``model_error_sd``).
        p_target: share of the feature draws whose rounded prediction is the target.
        model: the score model's name.
        n_sessions: the subject's answered sessions it rests on.
        searched: the range actually searched per parameter.
        candidates: parameter sets evaluated.
        expected_features: predicted MAV (N), RMS (N), VAR (N²), ZC of the session.
        current_predicted_score: the same prediction for the current parameters.
    """

    params: FPVCParams
    mode: Mode
    target: float
    predicted_score: float
    score_sd: float
    p_target: float
    model: str
    n_sessions: int
    searched: Mapping[str, tuple[float, float]]
    candidates: int
    expected_features: Mapping[str, float]
    current_predicted_score: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "params": self.params.model_dump(mode="json"),
            "mode": self.mode,
            "target": self.target,
            "predicted_score": self.predicted_score,
            "score_sd": self.score_sd,
            "p_target": self.p_target,
            "model": self.model,
            "n_sessions": self.n_sessions,
            "searched": {k: list(v) for k, v in self.searched.items()},
            "candidates": self.candidates,
            "expected_features": dict(self.expected_features),
            "current_predicted_score": self.current_predicted_score,
            "suggestion": True,
        }


def _ranges(
    history: Dataset, space: SearchSpace, current: FPVCParams, limits: HardLimits | None
) -> dict[str, tuple[float, float]]:
    observed = history.matrix(PARAM_COLUMNS)
    ranges: dict[str, tuple[float, float]] = {}
    for i, name in enumerate(PARAM_COLUMNS):
        low = max(getattr(space, name)[0], float(observed[:, i].min()))
        high = min(getattr(space, name)[1], float(observed[:, i].max()))
        if name == "v_lm_mm_s":
            cap = current.v_max_mm_s
            if limits is not None:
                cap = min(cap, limits.max_pedal_speed_mm_s)
            high = min(high, cap)
        if low > high:
            raise ModelError(
                f"no {name} is both in the search range {getattr(space, name)} and among the "
                f"subject's sessions ({observed[:, i].min():g}–{observed[:, i].max():g})"
            )
        ranges[name] = (low, high)
    return ranges


def _records(params: Array, logs: Array, zc: Array, mode: Mode) -> list[SessionRecord]:
    features = np.exp(logs)
    return [
        SessionRecord(
            session_id=f"candidate-{i}",
            subject="candidate",
            mode=mode,
            mav_n=float(features[i, 0]),
            rms_n=float(features[i, 1]),
            var_n2=float(features[i, 2]),
            zc=max(0, round(float(zc[i]))),
            k_l_mm_per_n_s=float(params[i, 0]),
            f_i_n=float(params[i, 1]),
            v_lm_mm_s=float(params[i, 2]),
        )
        for i in range(params.shape[0])
    ]


def recommend(
    history: Dataset,
    model: Model,
    *,
    mode: Mode,
    target: float = DEFAULT_TARGET,
    current: FPVCParams = DEFAULT_PARAMS,
    space: SearchSpace = DEFAULT_SPACE,
    limits: HardLimits | None = None,
    model_error_sd: float = 0.0,
    max_draws: int = 32,
    change_penalty: float = DEFAULT_CHANGE_PENALTY,
    seed: int = 0,
) -> Recommendation:
    """The parameters expected to bring the subject's next ``mode`` session closest to ``target``.

    Args:
        history: the subject's answered sessions (features, parameters, scores).
        model: the score model, fitted here on ``history``.
        mode: the mode of the next session.
        target: the score to aim at (1–5; default 3, excitement).
        current: the parameters the next session would otherwise use (the other fields of
            the result come from here, and ties go to the candidate nearest to it).
        space: the ranges and grid steps searched.
        limits: the robot's hard caps (V_lm at most its max pedal speed), if known.
        model_error_sd: the score model's own error sd (e.g. its CV RMSE), added to the
            uncertainty.
        max_draws: residual rows used per candidate (a random subset if there are more).
        change_penalty: weight of the squared change from ``current`` (each parameter's change
            as a fraction of its searched range) against the squared score error.
        seed: chooses that subset.

    Raises:
        ModelError: fewer than :data:`MIN_HISTORY` sessions, or a target outside 1–5.
    """
    if not SCORE_MIN <= target <= SCORE_MAX:
        raise ModelError(f"target must be a score in 1–5, got {target}")
    if len(history) < MIN_HISTORY:
        raise ModelError(
            f"a recommendation needs at least {MIN_HISTORY} answered sessions of the subject, "
            f"got {len(history)}"
        )
    if change_penalty < 0.0:
        raise ModelError(f"change_penalty must be ≥ 0, got {change_penalty}")
    if max_draws < 1:
        raise ModelError(f"max_draws must be ≥ 1, got {max_draws}")
    response = FeatureResponse.fit(history)
    predictor = model.fit(history)
    ranges = _ranges(history, space, current, limits)
    axes = [
        np.unique(np.linspace(low, high, space.steps if high > low else 1))
        for low, high in ranges.values()
    ]
    grid = np.array(list(itertools.product(*axes)))
    now = np.array([[getattr(current, name) for name in PARAM_COLUMNS]])
    candidates = np.vstack((grid, now))
    residuals = response.residuals
    if residuals.shape[0] > max_draws:
        pick = np.random.default_rng(seed).choice(residuals.shape[0], max_draws, replace=False)
        residuals = residuals[np.sort(pick)]
    n_c, n_d = candidates.shape[0], residuals.shape[0]
    repeated = np.repeat(candidates, n_d, axis=0)
    logs = response.predict_logs(repeated[:, 0], repeated[:, 1], repeated[:, 2], mode)
    logs += np.tile(residuals[:, :3], (n_c, 1))
    zc = response.zc_for(mode) + np.tile(residuals[:, 3], n_c)
    records = _records(repeated, logs, zc, mode)
    data = Dataset(tuple(records), np.full(len(records), math.nan))
    scores = np.clip(predictor.predict(data), SCORE_MIN, SCORE_MAX).reshape(n_c, n_d)
    spans = np.array([max(high - low, 1e-9) for low, high in ranges.values()])
    distance2 = (((grid - now) / spans) ** 2).sum(axis=1)
    loss = np.mean((scores[:-1] - target) ** 2, axis=1) + change_penalty * distance2
    best = int(np.lexsort((distance2, np.round(loss, 9)))[0])
    chosen = dict(zip(PARAM_COLUMNS, grid[best].tolist(), strict=True))
    params = current.model_copy(update=chosen)
    params = FPVCParams.model_validate(params.model_dump())
    rounded = np.floor(scores[best] + 0.5)
    mean_logs = response.predict_logs(grid[best : best + 1, 0], grid[best : best + 1, 1],
                                      grid[best : best + 1, 2], mode)[0]  # fmt: skip
    return Recommendation(
        params=params,
        mode=mode,
        target=float(target),
        predicted_score=float(scores[best].mean()),
        score_sd=float(math.sqrt(float(scores[best].var()) + model_error_sd**2)),
        p_target=float(np.mean(rounded == round(target))),
        model=model.name,
        n_sessions=len(history),
        searched=ranges,
        candidates=int(grid.shape[0]),
        expected_features={
            "mav_n": float(math.exp(mean_logs[0])),
            "rms_n": float(math.exp(mean_logs[1])),
            "var_n2": float(math.exp(mean_logs[2])),
            "zc": response.zc_for(mode),
        },
        current_predicted_score=float(scores[-1].mean()),
    )
