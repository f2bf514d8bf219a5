from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS
from participation.base import ModelError
from participation.baselines import OrdinalLogit, Ridge
from participation.dataset import Dataset, SessionRecord, build_dataset
from participation.recommend import FeatureResponse, SearchSpace, recommend
from tests.participation.records import CUTS, effort_n, sweep_records

TOLERANCE = 0.2


def _history(preferred_n: float, **options: object) -> Dataset:
    return build_dataset(
        sweep_records("A", preferred_n=preferred_n, tolerance=TOLERANCE, **options)  # type: ignore[arg-type]
    )


def _true_latent(params: object, mode: str, preferred_n: float) -> float:
    effort = effort_n(params.k_l_mm_per_n_s, params.f_i_n, params.v_lm_mm_s, mode)  # type: ignore[attr-defined]
    return math.log(effort / preferred_n) / TOLERANCE


def test_feature_response_follows_the_parameters() -> None:
    history = _history(25.0, feature_noise=0.0, answer_noise=0.0)
    response = FeatureResponse.fit(history)
    p = history.matrix(("k_l_mm_per_n_s", "f_i_n", "v_lm_mm_s"))
    for mode in ("motomed", "cpm"):
        rows = np.array([r.mode == mode for r in history.records])
        predicted = response.predict_logs(p[rows, 0], p[rows, 1], p[rows, 2], mode)
        actual = history.subset(np.flatnonzero(rows)).matrix(("log_mav_n",))[:, 0]
        np.testing.assert_allclose(predicted[:, 0], actual, atol=0.08)
    assert response.zc_for("motomed") == pytest.approx(15.5, abs=0.6)
    assert response.zc_for("cpm") == pytest.approx(19.5, abs=0.6)
    assert response.residuals.shape == (30, 4)


@pytest.mark.parametrize("preferred_n", [16.0, 34.0])
@pytest.mark.parametrize("mode", ["motomed", "cpm"])
def test_recommendation_hits_the_target_of_the_true_rule(preferred_n: float, mode: str) -> None:
    history = _history(preferred_n, answer_noise=0.1)
    result = recommend(history, OrdinalLogit(), mode=mode)  # type: ignore[arg-type]
    assert result.predicted_score == pytest.approx(3.0, abs=0.3)
    # Under the rule the sessions came from, the suggestion is an "excitement" session...
    assert CUTS[1] <= _true_latent(result.params, mode, preferred_n) <= CUTS[2]
    # ... where the current parameters are not (the subject finds them boring or stressful).
    assert abs(_true_latent(DEFAULT_PARAMS, mode, preferred_n)) > 0.5
    assert result.current_predicted_score != pytest.approx(3.0, abs=0.3)


def test_a_higher_target_asks_for_more_effort() -> None:
    history = _history(25.0, answer_noise=0.1)
    easy = recommend(history, Ridge(inputs=("log_rms_n",)), mode="motomed", target=1.0)
    hard = recommend(history, Ridge(inputs=("log_rms_n",)), mode="motomed", target=5.0)
    assert easy.expected_features["mav_n"] < hard.expected_features["mav_n"]
    assert _true_latent(easy.params, "motomed", 25.0) < _true_latent(hard.params, "motomed", 25.0)


def _change(params: object) -> float:
    """Squared change from the defaults, each parameter as a fraction of its sweep range."""
    return (
        ((params.k_l_mm_per_n_s - 7.5) / 5.0) ** 2  # type: ignore[attr-defined]
        + ((params.f_i_n - 10.0) / 16.0) ** 2  # type: ignore[attr-defined]
        + ((params.v_lm_mm_s - 70.0) / 80.0) ** 2  # type: ignore[attr-defined]
    )


def test_little_change_when_the_current_parameters_already_hit_the_target() -> None:
    preferred = effort_n(7.5, 10.0, 70.0, "motomed")
    history = _history(preferred, answer_noise=0.0, feature_noise=0.0)
    result = recommend(history, OrdinalLogit(), mode="motomed")
    free = recommend(history, OrdinalLogit(), mode="motomed", change_penalty=0.0)
    # At most one grid step (1/8 of a range) on one parameter; without the change penalty the
    # search is free to wander along the parameter sets that score the same.
    assert _change(result.params) <= (1 / 8) ** 2 + 1e-9
    assert _change(free.params) > 2 * (1 / 8) ** 2
    assert result.predicted_score == pytest.approx(3.0, abs=0.25)


