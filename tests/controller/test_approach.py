"""The approach's geometry, speed profile, reachability check and control law
(controller/approach.py), with property tests and against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.approach import (
    ACCEL_MM_S2,
    GAIN_PER_S,
    REACHED_MM,
    SETTLE_S,
    ApproachError,
    ApproachPlan,
    ApproachTracker,
    SpeedProfile,
    plan_approach,
    start_point,
)
from controller.device import load_default_device
from controller.kinematics import Vec3, condition_number, inverse
from controller.session import SessionLimitError, SessionSpec
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

DEVICE = load_default_device()
GEOMETRY = DEVICE.geometry
MARGIN = DEVICE.limits.stroke_margin_mm
LOW = GEOMETRY.stroke_min_mm + MARGIN
HIGH = GEOMETRY.stroke_max_mm - MARGIN

REST_MM: Vec3 = DEFAULT_CIRCLE.point_at(0.0)
"""Where ``helrr controller`` places the simulated pedal at start-up (controller/link/runner.py)."""
SIM_HOME_MM: Vec3 = (0.0, -670.0, 470.0)
"""SimRobot's own home (SimConfig.home_mm): the circle's centre."""
LEAVES_WORKSPACE_MM: Vec3 = (0.0, -860.0, -340.0)
"""A pose inside the strokes (every actuator ≥ 11 mm inside the margin) whose straight way to
either default start leaves actuator 1's stroke and then the workspace."""
LOW_LINE_START_MM: Vec3 = (0.0, -750.0, -390.0)
"""P₀ of a CPM line the robot can run whose straight way from the rest position leaves
actuator 1's stroke (and then the workspace)."""


def runnable(point: Vec3) -> bool:
    """Independently: reachable, well conditioned and inside the strokes less the margin."""
    try:
        lengths = inverse(point, GEOMETRY)
        cond = condition_number(point, GEOMETRY)
    except ValueError:
        return False
    return cond <= GEOMETRY.max_condition and all(LOW <= v <= HIGH for v in lengths)


RUNNABLE_GRID: tuple[Vec3, ...] = tuple(
    p
    for p in (
        (float(x), float(y), float(z))
        for x in range(-150, 151, 50)
        for y in range(-1050, -400, 25)
        for z in range(-300, 900, 25)
    )
    if runnable(p)
)
"""Runnable poses 25 mm apart (50 mm out of the plane): the search space of the properties."""


def _jittered(p: Vec3) -> st.SearchStrategy[Vec3]:
    return st.tuples(*(st.floats(c - 12.5, c + 12.5) for c in p))


workspace_point = st.sampled_from(RUNNABLE_GRID).flatmap(_jittered).filter(runnable)


# --- start point -------------------------------------------------------------------------------


def test_the_start_is_p0_of_the_line_and_the_top_of_the_circle() -> None:
    assert start_point(DEFAULT_LINE) == pytest.approx((0.0, -810.0, 290.0), abs=1e-9)
    assert start_point(DEFAULT_CIRCLE) == pytest.approx((0.0, -670.0, 570.0), abs=1e-9)
    assert DEFAULT_LINE.signed_error(start_point(DEFAULT_LINE)) == pytest.approx(0.0, abs=1e-9)
    assert DEFAULT_CIRCLE.signed_error(start_point(DEFAULT_CIRCLE)) == pytest.approx(
        0.0, abs=1e-9
    )


# --- speed profile -----------------------------------------------------------------------------


@given(
    length=st.floats(0.0, 1500.0),
    speed=st.floats(1.0, 60.0),
    accel=st.floats(5.0, 500.0),
)
@settings(max_examples=200, deadline=None)
def test_the_profile_goes_rest_to_rest_within_its_speed_and_ramp(
    length: float, speed: float, accel: float
) -> None:
    profile = SpeedProfile(length, speed, accel)
    total = profile.duration_s
    t = np.linspace(0.0, total, 2001) if total > 0 else np.zeros(1)
    s, v = np.array([profile.at(float(x)) for x in t]).T
    assert profile.at(0.0) == (0.0, 0.0)
    assert profile.at(total + 1.0) == (length, 0.0)
    assert np.all(np.diff(s) >= -1e-9)  # never backwards
    assert np.all(v <= speed * (1 + 1e-12)) and np.all(v >= 0.0)
    if total > 0:
        dt = t[1] - t[0]
        assert np.max(np.abs(np.diff(v))) <= accel * dt * (1 + 1e-6) + 1e-9
        # The distance is the integral of the speed (trapezoid rule on a fine grid).
        integral = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) * 0.5 * dt)])
        assert np.max(np.abs(integral - s)) <= 1e-3 * max(1.0, length)


