"""Does following the recommender help? Virtual patients, three sessions each way.

``helrr participation evaluate --recommender`` runs, for every virtual patient of a held-out
simulated cohort (``--seed``, default 1000: never used to tune the models or the recommender):

1. the paper's sweep of one mode (15 tasks: k_l, F_i, V_lm at five levels each) as its history;
2. the product's choice of score model on that history (every candidate cross-validated, the
   lowest MAE wins: ``participation.selection.select_model``) and the recommendation for the
   next session aiming at the target score (``participation.recommend``);
3. three sessions with the recommended parameters and, from the same state and with the same
   random streams, three with the defaults.

A patient *reaches the target* in an arm when the mean score of its three sessions is within
0.5 of the target (nearer to it than to any other score). The shares of patients who reach it
in each arm get Wilson intervals; their difference a percentile bootstrap over patients (the
arms are paired: the same patients). The mean distance of the scores from the target is
reported beside them.
"""

from __future__ import annotations

import contextlib
import logging
import random
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from typing import Any, Final

import numpy as np

from backend.cohort import CohortError, CohortTask, simulate_subject, sweep_tasks
from controller.fpvc import DEFAULT_PARAMS, FPVCParams
from controller.robot.patient import PatientProfile, sample_profile
from participation.dataset import Mode, SessionRecord, build_dataset
from participation.evaluate import CVConfig, Interval, default_models, make_models, wilson_interval
from participation.recommend import recommend
from participation.selection import select_model

__all__ = [
    "DEFAULT_PATIENTS",
    "DEFAULT_SEED",
    "PatientOutcome",
    "RecommenderEvaluation",
    "evaluate_patient",
    "evaluate_recommender",
]

logger = logging.getLogger(__name__)

DEFAULT_SEED: Final = 1000
"""The held-out cohort's seed: no model or recommender setting was tuned on it."""
DEFAULT_PATIENTS: Final = 20
FOLLOW_SESSIONS: Final = 3
REACHED_WITHIN: Final = 0.5


@dataclass(frozen=True)
class PatientOutcome:
    """One virtual patient's two arms.

    Attributes:
        patient: its index in the cohort (0-based).
        model: the score model chosen on its history.
        params: the recommended parameters.
        recommended_scores, default_scores: its answers after each follow-up session.
    """

    patient: int
    model: str
    params: FPVCParams
    recommended_scores: tuple[int, ...]
    default_scores: tuple[int, ...]

    def distance(self, arm: str, target: float) -> float:
        """Mean |score − target| of an arm ("recommended" or "default")."""
        scores = self.recommended_scores if arm == "recommended" else self.default_scores
        return float(np.mean(np.abs(np.asarray(scores, dtype=np.float64) - target)))

    def reached(self, arm: str, target: float) -> bool:
        """The arm's mean score is within 0.5 of the target."""
        scores = self.recommended_scores if arm == "recommended" else self.default_scores
        return abs(float(np.mean(scores)) - target) < REACHED_WITHIN


def _records(sims: Sequence[Any], label: str) -> list[SessionRecord]:
    records = []
    for i, sim in enumerate(sims):
        features, params = sim.summary.features, sim.task.params
        records.append(
            SessionRecord(
                session_id=i,
                subject=label,
                mode=sim.task.mode,
                mav_n=features.mav_n,
                rms_n=features.rms_n,
                var_n2=features.var_n2,
                zc=features.zc,
                k_l_mm_per_n_s=params.k_l_mm_per_n_s,
                f_i_n=params.f_i_n,
                v_lm_mm_s=params.v_lm_mm_s,
                score=sim.answer.score,
            )
        )
    return records


def evaluate_patient(
    patient: int,
    profile: PatientProfile,
    seed: int,
    *,
    mode: Mode = "motomed",
    target: float = 3.0,
    task_s: float = 60.0,
    period_s: float = 0.01,
) -> PatientOutcome:
    """Run one patient's history, recommendation and both arms (a worker process's job)."""
    logging.getLogger("controller").setLevel(logging.WARNING)
    rng = random.Random(seed)
    history_seed, follow_seed = rng.getrandbits(32), rng.getrandbits(32)
    history = list(
        simulate_subject(
            profile, sweep_tasks(modes=(mode,)), seed=history_seed, task_s=task_s,
            period_s=period_s,
        )
    )  # fmt: skip
    data = build_dataset(_records(history, f"patient-{patient}"))
    model_name = select_model(default_models(seed), data, CVConfig(repeats=1, seed=seed))
    model = make_models([model_name], seed=seed)[0]
    suggestion = recommend(data, model, mode=mode, target=target, seed=seed)

    def arm(params: FPVCParams) -> tuple[int, ...]:
        tasks = [CohortTask(mode, "follow-up", params)] * FOLLOW_SESSIONS
        runs = simulate_subject(profile, tasks, seed=follow_seed, task_s=task_s, period_s=period_s)
        return tuple(int(sim.answer.score) for sim in runs)

    return PatientOutcome(
        patient=patient,
        model=model_name,
        params=suggestion.params,
        recommended_scores=arm(suggestion.params),
        default_scores=arm(DEFAULT_PARAMS),
    )