def test_the_search_stays_inside_the_subjects_data_and_the_device_caps() -> None:
    history = _history(25.0)
    limits = dataclasses.replace(load_default_device().limits, max_pedal_speed_mm_s=80.0)
    result = recommend(history, OrdinalLogit(), mode="cpm", limits=limits)
    assert result.searched == {
        "k_l_mm_per_n_s": (5.0, 10.0),
        "f_i_n": (2.0, 18.0),
        "v_lm_mm_s": (30.0, 80.0),
    }
    assert 30.0 <= result.params.v_lm_mm_s <= 80.0
    narrow = SearchSpace(k_l_mm_per_n_s=(6.0, 7.0), steps=3)
    result = recommend(history, OrdinalLogit(), mode="cpm", space=narrow)
    assert result.searched["k_l_mm_per_n_s"] == (6.0, 7.0)
    assert result.candidates == 27
    # Only defaults in the history: nothing was varied, nothing is extrapolated.
    fixed = build_dataset(
        [dataclasses.replace(r, k_l_mm_per_n_s=7.5, f_i_n=10.0, v_lm_mm_s=70.0)
         for r in history.records]
    )  # fmt: skip
    result = recommend(fixed, OrdinalLogit(), mode="cpm")
    assert result.candidates == 1
    assert result.params == DEFAULT_PARAMS


def test_result_is_a_labelled_suggestion_in_json() -> None:
    result = recommend(_history(25.0), OrdinalLogit(), mode="motomed", model_error_sd=0.5)
    out = json.loads(json.dumps(result.as_dict()))
    assert out["suggestion"] is True
    assert out["model"] == "ordinal" and out["n_sessions"] == 30
    assert out["score_sd"] >= 0.5
    assert 0.0 <= out["p_target"] <= 1.0
    assert set(out["params"]) == set(DEFAULT_PARAMS.model_dump())


def test_bad_requests_are_refused() -> None:
    history = _history(25.0)
    with pytest.raises(ModelError, match="target must be a score in 1–5"):
        recommend(history, OrdinalLogit(), mode="motomed", target=6.0)
    with pytest.raises(ModelError, match="at least 5 answered sessions"):
        recommend(history.subset(range(4)), OrdinalLogit(), mode="motomed")
    with pytest.raises(ModelError, match="low ≤ high"):
        SearchSpace(f_i_n=(10.0, 5.0))
    with pytest.raises(ValueError, match="k_l_mm_per_n_s"):
        SearchSpace(k_l_mm_per_n_s=(0.0, 5.0))
    out_of_range = SearchSpace(f_i_n=(25.0, 30.0))
    with pytest.raises(ModelError, match="no f_i_n is both in the search range"):
        recommend(history, OrdinalLogit(), mode="motomed", space=out_of_range)


def _records_of(sims: list[object]) -> list[SessionRecord]:
    records = []
    for i, sim in enumerate(sims):
        f, p = sim.summary.features, sim.task.params  # type: ignore[attr-defined]
        records.append(
            SessionRecord(
                session_id=i, subject="virtual", mode=sim.task.mode,  # type: ignore[attr-defined]
                mav_n=f.mav_n, rms_n=f.rms_n, var_n2=f.var_n2, zc=f.zc,
                k_l_mm_per_n_s=p.k_l_mm_per_n_s, f_i_n=p.f_i_n, v_lm_mm_s=p.v_lm_mm_s,
                score=sim.answer.score,  # type: ignore[attr-defined]
            )
        )  # fmt: skip
    return records


@pytest.mark.slow
def test_following_a_recommendation_moves_the_virtual_patient_toward_the_target() -> None:
    """A virtual patient who finds the defaults boring: after the MOTomed sweep, the suggestion
    for its next sessions is rated nearer "excitement" than the defaults (fixed seeds)."""
    from backend.cohort import CohortTask, simulate_subject, sweep_tasks
    from controller.robot.patient import PatientProfile

    profile = PatientProfile(preferred_effort_n=40.0, effort_tolerance=0.3, answer_noise=0.2)
    history_tasks = sweep_tasks(modes=("motomed",))
    history = list(simulate_subject(profile, history_tasks, seed=1, task_s=30.0))
    data = build_dataset(_records_of(history))
    result = recommend(data, OrdinalLogit(), mode="motomed")
    follow = [CohortTask("motomed", "recommended", result.params)] * 3 + [
        CohortTask("motomed", "default", DEFAULT_PARAMS)
    ] * 3
    scores = [s.answer.score for s in simulate_subject(profile, follow, seed=2, task_s=30.0)]
    recommended, default = np.array(scores[:3]), np.array(scores[3:])
    assert result.params != DEFAULT_PARAMS
    assert np.mean(np.abs(recommended - 3)) < np.mean(np.abs(default - 3))
    assert np.mean(np.abs(recommended - 3)) <= 0.5