def test_the_profile_durations_match_the_closed_forms() -> None:
    # Trapezoid: L/v + v/a; triangle (L < v²/a): 2·√(L/a).
    assert SpeedProfile(300.0, 30.0, 50.0).duration_s == pytest.approx(300 / 30 + 30 / 50)
    assert SpeedProfile(10.0, 30.0, 50.0).duration_s == pytest.approx(2 * math.sqrt(10 / 50))
    assert SpeedProfile(0.0, 30.0, 50.0).duration_s == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0, 0.0])
def test_a_profile_refuses_a_bad_speed(bad: float) -> None:
    with pytest.raises(ApproachError, match="speed_mm_s"):
        SpeedProfile(100.0, bad, ACCEL_MM_S2)


# --- plan and reachability ---------------------------------------------------------------------


@given(start=workspace_point, end=workspace_point, speed=st.floats(1.0, 60.0))
@settings(max_examples=40, deadline=None)
def test_a_plan_is_accepted_exactly_when_every_point_is_runnable(
    start: Vec3, end: Vec3, speed: float
) -> None:
    # Independent check on a grid twice as fine as the planner's own sampling (≤ 2 mm apart).
    n = 2 * max(1, math.ceil(math.dist(start, end) / 2.0))
    points = [
        tuple(a + (b - a) * i / n for a, b in zip(start, end, strict=True)) for i in range(n + 1)
    ]
    try:
        plan = plan_approach(start, end, speed, GEOMETRY, stroke_margin_mm=MARGIN)
    except ApproachError as exc:
        # Refused: the fine grid finds a point the planner names as out of its bounds.
        assert not all(runnable(p) for p in points), str(exc)  # type: ignore[arg-type]
        return
    # Accepted: every point is runnable, up to what 2 mm of travel can change between samples.
    assert plan.length_mm == pytest.approx(math.dist(start, end))
    for p in points:
        lengths = inverse(p, GEOMETRY)  # type: ignore[arg-type]
        assert all(LOW - 1.0 <= v <= HIGH + 1.0 for v in lengths)


@given(start=workspace_point, end=workspace_point, t=st.floats(0.0, 1.0))
@settings(max_examples=100, deadline=None)
def test_the_reference_runs_on_the_segment_from_the_pedal_to_the_start(
    start: Vec3, end: Vec3, t: float
) -> None:
    assume(math.dist(start, end) > 1.0)
    plan = ApproachPlan(start, end, SpeedProfile(math.dist(start, end), 30.0, ACCEL_MM_S2))
    point, velocity = plan.reference(t * plan.duration_s)
    # On the segment: the distances to both ends add up to its length.
    assert math.dist(start, point) + math.dist(point, end) == pytest.approx(
        plan.length_mm, abs=1e-6
    )
    # Moving along it, toward the start of the path.
    speed = math.hypot(*velocity)
    # Below a nanometre per second the direction is rounding noise (t near 0 is denormal).
    if speed > 1e-9:
        cos = sum(v * u for v, u in zip(velocity, plan.unit, strict=True)) / speed
        assert cos == pytest.approx(1.0)
    assert plan.reference(0.0)[0] == pytest.approx(start)
    assert plan.reference(plan.duration_s)[0] == end


def test_an_approach_that_would_leave_the_strokes_is_refused_naming_the_point() -> None:
    assert runnable(LEAVES_WORKSPACE_MM)
    for trajectory in (DEFAULT_LINE, DEFAULT_CIRCLE):
        refusal = r"actuator 1 needs 565\.\d mm, outside 375.0–565.0 mm"
        with pytest.raises(ApproachError, match=refusal):
            plan_approach(
                LEAVES_WORKSPACE_MM, start_point(trajectory), 30.0, GEOMETRY,
                stroke_margin_mm=MARGIN,
            )  # fmt: skip


