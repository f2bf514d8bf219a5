from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from participation.baselines import Majority, Ridge
from participation.dataset import build_dataset
from participation.errors import DatasetError
from participation.holdout import held_out_predictions, held_out_split
from participation.sweeps import sweep_series
from tests.participation.records import DEFAULTS, LEVELS, effort_n, sweep_records


def test_each_sweep_is_one_parameter_at_its_levels_with_the_others_at_defaults() -> None:
    records = sweep_records("A", preferred_n=25.0, seed=1, repeats=2)
    series = sweep_series(records, "motomed", DEFAULTS)  # type: ignore[arg-type]
    for name, levels in LEVELS.items():
        s = series[name]  # type: ignore[index]
        assert s.levels.tolist() == list(levels)
        # Two repeats per level; the all-defaults session (the middle level) is in every
        # sweep's plan, so it is averaged over 3 sweeps × 2 repeats.
        assert s.sessions.tolist() == [2, 2, 6, 2, 2]
        expected = [
            np.mean([r.mav_n for r in records if r.mode == "motomed"
                     and getattr(r, name) == level
                     and all(getattr(r, o) == DEFAULTS[o] for o in DEFAULTS if o != name)])
            for level in levels
        ]  # fmt: skip
        assert s.mav_n == pytest.approx(expected)
    # The paper's §3.3 trend in the test rule: effort falls as k_l rises.
    k_l = series["k_l_mm_per_n_s"]
    assert np.all(np.diff(k_l.mav_n) < 0)
    assert effort_n(5.0, 10.0, 70.0, "motomed") > effort_n(10.0, 10.0, 70.0, "motomed")


def test_scores_average_the_answered_sessions_only() -> None:
    records = sweep_records("A", preferred_n=25.0, seed=1)
    some_unanswered = [
        r if i % 2 else dataclasses.replace(r, score=None) for i, r in enumerate(records)
    ]
    series = sweep_series(some_unanswered, "cpm", DEFAULTS)  # type: ignore[arg-type]
    for s in series.values():
        assert np.all(np.isnan(s.score) | ((s.score >= 1) & (s.score <= 5)))


def test_no_sweep_is_a_clear_error() -> None:
    records = sweep_records("A", preferred_n=25.0)
    with pytest.raises(DatasetError, match="no cpm sessions of subject 'B'"):
        sweep_series(records, "cpm", DEFAULTS, subject="B")  # type: ignore[arg-type]
    only_defaults = [r for r in records if r.k_l_mm_per_n_s == 7.5 and r.f_i_n == 10.0
                     and r.v_lm_mm_s == 70.0]  # fmt: skip
    with pytest.raises(DatasetError, match="a sweep needs at least two"):
        sweep_series(only_defaults, "motomed", DEFAULTS)  # type: ignore[arg-type]


def test_held_out_is_the_papers_20_10_split_and_never_trains_on_its_tests() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0, seed=2))
    train, test = held_out_split(len(data), seed=3)
    assert (len(train), len(test)) == (20, 10) and not set(train) & set(test)
    held = held_out_predictions(Ridge(), data, seed=3)
    assert held.n_train == 20 and len(held.session_ids) == 10
    assert held.session_ids == tuple(data.records[i].session_id for i in test)
    # A constant model's accuracy is the share of held-out answers equal to its constant.
    majority = held_out_predictions(Majority(), data, seed=3)
    constant = majority.predicted[0]
    assert majority.accuracy(0.5) == pytest.approx(float(np.mean(majority.actual == constant)))
    assert 0.0 <= held.accuracy(0.25) <= held.accuracy(0.5) <= 1.0
