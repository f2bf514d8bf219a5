"""Tests of controller.experiments: the metrics on constructed signals, and the paper's
acceptance criteria on the real simulation (ControlLoop + SimRobot + VirtualPatient)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from controller.device import load_default_device
from controller.experiments import (
    FORCE_VELOCITY_CASES,
    TRAJECTORY_CASES,
    CaseRun,
    ExperimentCase,
    ExperimentError,
    RunConfig,
    arrays_from_chunks,
    custom_case,
    force_velocity_metrics,
    run_case,
    speed_map,
    tangential_speeds,
    time_to_within,
    trajectory_metrics,
    validate_start,
)
from controller.fpvc import DEFAULT_PARAMS, PRESETS, tangential_speed
from controller.states import STATE_CODES
from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS, TelemetryChunk
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

DEVICE = load_default_device()
CASES = {case.name: case for case in TRAJECTORY_CASES + FORCE_VELOCITY_CASES}

# -- constructed runs ---------------------------------------------------------------------------


def _columns(t_s: np.ndarray, pedal: np.ndarray, **overrides: np.ndarray) -> dict[str, Any]:
    n = t_s.size
    columns: dict[str, Any] = {c.name: np.zeros(n, dtype=c.dtype) for c in TELEMETRY_COLUMNS}
    columns["tick"] = np.arange(n)
    columns["t_s"] = t_s
    columns["state"] = np.full(n, STATE_CODES["running"], dtype="u1")
    columns["pedal_x_mm"], columns["pedal_y_mm"], columns["pedal_z_mm"] = pedal.T
    columns.update(overrides)
    return columns


def _circle_point(angle_rad: float, radius_mm: float) -> tuple[float, float, float]:
    cx, cy, cz = DEFAULT_CIRCLE.center
    return (cx, cy + radius_mm * math.cos(angle_rad), cz + radius_mm * math.sin(angle_rad))


def _decaying_run(period_s: float = 0.002, duration_s: float = 8.0) -> CaseRun:
    """The pedal on a fixed radius of the circle, error 50·e^(−t) mm (outside)."""
    t_s = np.arange(round(duration_s / period_s)) * period_s
    error = 50.0 * np.exp(-t_s)
    pedal = np.array([_circle_point(math.pi / 2, 100.0 + e) for e in error])
    return CaseRun(
        case=CASES["circle-outside"],
        config=RunConfig(duration_s=duration_s, period_s=period_s),
        trajectory=DEFAULT_CIRCLE,
        columns=_columns(t_s, pedal),
    )


def test_time_to_within_interpolates_between_samples() -> None:
    t_s = np.array([0.0, 1.0, 2.0, 3.0])
    error = np.array([-20.0, -12.0, -4.0, -1.0])
    assert time_to_within(t_s, error, 8.0) == pytest.approx(1.5)
    assert time_to_within(t_s, error, 25.0) == 0.0
    assert time_to_within(t_s, error, 0.5) is None


def test_trajectory_metrics_of_an_exponential_decay() -> None:
    run = _decaying_run()
    metrics = trajectory_metrics(run)
    assert metrics.initial_error_mm == pytest.approx(50.0, abs=1e-9)
    assert metrics.measured_initial_error_mm == pytest.approx(50.0, abs=1e-9)
    # 50·e^(−t) = 5 at t = ln 10; the linear interpolation between 2 ms samples is within 1 µs.
    assert metrics.time_to_5mm_s == pytest.approx(math.log(10.0), abs=1e-5)
    assert metrics.time_to_10pct_s == pytest.approx(math.log(10.0), abs=1e-5)
    assert metrics.our_time_s == metrics.time_to_5mm_s
    assert metrics.deviation == pytest.approx(math.log(10.0) / 2.91 - 1.0, abs=1e-5)
    # RMS of 50·e^(−t) over [4, 8): 50·√((e^−8 − e^−16) / 8).
    expected_rms = 50.0 * math.sqrt((math.exp(-8.0) - math.exp(-16.0)) / 8.0)
    assert metrics.rms_error_after_4s_mm == pytest.approx(expected_rms, rel=2e-3)
    assert metrics.max_abs_error_after_4s_mm == pytest.approx(50.0 * math.exp(-4.0), rel=1e-6)


def test_trajectory_metrics_ignore_the_stop_after_the_session() -> None:
    run = _decaying_run(duration_s=6.0)
    columns = dict(run.columns)
    state = np.array(columns["state"])
    state[run.t_s >= 5.0] = STATE_CODES["stopped"]
    # After the stop the pedal is pushed far off: it must not count.
    pedal = run.pedal_mm.copy()
    pedal[run.t_s >= 5.0, 2] += 40.0
    columns["state"] = state
    columns["pedal_x_mm"], columns["pedal_y_mm"], columns["pedal_z_mm"] = pedal.T
    stopped = CaseRun(run.case, run.config, run.trajectory, columns)
    metrics = trajectory_metrics(stopped)
    assert metrics.max_abs_error_after_4s_mm == pytest.approx(50.0 * math.exp(-4.0), rel=1e-6)


def test_trajectory_metrics_refuse_a_run_that_never_ran() -> None:
    run = _decaying_run(duration_s=1.0)
    columns = dict(run.columns)
    columns["state"] = np.full(run.t_s.size, STATE_CODES["fault"], dtype="u1")
    with pytest.raises(ExperimentError, match="never ran"):
        trajectory_metrics(CaseRun(run.case, run.config, run.trajectory, columns))


def _map_following_run(lag_s: float, period_s: float = 0.002) -> CaseRun:
    """The pedal turning the circle counter-clockwise at the Eq. 20 speed of a force, lag_s late."""
    t_s = np.arange(round(6.0 / period_s)) * period_s
    force = 22.0 + 9.0 * np.sin(2.0 * math.pi * 0.4 * t_s)
    mapped = np.array([tangential_speed(float(f), DEFAULT_PARAMS) for f in force])
    delay = round(lag_s / period_s)
    actual = np.concatenate((np.full(delay, mapped[0]), mapped[: mapped.size - delay]))
    angle = np.concatenate(([0.0], np.cumsum(actual[1:] * period_s))) / 100.0
    pedal = np.array([_circle_point(a, 100.0) for a in angle])
    return CaseRun(
        case=CASES["motomed-ccw"],
        config=RunConfig(duration_s=6.0, period_s=period_s),
        trajectory=DEFAULT_CIRCLE,
        columns=_columns(t_s, pedal, mcf_filtered_n=force, v_t_mm_s=mapped),
    )


def test_speed_map_recovers_the_lag_of_a_run_that_follows_the_map() -> None:
    run = _map_following_run(lag_s=0.04)
    fitted = speed_map(run)
    assert fitted.lag_s == pytest.approx(0.04, abs=0.0021)
    assert fitted.rms_deviation_mm_s < 0.5
    assert fitted.correlation > 0.999
    assert fitted.fraction > 0.97
    desired, actual = tangential_speeds(run)
    assert np.all(desired > 0.0)
    assert np.all(actual[50:] > 0.0)


def test_speed_map_detects_a_run_that_does_not_follow_the_map() -> None:
    run = _map_following_run(lag_s=0.0)
    columns = dict(run.columns)
    # The same motion against a force that has nothing to do with it.
    columns["mcf_filtered_n"] = 22.0 + 9.0 * np.cos(2.0 * math.pi * 1.7 * run.t_s)
    columns["v_t_mm_s"] = np.array(
        [tangential_speed(float(f), DEFAULT_PARAMS) for f in columns["mcf_filtered_n"]]
    )
    fitted = speed_map(CaseRun(run.case, run.config, run.trajectory, columns))
    assert fitted.rms_deviation_mm_s > 5.0
    assert fitted.correlation < 0.5


def test_force_velocity_metrics_of_a_map_following_run() -> None:
    metrics = force_velocity_metrics(_map_following_run(lag_s=0.05))
    assert metrics.peak_push_n == pytest.approx(31.0, abs=0.01)
    assert metrics.peak_pull_n == pytest.approx(13.0, abs=0.01)
    assert metrics.desired_map_max_deviation_mm_s == 0.0
    assert metrics.map_lag_s == pytest.approx(0.05, abs=0.0021)
    assert metrics.direction_agreement == 1.0
    turns = metrics.mean_actual_speed_mm_s * 6.0 / DEFAULT_CIRCLE.length_mm
    assert metrics.cadence_cpm == pytest.approx(turns * 10.0, rel=0.01)


def test_arrays_from_chunks_concatenates_and_refuses_gaps() -> None:
    def chunk(seq: int, first: int, n: int) -> TelemetryChunk:
        arrays = {name: np.arange(first, first + n) for name in COLUMN_NAMES}
        return TelemetryChunk.from_arrays("s", seq, first, arrays)

    arrays = arrays_from_chunks([chunk(0, 0, 3), chunk(1, 3, 2)])
    assert arrays["tick"].tolist() == [0, 1, 2, 3, 4]
    assert arrays["t_s"].dtype == np.dtype("<f8")
    with pytest.raises(ExperimentError, match="gap"):
        arrays_from_chunks([chunk(0, 0, 3), chunk(1, 4, 2)])
    with pytest.raises(ExperimentError, match="no telemetry"):
        arrays_from_chunks([])


# -- starts and configuration -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "expected_mm"),
    [("circle-outside", 50.0), ("circle-inside", -50.0), ("line-above", -93.57),
     ("line-below", 89.49)],
)  # fmt: skip
def test_the_paper_starts_have_the_paper_initial_errors(name: str, expected_mm: float) -> None:
    case = CASES[name]
    assert validate_start(case.start_mm, case.mode, DEVICE) == pytest.approx(expected_mm, abs=0.01)
    assert case.paper_initial_error_mm == pytest.approx(expected_mm, abs=0.01)


def test_validate_start_names_the_option_and_the_problem() -> None:
    with pytest.raises(ExperimentError, match=r"--start .* outside the workspace"):
        validate_start((0.0, -670.0, 2000.0), "motomed", DEVICE)
    with pytest.raises(ExperimentError, match=r"--start .* actuator \d"):
        validate_start((0.0, -865.0, 430.0), "motomed", DEVICE)
    with pytest.raises(ExperimentError, match="position-error bound"):
        validate_start((0.0, -855.0, 410.0), "cpm", DEVICE)
    with pytest.raises(ExperimentError, match="finite"):
        validate_start((0.0, math.nan, 470.0), "cpm", DEVICE)


def test_run_config_refuses_bad_periods_and_durations() -> None:
    with pytest.raises(ExperimentError, match="--period"):
        RunConfig(period_s=0.003)
    with pytest.raises(ExperimentError, match="--duration"):
        RunConfig(duration_s=0.0)
    with pytest.raises(ExperimentError, match="--duration"):
        RunConfig(duration_s=math.inf)
    config = RunConfig(seed=3).with_feedforward(True)
    assert config.params.feedforward and config.seed == 3
    assert not config.with_feedforward(False).params.feedforward


def test_the_line_cases_run_on_the_paper_line() -> None:
    for case in (CASES["line-above"], CASES["line-below"]):
        assert case.mode == "cpm"
    assert DEFAULT_LINE.inclination_deg == pytest.approx(10.0)
    assert custom_case((0.0, -700.0, 300.0), "cpm").name == "custom-cpm"


# -- the real simulation ------------------------------------------------------------------------

SIM_DURATION_S = 8.0


@pytest.fixture(scope="module")
def trajectory_runs() -> dict[tuple[str, bool], CaseRun]:
    """The four starts, plain FPVC and with the feed-forward, 8 s each, seed 0."""
    runs: dict[tuple[str, bool], CaseRun] = {}
    for feedforward in (False, True):
        config = RunConfig(duration_s=SIM_DURATION_S, seed=0).with_feedforward(feedforward)
        for case in TRAJECTORY_CASES:
            runs[case.name, feedforward] = run_case(case, config)
    return runs


@pytest.mark.slow
def test_every_simulated_session_runs_its_course(
    trajectory_runs: dict[tuple[str, bool], CaseRun],
) -> None:
    for (name, _), run in trajectory_runs.items():
        assert run.final_state == "stopped", name
        assert run.end_reason == "program complete", name
        assert run.safety_events == (), name
        metrics = trajectory_metrics(run)
        # The first sample is the start, at rest, through 0.01 mm encoder quantisation.
        assert metrics.measured_initial_error_mm == pytest.approx(
            metrics.initial_error_mm, abs=0.03
        )
        assert run.t_s[-1] >= SIM_DURATION_S - 0.01
        # The loop's own error column agrees with the error of the recorded pedal positions.
        running = run.columns["state"] == STATE_CODES["running"]
        assert np.allclose(run.columns["error_mm"][running], run.error_mm[running], atol=1e-9)


@pytest.mark.slow
def test_circle_convergence_matches_the_paper(
    trajectory_runs: dict[tuple[str, bool], CaseRun],
) -> None:
    outside = trajectory_metrics(trajectory_runs["circle-outside", False])
    inside = trajectory_metrics(trajectory_runs["circle-inside", False])
    assert outside.time_to_5mm_s is not None and inside.time_to_5mm_s is not None
    # The actuators' lag pushes the pedal outward: from outside it converges more slowly.
    assert outside.time_to_5mm_s > inside.time_to_5mm_s
    assert outside.time_to_5mm_s == pytest.approx(2.91, rel=0.3)
    assert inside.time_to_5mm_s == pytest.approx(1.70, rel=0.3)


@pytest.mark.slow
def test_line_convergence_matches_the_paper(
    trajectory_runs: dict[tuple[str, bool], CaseRun],
) -> None:
    above = trajectory_metrics(trajectory_runs["line-above", False])
    below = trajectory_metrics(trajectory_runs["line-below", False])
    assert above.time_to_10pct_s == pytest.approx(2.35, rel=0.3)
    assert below.time_to_10pct_s == pytest.approx(2.31, rel=0.3)


@pytest.mark.slow
def test_steady_error_plain_and_with_feedforward(
    trajectory_runs: dict[tuple[str, bool], CaseRun],
) -> None:
    for case in TRAJECTORY_CASES:
        plain = trajectory_metrics(trajectory_runs[case.name, False])
        fed = trajectory_metrics(trajectory_runs[case.name, True])
        assert plain.rms_error_after_4s_mm is not None and fed.rms_error_after_4s_mm is not None
        assert plain.rms_error_after_4s_mm < 5.0, case.name
        assert fed.rms_error_after_4s_mm < 1.0, case.name
    # On the circle the feed-forward removes the outward bias of the lag (≈ v²τ/(k_n R)).
    circle_plain = trajectory_metrics(trajectory_runs["circle-outside", False])
    circle_fed = trajectory_metrics(trajectory_runs["circle-outside", True])
    assert circle_plain.mean_error_after_4s_mm is not None
    assert circle_fed.mean_error_after_4s_mm is not None
    assert circle_plain.mean_error_after_4s_mm > 2.0
    assert abs(circle_fed.mean_error_after_4s_mm) < 0.5


@pytest.mark.slow
def test_a_run_is_reproducible_for_a_seed_and_differs_across_seeds() -> None:
    case = CASES["line-above"]
    first = run_case(case, RunConfig(duration_s=1.0, seed=5))
    again = run_case(case, RunConfig(duration_s=1.0, seed=5))
    other = run_case(case, RunConfig(duration_s=1.0, seed=6))
    assert np.array_equal(first.columns["mcf_raw_n"], again.columns["mcf_raw_n"])
    assert np.array_equal(first.pedal_mm, again.pedal_mm)
    assert not np.array_equal(first.columns["mcf_raw_n"], other.columns["mcf_raw_n"])


@pytest.mark.slow
@pytest.mark.parametrize("period_s", [0.005, 0.01])
def test_the_line_converges_at_the_slower_periods(period_s: float) -> None:
    run = run_case(CASES["line-above"], RunConfig(duration_s=3.0, period_s=period_s))
    assert run.final_state == "stopped"
    assert float(np.median(np.diff(run.t_s))) == pytest.approx(period_s)
    assert trajectory_metrics(run).time_to_10pct_s == pytest.approx(2.35, rel=0.3)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["motomed-cw", "cpm-backward"])
def test_the_actual_speed_follows_the_eq20_map(name: str) -> None:
    run = run_case(CASES[name], RunConfig(duration_s=6.0))
    metrics = force_velocity_metrics(run)
    assert run.final_state == "stopped"
    # The actuators follow through a 50 ms first-order lag: the best pure delay is shorter.
    assert 0.02 <= metrics.map_lag_s <= 0.08
    assert metrics.map_correlation > 0.95
    assert metrics.map_rms_deviation_mm_s < 8.0
    assert metrics.map_fraction > 0.8
    assert metrics.direction_agreement > 0.99
    assert metrics.mean_actual_speed_mm_s > 50.0
    # The patient pushes and pulls: the force changes sign, the desired speed never does.
    assert metrics.peak_push_n > 15.0 and metrics.peak_pull_n < -15.0
    desired, _ = tangential_speeds(run)
    assert np.all(desired >= 0.0)
    if run.case.mode == "motomed":
        assert metrics.desired_map_max_deviation_mm_s < 1e-9


def test_force_velocity_cases_start_on_the_path() -> None:
    for case in FORCE_VELOCITY_CASES:
        trajectory = DEFAULT_CIRCLE if case.mode == "motomed" else DEFAULT_LINE
        assert trajectory.distance_mm(case.start_mm) < 1e-9
    directions = {c.name: c.direction for c in FORCE_VELOCITY_CASES if c.mode == "motomed"}
    assert directions == {"motomed-cw": "cw", "motomed-ccw": "ccw"}


def test_a_custom_case_has_no_paper_reference() -> None:
    case: ExperimentCase = custom_case((0.0, -670.0, 600.0), "motomed", "cw")
    assert case.paper_time_s is None and case.criterion is None and case.direction == "cw"


@pytest.mark.slow
def test_the_paper_literal_values_are_too_slow_for_the_cadence() -> None:
    """With k_l = 0.75 mm/(N·s) and V_lm = 7 mm/s as printed, 8 cycles/min (≈ 84 mm/s) needs
    ≈ 1350 N: the patient strains past the spasm threshold and the supervisor pauses the
    session; held, the patient relaxes, so the pause ends, but it strains again after each."""
    config = RunConfig(duration_s=6.0, params=PRESETS["paper-literal"])
    run = run_case(CASES["motomed-cw"], config)
    assert run.finished
    assert run.safety_events.count("spasm") >= 2  # the first pause ended, the strain came back
    assert run.end_reason in ("program complete", "safe stop: spasm_limit")
    assert run.final_state == "stopped"
    metrics = force_velocity_metrics(run)
    assert metrics.peak_push_n > 120.0
    assert metrics.max_desired_speed_mm_s < 30.0