def test_an_actuator_inside_the_margin_may_move_out_but_not_further_in() -> None:
    # Find a pose with actuator 1 inside the upper margin (reachable, but not runnable).
    inside = None
    for z in np.arange(300.0, -300.0, -1.0):
        p = (0.0, -760.0, float(z))
        lengths = inverse(p, GEOMETRY)
        if HIGH < lengths[0] < GEOMETRY.stroke_max_mm:
            inside = p
            break
    assert inside is not None
    l_inside = inverse(inside, GEOMETRY)[0]
    # Back toward the line's start, actuator 1 shortens out of the margin: allowed.
    plan_approach(inside, start_point(DEFAULT_LINE), 30.0, GEOMETRY, stroke_margin_mm=MARGIN)
    # Further in (lower still): refused.
    deeper = (0.0, -760.0, inside[2] - 15.0)
    assert inverse(deeper, GEOMETRY)[0] > l_inside
    with pytest.raises(ApproachError, match="actuator 1"):
        plan_approach(inside, deeper, 30.0, GEOMETRY, stroke_margin_mm=MARGIN)


@pytest.mark.parametrize("bad", [(math.nan, -700.0, 400.0), (0.0, math.inf, 400.0)])
def test_a_non_finite_pedal_is_refused(bad: Vec3) -> None:
    with pytest.raises(ApproachError, match="pedal position"):
        plan_approach(bad, start_point(DEFAULT_LINE), 30.0, GEOMETRY, stroke_margin_mm=MARGIN)


@pytest.mark.parametrize("mode", ["motomed", "cpm"])
@pytest.mark.parametrize("pedal", [REST_MM, SIM_HOME_MM])
def test_the_default_sessions_plan_their_approach_from_the_rest_positions(
    mode: str, pedal: Vec3
) -> None:
    spec = SessionSpec.model_validate({"session_id": "s", "mode": mode, "duration_s": 600.0})
    plan = spec.plan_approach(DEVICE, pedal)
    assert plan.from_mm == pedal
    assert plan.to_mm == start_point(spec.trajectory.build())
    assert plan.profile.speed_mm_s == 30.0
    # At most 60 mm/s by the session's own bound, within the device's pedal-speed cap.
    assert spec.program.approach_speed_mm_s <= DEVICE.limits.max_pedal_speed_mm_s


def test_a_session_names_the_trajectory_when_its_start_cannot_be_reached() -> None:
    spec = SessionSpec.model_validate(
        {"session_id": "s", "mode": "cpm", "duration_s": 60.0,
         "trajectory": {"kind": "line", "start_mm": LOW_LINE_START_MM}}
    )  # fmt: skip
    spec.validate_for(DEVICE)  # the path itself is in reach
    with pytest.raises(SessionLimitError) as caught:
        spec.plan_approach(DEVICE, REST_MM)
    assert caught.value.field == "trajectory"
    assert "start cannot be reached" in str(caught.value)


@pytest.mark.parametrize("speed", [0.5, 61.0])
def test_the_approach_speed_is_bounded(speed: float) -> None:
    with pytest.raises(ValueError, match="approach_speed_mm_s"):
        SessionSpec.model_validate(
            {"session_id": "s", "mode": "cpm", "duration_s": 60.0,
             "program": {"approach_speed_mm_s": speed}}
        )  # fmt: skip


# --- the control law ---------------------------------------------------------------------------