@dataclass(frozen=True)
class RecommenderEvaluation:
    """Both arms over a cohort, with intervals (see the module docstring)."""

    outcomes: tuple[PatientOutcome, ...]
    target: float
    mode: Mode
    seed: int
    confidence: float = 0.95
    bootstrap: int = 5000

    def _reached(self, arm: str) -> np.ndarray[Any, np.dtype[np.float64]]:
        return np.array([o.reached(arm, self.target) for o in self.outcomes], dtype=np.float64)

    def share(self, arm: str) -> Interval:
        """Share of patients reaching the target in an arm, with its Wilson interval."""
        value = float(self._reached(arm).mean())
        low, high = wilson_interval(value, len(self.outcomes), self.confidence)
        return Interval(value, low, high)

    def difference(self) -> Interval:
        """Share reached with recommendations minus with defaults (paired bootstrap)."""
        diff = self._reached("recommended") - self._reached("default")
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 31]))
        boot = diff[rng.integers(0, diff.size, size=(self.bootstrap, diff.size))].mean(axis=1)
        alpha = (1.0 - self.confidence) / 2.0
        low, high = (float(q) for q in np.quantile(boot, [alpha, 1.0 - alpha]))
        return Interval(float(diff.mean()), low, high)

    def mean_distance(self, arm: str) -> float:
        return float(np.mean([o.distance(arm, self.target) for o in self.outcomes]))

    def as_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "target": self.target,
            "seed": self.seed,
            "patients": len(self.outcomes),
            "sessions_per_arm": FOLLOW_SESSIONS,
            "reached_within": REACHED_WITHIN,
            "recommended": {**self.share("recommended").as_dict(),
                            "mean_distance": self.mean_distance("recommended")},
            "default": {**self.share("default").as_dict(),
                        "mean_distance": self.mean_distance("default")},
            "difference": self.difference().as_dict(),
            "outcomes": [
                {"patient": o.patient, "model": o.model,
                 "params": o.params.model_dump(mode="json"),
                 "recommended_scores": list(o.recommended_scores),
                 "default_scores": list(o.default_scores)}
                for o in self.outcomes
            ],
        }  # fmt: skip

    def format(self) -> str:
        """A few lines for the terminal."""
        rec, dflt, diff = self.share("recommended"), self.share("default"), self.difference()
        d_rec, d_dflt = self.mean_distance("recommended"), self.mean_distance("default")

        def pct(iv: Interval) -> str:
            return f"{100 * iv.value:.0f} % ({100 * iv.low:.0f}–{100 * iv.high:.0f})"

        return "\n".join([
            f"{len(self.outcomes)} virtual patients (seed {self.seed}), {self.mode}, target "
            f"{self.target:g}: after the sweep, {FOLLOW_SESSIONS} sessions with the recommended "
            f"parameters and {FOLLOW_SESSIONS} with the defaults each",
            f"reached the target (mean score within {REACHED_WITHIN} of it):",
            f"  recommended {pct(rec)}, mean |score − target| {d_rec:.2f}",
            f"  defaults    {pct(dflt)}, mean |score − target| {d_dflt:.2f}",
            f"  difference  {100 * diff.value:+.0f} points "
            f"({100 * diff.low:+.0f} to {100 * diff.high:+.0f}, paired bootstrap)",
        ])  # fmt: skip


def evaluate_recommender(
    *,
    patients: int = DEFAULT_PATIENTS,
    seed: int = DEFAULT_SEED,
    mode: Mode = "motomed",
    target: float = 3.0,
    task_s: float = 60.0,
    period_s: float = 0.01,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> RecommenderEvaluation:
    """Run :func:`evaluate_patient` for ``patients`` virtual patients drawn with ``seed``.

    Raises:
        CohortError: a bad option (the message names it).
    """
    if not 1 <= patients <= 500:
        raise CohortError(f"--patients must be in 1..500, got {patients}")
    if workers < 1:
        raise CohortError(f"--workers must be ≥ 1, got {workers}")
    if not 1.0 <= target <= 5.0:
        raise CohortError(f"--target must be in 1..5, got {target}")
    rng = random.Random(seed)
    plans = [(i, sample_profile(rng), rng.getrandbits(32)) for i in range(patients)]
    job = partial(evaluate_patient, mode=mode, target=target, task_s=task_s, period_s=period_s)
    outcomes: list[PatientOutcome] = []
    with contextlib.ExitStack() as stack:
        pool = None
        if workers > 1:
            pool = stack.enter_context(
                ProcessPoolExecutor(min(workers, patients), mp_context=get_context("spawn"))
            )
        futures = [pool.submit(job, *plan) for plan in plans] if pool is not None else None
        for n, plan in enumerate(plans):
            outcomes.append(futures[n].result() if futures is not None else job(*plan))
            if progress is not None:
                progress(len(outcomes), patients)
    return RecommenderEvaluation(tuple(outcomes), target=target, mode=mode, seed=seed)
