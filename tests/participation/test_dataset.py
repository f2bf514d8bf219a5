from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from participation.dataset import (
    COLUMNS,
    FEATURE_COLUMNS,
    PAPER_INPUTS,
    DatasetError,
    MinMaxScaler,
    SessionRecord,
    build_dataset,
    paper_inputs,
    prediction_dataset,
)
from tests.participation.records import sweep_records


def _record(**overrides: object) -> SessionRecord:
    values: dict[str, object] = {
        "session_id": 1,
        "subject": "S-1",
        "mode": "motomed",
        "mav_n": 20.0,
        "rms_n": 21.0,
        "var_n2": 450.0,
        "zc": 15,
        "k_l_mm_per_n_s": 7.5,
        "f_i_n": 10.0,
        "v_lm_mm_s": 70.0,
        "score": 3,
    }
    values.update(overrides)
    return SessionRecord(**values)  # type: ignore[arg-type]


def test_paper_inputs_are_the_four_features_and_three_parameters() -> None:
    assert PAPER_INPUTS == ("mav_n", "rms_n", "var_n2", "zc", "k_l_mm_per_n_s", "f_i_n",
                            "v_lm_mm_s")  # fmt: skip
    assert paper_inputs(False) == FEATURE_COLUMNS
    assert paper_inputs(True) == PAPER_INPUTS


def test_sessions_without_a_score_are_not_training_data() -> None:
    records = [_record(session_id=1), _record(session_id=2, score=None), _record(session_id=3)]
    data = build_dataset(records)
    assert [r.session_id for r in data.records] == [1, 3]
    assert data.y.tolist() == [3.0, 3.0]
    predict = prediction_dataset(records)
    assert len(predict) == 3
    assert math.isnan(predict.y[1])


def test_subject_filter_and_order_are_kept() -> None:
    records = sweep_records("A", preferred_n=25.0) + sweep_records("B", preferred_n=20.0,
                                                                    start_id=100)  # fmt: skip
    pooled = build_dataset(records)
    assert pooled.subjects == ("A", "B")
    only_b = build_dataset(records, subject="B")
    assert len(only_b) == 30
    assert {r.subject for r in only_b.records} == {"B"}
    assert only_b.records == pooled.for_subject("B").records
    with pytest.raises(DatasetError, match="no sessions of subject 'C'"):
        pooled.for_subject("C")


def test_columns_including_derived_ones() -> None:
    data = build_dataset([_record(mode="cpm"), _record(session_id=2, mav_n=40.0)])
    x = data.matrix(("mav_n", "log_mav_n", "log_k_l", "log_v_lm", "mode_cpm", "zc"))
    np.testing.assert_allclose(
        x,
        [[20.0, math.log(20.0), math.log(7.5), math.log(70.0), 1.0, 15.0],
         [40.0, math.log(40.0), math.log(7.5), math.log(70.0), 0.0, 15.0]],
    )  # fmt: skip
    assert set(COLUMNS) >= set(PAPER_INPUTS)
    with pytest.raises(DatasetError, match="unknown column 'force'"):
        data.matrix(("force",))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("mav_n", -1.0, "mav_n must be a finite number > 0"),
        ("rms_n", math.nan, "rms_n must be a finite number > 0"),
        ("var_n2", 0.0, "var_n2 must be a finite number > 0"),
        ("k_l_mm_per_n_s", math.inf, "k_l_mm_per_n_s must be"),
        ("f_i_n", -2.0, "f_i_n must be a finite number ≥ 0"),
        ("zc", -1, "zc must be ≥ 0"),
        ("score", 6, "score must be an integer 1–5"),
        ("score", 2.5, "score must be an integer 1–5"),
        ("mode", "walk", "mode must be 'motomed' or 'cpm'"),
    ],
)
def test_bad_records_name_the_session_and_field(field: str, value: object, message: str) -> None:
    record = dataclasses.replace(_record(session_id=42), **{field: value})
    with pytest.raises(DatasetError, match=f"session 42: {message}"):
        build_dataset([record])


def test_subset_takes_rows_in_the_order_given() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    part = data.subset(np.array([5, 2, 9]))
    assert [r.session_id for r in part.records] == [5, 2, 9]
    np.testing.assert_array_equal(part.y, data.y[[5, 2, 9]])


def test_min_max_scaler_maps_the_fitted_range_to_minus_one_one() -> None:
    x = np.array([[0.0, 5.0, 2.0], [10.0, 5.0, 4.0], [5.0, 5.0, 3.0]])
    scaler = MinMaxScaler.fit(x)
    z = scaler.transform(x)
    np.testing.assert_allclose(z[:, 0], [-1.0, 1.0, 0.0])
    np.testing.assert_allclose(z[:, 1], 0.0)  # a constant column maps to 0
    np.testing.assert_allclose(z[:, 2], [-1.0, 1.0, 0.0])
    # Values beyond the fitted range extrapolate linearly, nothing is clipped.
    np.testing.assert_allclose(scaler.transform(np.array([[20.0, 7.0, 1.0]])), [[3.0, 0.0, -2.0]])
    np.testing.assert_allclose(scaler.inverse(z), np.column_stack((x[:, 0], [5.0] * 3, x[:, 2])))