@given(start=workspace_point, lag=st.tuples(*[st.floats(-20.0, 20.0)] * 3))
@settings(max_examples=25, deadline=None)
def test_the_law_pulls_a_lagging_pedal_back_and_ends_at_the_start(
    start: Vec3, lag: Vec3
) -> None:
    # Integrate an ideal pedal (it moves as commanded) from up to 35 mm off the reference.
    end = start_point(DEFAULT_LINE)
    assume(math.dist(start, end) > 1.0)
    plan = ApproachPlan(start, end, SpeedProfile(math.dist(start, end), 30.0, ACCEL_MM_S2))
    dt = 0.005
    p = tuple(a + b for a, b in zip(start, lag, strict=True))
    worst_after = 0.0
    steps = math.ceil((plan.duration_s + SETTLE_S) / dt)
    for k in range(steps):
        velocity, _, error = plan.velocity(k * dt, p)  # type: ignore[arg-type]
        if k * dt > 3.0 / GAIN_PER_S:  # three time constants after the start
            worst_after = max(worst_after, error)
        p = tuple(x + v * dt for x, v in zip(p, velocity, strict=True))
    # The error decays as e^(−k·t) (35 mm·e^(−3) ≈ 1.7 mm) and keeps falling; 0.1 mm is what
    # the explicit Euler steps add on the ramps (a·dt²-sized per step).
    assert worst_after <= 1.05 * math.dist((0, 0, 0), lag) * math.exp(-3.0) + 0.1
    assert math.dist(p, end) < REACHED_MM / 10


def test_the_law_is_feed_forward_on_the_reference_and_a_pull_off_it() -> None:
    plan = ApproachPlan(REST_MM, start_point(DEFAULT_LINE), SpeedProfile(300.0, 30.0, 50.0))
    ref, ff = plan.reference(5.0)
    velocity, speed, error = plan.velocity(5.0, ref)
    assert velocity == pytest.approx(ff) and speed == pytest.approx(30.0) and error == 0.0
    off = (ref[0] + 3.0, ref[1], ref[2])
    velocity, _, error = plan.velocity(5.0, off)
    assert error == pytest.approx(3.0)
    assert velocity[0] == pytest.approx(ff[0] - GAIN_PER_S * 3.0)


# --- the tracker -------------------------------------------------------------------------------


def test_the_tracker_reaches_the_start_and_replans_after_a_pause() -> None:
    plan = plan_approach(SIM_HOME_MM, start_point(DEFAULT_CIRCLE), 30.0, GEOMETRY,
                         stroke_margin_mm=MARGIN)  # fmt: skip
    tracker = ApproachTracker(plan, 0.002, GEOMETRY, MARGIN)
    p = SIM_HOME_MM
    for k in range(1000):  # 2 s of an ideal pedal
        velocity, _, _ = tracker.follow(k, p)
        p = tuple(x + v * 0.002 for x, v in zip(p, velocity, strict=True))  # type: ignore[assignment]
    assert not tracker.reached(p) and not tracker.overdue()
    # Paused for 500 ticks: the next tick plans afresh from where the pedal stands.
    tracker.follow(1500, p)
    assert tracker.plan.from_mm == p and tracker.plan.to_mm == plan.to_mm
    assert tracker.elapsed_s == pytest.approx(0.002)
    assert tracker.first_plan is plan
    k = 1501
    while not tracker.reached(p):
        velocity, _, _ = tracker.follow(k, p)
        p = tuple(x + v * 0.002 for x, v in zip(p, velocity, strict=True))  # type: ignore[assignment]
        k += 1
        assert k < 10_000
    assert math.dist(p, plan.to_mm) <= REACHED_MM
    assert tracker.running_s == pytest.approx((k - 500) * 0.002)


def test_a_pedal_that_does_not_follow_is_overdue_after_the_settle_time() -> None:
    plan = plan_approach(SIM_HOME_MM, start_point(DEFAULT_CIRCLE), 30.0, GEOMETRY,
                         stroke_margin_mm=MARGIN)  # fmt: skip
    tracker = ApproachTracker(plan, 0.01, GEOMETRY, MARGIN)
    k = 0
    while not tracker.overdue():
        tracker.follow(k, SIM_HOME_MM)  # the pedal never moves
        k += 1
    assert not tracker.reached(SIM_HOME_MM)
    assert tracker.elapsed_s == pytest.approx(plan.duration_s + SETTLE_S, abs=0.011)
    assert tracker.tracking_error_mm(SIM_HOME_MM) == pytest.approx(100.0)
