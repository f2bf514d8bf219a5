"""``helrr participation evaluate --recommender``: virtual patients following recommendations."""

from __future__ import annotations

import json

import pytest

from backend.recommender_eval import PatientOutcome, RecommenderEvaluation, evaluate_recommender
from controller.fpvc import DEFAULT_PARAMS
from helrr.cli import main


def _outcome(
    patient: int, recommended: tuple[int, ...], default: tuple[int, ...]
) -> PatientOutcome:
    return PatientOutcome(patient, "ordinal", DEFAULT_PARAMS, recommended, default)


def test_reaching_the_target_is_a_mean_within_half_a_score() -> None:
    outcome = _outcome(0, (3, 3, 4), (2, 2, 2))
    assert outcome.reached("recommended", 3.0)  # mean 3.33
    assert not outcome.reached("default", 3.0)  # mean 2
    assert not _outcome(0, (3, 4, 4), (2, 2, 2)).reached("recommended", 3.0)  # mean 3.67
    assert outcome.distance("recommended", 3.0) == pytest.approx(1 / 3)


def test_shares_intervals_and_the_paired_difference() -> None:
    outcomes = tuple(
        [_outcome(i, (3, 3, 3), (2, 2, 2)) for i in range(6)]
        + [_outcome(6 + i, (2, 2, 2), (2, 2, 2)) for i in range(4)]
    )
    result = RecommenderEvaluation(outcomes, target=3.0, mode="motomed", seed=0)
    rec, dflt, diff = result.share("recommended"), result.share("default"), result.difference()
    assert rec.value == pytest.approx(0.6) and rec.low < 0.6 < rec.high
    assert dflt.value == 0.0
    assert diff.value == pytest.approx(0.6) and diff.low <= 0.6 <= diff.high
    # Paired: a patient who reaches the target either way adds nothing to the difference.
    same = RecommenderEvaluation(
        tuple(_outcome(i, (3, 3, 3), (3, 3, 3)) for i in range(5)), 3.0, "motomed", 0
    )
    assert same.difference().as_dict() == {"value": 0.0, "low": 0.0, "high": 0.0}
    assert "difference  +60 points" in result.format()


@pytest.mark.slow
def test_the_evaluation_runs_virtual_patients_through_both_arms() -> None:
    result = evaluate_recommender(patients=2, seed=5, task_s=15.0)
    assert [o.patient for o in result.outcomes] == [0, 1]
    for outcome in result.outcomes:
        assert len(outcome.recommended_scores) == len(outcome.default_scores) == 3
        assert all(1 <= s <= 5 for s in outcome.recommended_scores + outcome.default_scores)
    # Reproducible for a seed.
    again = evaluate_recommender(patients=1, seed=5, task_s=15.0)
    assert again.outcomes[0] == result.outcomes[0]


def test_cli_recommender_bad_options_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["participation", "evaluate", "--recommender", "--patients", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--patients must be in 1..500" in err
    assert main(["participation", "evaluate", "--recommender", "--target", "7"]) == 2
    assert "--target must be in 1..5" in capsys.readouterr().err


def test_cli_recommender_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["participation", "evaluate", "--recommender", "--patients", "1",
                 "--task-seconds", "10", "--seed", "3", "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert out["patients"] == 1 and out["seed"] == 3 and out["sessions_per_arm"] == 3
    assert set(out["recommended"]) == {"value", "low", "high", "mean_distance"}
    assert len(out["outcomes"][0]["recommended_scores"]) == 3
