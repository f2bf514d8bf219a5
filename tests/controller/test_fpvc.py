from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Literal

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from controller.fpvc import (
    DEFAULT_PARAMS,
    PAPER_LITERAL_PARAMS,
    PRESETS,
    CPMShuttle,
    DesiredVelocity,
    FPVCParams,
    PlannedVelocity,
    PlannerError,
    desired_velocity,
    feedforward_velocity,
    linear_threshold_n,
    next_cpm_heading,
    normal_velocity,
    passive_velocity,
    plan_passive_velocity,
    plan_velocity,
    tangential_speed,
)
from controller.kinematics import Vec3
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle, Trajectory, TrajectoryError

CENTER: Vec3 = (0.0, -670.0, 470.0)
RADIUS_MM = 100.0
P0: Vec3 = (0.0, -810.0, 290.0)
LINE_LENGTH_MM = 250.0
PERIOD_S = 0.002


CIRCLE = DEFAULT_CIRCLE
LINE = DEFAULT_LINE


def _add(a: Vec3, b: Vec3, k: float = 1.0) -> Vec3:
    return (a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2])


def _norm(a: Vec3) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _on_line(along_mm: float, offset_mm: float = 0.0) -> Vec3:
    """A point ``along_mm`` along d from P0, ``offset_mm`` below the line (signed error > 0)."""
    d = LINE.direction
    below: Vec3 = (0.0, d[2], -d[1])
    return _add(_add(P0, d, along_mm), below, offset_mm)


def _force_for_speed(speed_mm_s: float, params: FPVCParams) -> float:
    """The |MCF| (N) that Eq. 20 maps to ``speed_mm_s``."""
    k_l, v_lm = params.k_l_mm_per_n_s, params.v_lm_mm_s
    if speed_mm_s <= v_lm:
        return params.f_i_n + speed_mm_s / k_l
    return params.f_i_n + speed_mm_s * speed_mm_s / (k_l * v_lm)


# --- Eq. 20 ---------------------------------------------------------------------------------


def test_linear_threshold() -> None:
    assert linear_threshold_n(DEFAULT_PARAMS) == pytest.approx(10.0 + 70.0 / 7.5)
    assert linear_threshold_n(PAPER_LITERAL_PARAMS) == pytest.approx(10.0 + 7.0 / 0.75)


@pytest.mark.parametrize("mcf_n", [0.0, 5.0, -5.0, 10.0, -10.0])
def test_no_speed_at_or_below_the_initial_threshold(mcf_n: float) -> None:
    assert tangential_speed(mcf_n, DEFAULT_PARAMS) == 0.0


def test_hand_computed_speeds() -> None:
    # Linear: 7.5·(15 − 10) = 37.5; parabola: √(7.5·70·(40 − 10)) = √15750.
    assert tangential_speed(15.0, DEFAULT_PARAMS) == pytest.approx(37.5)
    assert tangential_speed(-15.0, DEFAULT_PARAMS) == pytest.approx(37.5)
    assert tangential_speed(40.0, DEFAULT_PARAMS) == pytest.approx(math.sqrt(15750.0))
    # The paper's printed values give only √(0.75·7·64) ≈ 18.3 mm/s at its 74 N peak.
    assert tangential_speed(74.0, PAPER_LITERAL_PARAMS) == pytest.approx(math.sqrt(0.75 * 7 * 64))


@pytest.mark.parametrize("params", [DEFAULT_PARAMS, PAPER_LITERAL_PARAMS])
def test_continuous_at_the_linear_threshold_with_half_slope(params: FPVCParams) -> None:
    f_b = linear_threshold_n(params)
    h = 1e-6
    below, at, above = (tangential_speed(f, params) for f in (f_b - h, f_b, f_b + h))
    assert at == pytest.approx(params.v_lm_mm_s, rel=1e-12)
    assert below == pytest.approx(at, abs=1e-4)
    assert above == pytest.approx(at, abs=1e-4)
    assert (at - below) / h == pytest.approx(params.k_l_mm_per_n_s, rel=1e-4)
    assert (above - at) / h == pytest.approx(params.k_l_mm_per_n_s / 2.0, rel=1e-4)


def test_speed_is_capped() -> None:
    params = FPVCParams(v_max_mm_s=100.0)
    assert tangential_speed(250.0, params) == 100.0
    assert tangential_speed(-250.0, params) == 100.0
    assert tangential_speed(20.0, params) < 100.0


@given(
    a=st.floats(min_value=-300.0, max_value=300.0),
    b=st.floats(min_value=-300.0, max_value=300.0),
)
def test_speed_is_monotone_in_magnitude_and_bounded(a: float, b: float) -> None:
    lo, hi = sorted((abs(a), abs(b)))
    v_lo, v_hi = tangential_speed(lo, DEFAULT_PARAMS), tangential_speed(-hi, DEFAULT_PARAMS)
    assert 0.0 <= v_lo <= v_hi <= DEFAULT_PARAMS.v_max_mm_s


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_force_raises(bad: float) -> None:
    with pytest.raises(PlannerError, match="mcf_n"):
        tangential_speed(bad, DEFAULT_PARAMS)
    with pytest.raises(PlannerError, match="mcf_n"):
        desired_velocity((0.0, -670.0, 570.0), bad, CIRCLE, DEFAULT_PARAMS, "ccw")


# --- parameters -----------------------------------------------------------------------------


def test_defaults_and_presets() -> None:
    assert DEFAULT_PARAMS.f_i_n == 10.0
    assert DEFAULT_PARAMS.k_l_mm_per_n_s == 7.5
    assert DEFAULT_PARAMS.v_lm_mm_s == 70.0
    assert DEFAULT_PARAMS.k_n_per_s == 1.0
    assert DEFAULT_PARAMS.feedforward is False
    assert (PAPER_LITERAL_PARAMS.k_l_mm_per_n_s, PAPER_LITERAL_PARAMS.v_lm_mm_s) == (0.75, 7.0)
    assert PRESETS == {"default": DEFAULT_PARAMS, "paper-literal": PAPER_LITERAL_PARAMS}


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("k_l_mm_per_n_s", -1.0, "greater than 0"),
        ("k_l_mm_per_n_s", 0.0, "greater than 0"),
        ("f_i_n", -0.1, "greater than or equal to 0"),
        ("k_n_per_s", 20.0, "less than or equal to 10"),
        ("v_lm_mm_s", math.nan, "finite number"),
        ("v_max_mm_s", math.inf, "finite number"),
        ("actuator_lag_s", 0.5, "less than or equal to 0.2"),
        ("end_approach_s", -1.0, "greater than or equal to 0"),
    ],
)
def test_impossible_values_are_rejected_naming_the_field(
    field: str, value: float, message: str
) -> None:
    with pytest.raises(ValidationError) as info:
        FPVCParams.model_validate({field: value})
    errors = info.value.errors()
    assert [e["loc"] for e in errors] == [(field,)]
    assert message in errors[0]["msg"]


def test_params_are_frozen_and_forbid_extra_fields() -> None:
    with pytest.raises(ValidationError):
        DEFAULT_PARAMS.k_n_per_s = 2.0  # type: ignore[misc]
    with pytest.raises(ValidationError, match="k_x"):
        FPVCParams.model_validate({"k_x": 1.0})


def test_every_field_documents_its_unit() -> None:
    for name, info in FPVCParams.model_fields.items():
        assert info.description, name
        if not isinstance(info.default, bool):
            assert any(u in info.description for u in ("N", "mm/s", "1/s", ", s")), name


# --- normal velocity ------------------------------------------------------------------------


def test_normal_velocity_points_to_the_closest_point_with_magnitude_k_n_d() -> None:
    params = FPVCParams(k_n_per_s=2.0)
    assert normal_velocity((0.0, -670.0, 620.0), CIRCLE, params) == pytest.approx((0, 0, -100))
    assert normal_velocity((0.0, -670.0, 520.0), CIRCLE, params) == pytest.approx((0, 0, 100))
    start = (0.0, -720.0, 215.0)
    v_n = normal_velocity(start, LINE, params)
    assert _norm(v_n) == pytest.approx(2.0 * LINE.signed_error(start))
    assert _dot(v_n, LINE.direction) == pytest.approx(0.0, abs=1e-9)
    assert _add(start, v_n, 0.5) == pytest.approx(LINE.closest_point(start))


# --- MOTomed (circle) -----------------------------------------------------------------------

TOP: Vec3 = (0.0, -670.0, 570.0)  # on the circle; +tangent (counter-clockwise) there is −Y


@pytest.mark.parametrize("mcf_n", [40.0, -40.0])
def test_circle_follows_the_session_direction_whatever_the_force_sign(mcf_n: float) -> None:
    speed = tangential_speed(mcf_n, DEFAULT_PARAMS)
    ccw = desired_velocity(TOP, mcf_n, CIRCLE, DEFAULT_PARAMS, "ccw")
    cw = desired_velocity(TOP, mcf_n, CIRCLE, DEFAULT_PARAMS, "cw")
    assert ccw.v_t_mm_s == pytest.approx(speed)
    assert cw.v_t_mm_s == pytest.approx(-speed)
    assert ccw.tangential_mm_s == pytest.approx((0.0, -speed, 0.0))
    assert cw.tangential_mm_s == pytest.approx((0.0, speed, 0.0))
    assert ccw.v_n_mm_s == pytest.approx(0.0, abs=1e-9)


def test_circle_velocity_combines_normal_and_tangential() -> None:
    start = (0.0, -670.0, 620.0)  # +50 mm outside
    dv = desired_velocity(start, 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")
    assert dv.normal_mm_s == pytest.approx((0.0, 0.0, -50.0))
    assert dv.v_n_mm_s == pytest.approx(50.0)
    assert dv.total_mm_s == pytest.approx(_add(dv.normal_mm_s, dv.tangential_mm_s))
    assert dv.feedforward_mm_s == (0.0, 0.0, 0.0)
    assert dv.cap_scale == 1.0
    assert dv.jacobian_point_mm == start


def test_bad_direction_raises() -> None:
    with pytest.raises(PlannerError, match="direction"):
        desired_velocity(TOP, 30.0, CIRCLE, DEFAULT_PARAMS, "up")  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [(math.nan, -670.0, 570.0), (0.0, math.inf, 570.0)])
def test_non_finite_point_raises(bad: Vec3) -> None:
    with pytest.raises(PlannerError, match="point"):
        desired_velocity(bad, 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")
    with pytest.raises(PlannerError, match="point"):
        passive_velocity(bad, CIRCLE, 50.0, "ccw", DEFAULT_PARAMS)


def test_result_is_immutable() -> None:
    dv = desired_velocity(TOP, 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")
    with pytest.raises(dataclasses.FrozenInstanceError):
        dv.v_t_mm_s = 0.0  # type: ignore[misc]


# --- CPM (line) -----------------------------------------------------------------------------


def test_line_direction_follows_the_force_sign() -> None:
    p = _on_line(100.0, offset_mm=20.0)
    push = desired_velocity(p, 30.0, LINE, DEFAULT_PARAMS, "ccw")
    pull = desired_velocity(p, -30.0, LINE, DEFAULT_PARAMS, "cw")
    speed = tangential_speed(30.0, DEFAULT_PARAMS)
    assert push.v_t_mm_s == pytest.approx(speed)
    assert pull.v_t_mm_s == pytest.approx(-speed)
    assert _dot(push.tangential_mm_s, LINE.direction) == pytest.approx(speed)
    assert push.v_n_mm_s == pytest.approx(20.0)
    assert push.normal_mm_s == pytest.approx(pull.normal_mm_s)


@pytest.mark.parametrize(
    ("along_mm", "mcf_n", "moves"),
    [
        (LINE_LENGTH_MM, 30.0, False),  # at the far end, pushing further: stop
        (LINE_LENGTH_MM + 3.0, 30.0, False),  # past it: stop
        (LINE_LENGTH_MM + 3.0, -30.0, True),  # back inside: allowed
        (0.0, -30.0, False),  # at the start, pulling further back: stop
        (-3.0, -30.0, False),
        (-3.0, 30.0, True),
    ],
)
def test_line_stops_at_the_segment_ends(along_mm: float, mcf_n: float, moves: bool) -> None:
    dv = desired_velocity(_on_line(along_mm, 5.0), mcf_n, LINE, DEFAULT_PARAMS, "ccw")
    assert (dv.v_t_mm_s != 0.0) is moves
    assert dv.v_n_mm_s == pytest.approx(5.0)  # the normal pull stays on


def test_line_brakes_near_an_end() -> None:
    speed = tangential_speed(40.0, DEFAULT_PARAMS)
    near_end = _on_line(LINE_LENGTH_MM - 2.0)
    dv = desired_velocity(near_end, 40.0, LINE, DEFAULT_PARAMS, "ccw")
    assert dv.v_t_mm_s == pytest.approx(2.0 / DEFAULT_PARAMS.end_approach_s)
    away = desired_velocity(near_end, -40.0, LINE, DEFAULT_PARAMS, "ccw")
    assert away.v_t_mm_s == pytest.approx(-speed)
    hard = desired_velocity(near_end, 40.0, LINE, FPVCParams(end_approach_s=0.0), "ccw")
    assert hard.v_t_mm_s == pytest.approx(speed)


def test_active_cpm_never_leaves_the_segment() -> None:
    """Ideal tracking (ṗ = V_d, 2 ms Euler steps): a steady push stops at the far end."""
    p = _on_line(200.0, 10.0)
    for _ in range(2000):
        p = _add(p, desired_velocity(p, 60.0, LINE, DEFAULT_PARAMS, "ccw").total_mm_s, PERIOD_S)
    assert LINE.along_mm(p) == pytest.approx(LINE_LENGTH_MM, abs=0.1)
    assert LINE.along_mm(p) <= LINE_LENGTH_MM + 1e-9


# --- speed cap ------------------------------------------------------------------------------


def test_total_speed_is_capped_keeping_the_direction() -> None:
    params = FPVCParams(k_n_per_s=5.0, v_max_mm_s=120.0)
    start = (0.0, -670.0, 620.0)  # 50 mm out: V_n = 250 mm/s before the cap
    uncapped = FPVCParams(k_n_per_s=5.0, v_max_mm_s=300.0)
    dv = desired_velocity(start, 30.0, CIRCLE, params, "ccw")
    ref = desired_velocity(start, 30.0, CIRCLE, uncapped, "ccw")
    assert _norm(dv.total_mm_s) == pytest.approx(120.0)
    assert dv.cap_scale == pytest.approx(120.0 / _norm(ref.total_mm_s))
    for a, b in zip(dv.total_mm_s, ref.total_mm_s, strict=True):
        assert a == pytest.approx(dv.cap_scale * b)
    assert dv.total_mm_s == pytest.approx(_add(dv.normal_mm_s, dv.tangential_mm_s))
    assert dv.v_n_mm_s == pytest.approx(dv.cap_scale * 250.0)
    assert dv.v_t_mm_s == pytest.approx(dv.cap_scale * tangential_speed(30.0, params))


points_near_circle = st.tuples(
    st.floats(min_value=-20.0, max_value=20.0),
    st.floats(min_value=-900.0, max_value=-440.0),
    st.floats(min_value=240.0, max_value=700.0),
).filter(lambda p: math.hypot(p[1] - CENTER[1], p[2] - CENTER[2]) > 5.0)


@given(
    point=points_near_circle,
    mcf_n=st.floats(min_value=-300.0, max_value=300.0),
    k_n=st.floats(min_value=0.1, max_value=10.0),
    feedforward=st.booleans(),
    direction=st.sampled_from(["ccw", "cw"]),
)
def test_planner_output_is_finite_bounded_and_consistent(
    point: Vec3, mcf_n: float, k_n: float, feedforward: bool, direction: Literal["ccw", "cw"]
) -> None:
    params = FPVCParams(k_n_per_s=k_n, feedforward=feedforward)
    for trajectory in (CIRCLE, LINE):
        dv = desired_velocity(point, mcf_n, trajectory, params, direction)
        assert all(math.isfinite(c) for c in dv.total_mm_s)
        assert _norm(dv.total_mm_s) <= params.v_max_mm_s * (1 + 1e-12)
        assert abs(dv.v_t_mm_s) <= params.v_max_mm_s
        assert dv.v_n_mm_s >= 0.0
        total = _add(_add(dv.normal_mm_s, dv.tangential_mm_s), dv.feedforward_mm_s)
        assert dv.total_mm_s == pytest.approx(total, abs=1e-9)
        assert _dot(dv.normal_mm_s, trajectory.tangent(point)) == pytest.approx(0.0, abs=1e-6)


# --- passive motion -------------------------------------------------------------------------


def test_passive_circle_moves_at_the_set_speed() -> None:
    dv = passive_velocity(TOP, CIRCLE, 60.0, "ccw", DEFAULT_PARAMS)
    assert dv.v_t_mm_s == pytest.approx(60.0)
    assert dv.tangential_mm_s == pytest.approx((0.0, -60.0, 0.0))
    assert passive_velocity(TOP, CIRCLE, 60.0, "cw", DEFAULT_PARAMS).v_t_mm_s == pytest.approx(-60)
    outside = passive_velocity((0.0, -670.0, 600.0), CIRCLE, 60.0, "ccw", DEFAULT_PARAMS)
    assert outside.normal_mm_s == pytest.approx((0.0, 0.0, -30.0))
    assert passive_velocity(TOP, CIRCLE, 500.0, "ccw", DEFAULT_PARAMS).v_t_mm_s == 150.0


def test_passive_line_uses_the_heading_and_stops_at_the_ends() -> None:
    mid = _on_line(100.0)
    assert passive_velocity(mid, LINE, 50.0, "ccw", DEFAULT_PARAMS, cpm_heading=1).v_t_mm_s == 50
    assert passive_velocity(mid, LINE, 50.0, "ccw", DEFAULT_PARAMS, cpm_heading=-1).v_t_mm_s == -50
    end = _on_line(LINE_LENGTH_MM)
    assert passive_velocity(end, LINE, 50.0, "ccw", DEFAULT_PARAMS, cpm_heading=1).v_t_mm_s == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"speed_mm_s": -1.0}, "speed_mm_s"),
        ({"speed_mm_s": math.nan}, "speed_mm_s"),
        ({"cpm_heading": 0}, "cpm_heading"),
        ({"cpm_heading": 2}, "cpm_heading"),
    ],
)
def test_passive_rejects_bad_input(kwargs: dict[str, float], match: str) -> None:
    args: dict[str, float] = {"speed_mm_s": 50.0, "cpm_heading": 1}
    args.update(kwargs)
    with pytest.raises(PlannerError, match=match):
        passive_velocity(
            _on_line(100.0),
            LINE,
            args["speed_mm_s"],
            "ccw",
            DEFAULT_PARAMS,
            cpm_heading=int(args["cpm_heading"]),
        )


def test_next_cpm_heading() -> None:
    assert next_cpm_heading(100.0, 250.0, 1, 1.0) == 1
    assert next_cpm_heading(249.0, 250.0, 1, 1.0) == -1
    assert next_cpm_heading(249.0, 250.0, -1, 1.0) == -1
    assert next_cpm_heading(1.0, 250.0, -1, 1.0) == 1
    assert next_cpm_heading(1.0, 250.0, 1, 1.0) == 1


def test_shuttle_goes_back_and_forth_inside_the_segment() -> None:
    shuttle = CPMShuttle(LINE.length_mm)
    p = _on_line(30.0, offset_mm=15.0)
    headings: list[int] = []
    alongs: list[float] = []
    for _ in range(int(20.0 / PERIOD_S)):
        heading = shuttle.update(LINE.along_mm(p))
        dv = passive_velocity(p, LINE, 80.0, "ccw", DEFAULT_PARAMS, cpm_heading=heading)
        p = _add(p, dv.total_mm_s, PERIOD_S)
        headings.append(heading)
        alongs.append(LINE.along_mm(p))
    reversals = sum(1 for a, b in itertools.pairwise(headings) if a != b)
    # 20 s at 80 mm/s with braking into each end: about 5 passes of 250 mm.
    assert 4 <= reversals <= 7
    assert min(alongs) >= 0.0
    assert max(alongs) <= LINE.length_mm
    assert abs(LINE.signed_error(p)) < 0.01


def test_shuttle_rejects_bad_settings() -> None:
    with pytest.raises(PlannerError, match="length_mm"):
        CPMShuttle(0.0)
    with pytest.raises(PlannerError, match="tolerance_mm"):
        CPMShuttle(10.0, tolerance_mm=6.0)
    with pytest.raises(PlannerError, match="heading"):
        CPMShuttle(10.0, heading=0)
    with pytest.raises(PlannerError, match="along_mm"):
        CPMShuttle(10.0).update(math.nan)


# --- feed-forward: the pure terms -----------------------------------------------------------

FF_ONLY_CURVATURE = FPVCParams(feedforward=True, actuator_lag_s=0.05, feedforward_normal=False)
FF_FULL = FPVCParams(feedforward=True, actuator_lag_s=0.05)


@pytest.mark.parametrize("v_t", [84.0, -84.0, 30.0])
@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 200.0])
def test_curvature_term_points_to_the_centre_with_v2_tau_over_r(
    v_t: float, angle_deg: float
) -> None:
    a = math.radians(angle_deg)
    on_circle = (0.0, CENTER[1] + RADIUS_MM * math.cos(a), CENTER[2] + RADIUS_MM * math.sin(a))
    ff = feedforward_velocity(on_circle, CIRCLE, v_t, (0.0, 0.0, 0.0), FF_ONLY_CURVATURE)
    expected = v_t * v_t * 0.05 / RADIUS_MM
    assert _norm(ff) == pytest.approx(expected, rel=1e-4)
    to_centre = (0.0, -math.cos(a), -math.sin(a))
    assert _dot(ff, to_centre) == pytest.approx(expected, rel=1e-4)


def test_curvature_term_off_the_path_uses_the_pedals_own_radius() -> None:
    outside = (0.0, -670.0, 620.0)  # ρ = 150 mm
    ff = feedforward_velocity(outside, CIRCLE, 84.0, (0.0, 0.0, 0.0), FF_ONLY_CURVATURE)
    assert ff == pytest.approx((0.0, 0.0, -(84.0**2) * 0.05 / 150.0), rel=1e-4)


def test_normal_lead_term() -> None:
    outside = (0.0, -670.0, 620.0)  # e = +50 mm, ρ = 150 mm, +tangent = −Y
    v_n = normal_velocity(outside, CIRCLE, FF_FULL)
    ff = feedforward_velocity(outside, CIRCLE, 84.0, v_n, FF_FULL)
    curvature = -(84.0**2) * 0.05 / 150.0
    # τ·k_n·(−e/ρ·V_t − V_n): −0.05·(50/150)·84 along +tangent (−Y), −0.05·V_n along Z.
    expected = (0.0, 0.05 * (50.0 / 150.0) * 84.0, curvature - 0.05 * v_n[2])
    assert ff == pytest.approx(expected, rel=1e-4)


def test_line_feedforward_is_only_the_normal_lead() -> None:
    p = _on_line(100.0, offset_mm=30.0)
    v_n = normal_velocity(p, LINE, FF_FULL)
    assert feedforward_velocity(p, LINE, 84.0, v_n, FF_ONLY_CURVATURE) == (0.0, 0.0, 0.0)
    ff = feedforward_velocity(p, LINE, 84.0, v_n, FF_FULL)
    assert ff == pytest.approx(tuple(-0.05 * c for c in v_n))


def test_feedforward_enters_the_planner_only_when_on() -> None:
    start = (0.0, -670.0, 620.0)
    off = desired_velocity(start, 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")
    on = desired_velocity(start, 30.0, CIRCLE, FPVCParams(feedforward=True), "ccw")
    assert off.feedforward_mm_s == (0.0, 0.0, 0.0)
    assert _norm(on.feedforward_mm_s) > 1.0
    assert on.total_mm_s == pytest.approx(_add(off.total_mm_s, on.feedforward_mm_s))
    lag_s = FPVCParams().actuator_lag_s
    assert on.jacobian_point_mm == pytest.approx(_add(start, on.total_mm_s, lag_s))


# --- feed-forward: closed loop through a lag ------------------------------------------------


def _run_lagged(
    trajectory: Trajectory,
    start: Vec3,
    mcf_n: float,
    params: FPVCParams,
    duration_s: float,
) -> list[float]:
    """Pedal velocity following the command through an exact first-order lag, zero-order hold.

    Returns the signed error at every tick.
    """
    lag_s = 0.05
    a = math.exp(-PERIOD_S / lag_s)
    b = lag_s * (1.0 - a)
    p, v = start, (0.0, 0.0, 0.0)
    errors = []
    for _ in range(round(duration_s / PERIOD_S)):
        errors.append(trajectory.signed_error(p))
        u = desired_velocity(p, mcf_n, trajectory, params, "ccw").total_mm_s
        p = (
            p[0] + u[0] * PERIOD_S + (v[0] - u[0]) * b,
            p[1] + u[1] * PERIOD_S + (v[1] - u[1]) * b,
            p[2] + u[2] * PERIOD_S + (v[2] - u[2]) * b,
        )
        v = (u[0] + (v[0] - u[0]) * a, u[1] + (v[1] - u[1]) * a, u[2] + (v[2] - u[2]) * a)
    return errors


def test_lag_leaves_an_outward_offset_that_feedforward_removes() -> None:
    speed = 84.0
    mcf_n = _force_for_speed(speed, DEFAULT_PARAMS)
    predicted_mm = speed**2 * (0.05 + PERIOD_S / 2) / (DEFAULT_PARAMS.k_n_per_s * RADIUS_MM)
    without = _run_lagged(CIRCLE, TOP, mcf_n, DEFAULT_PARAMS, 8.0)
    with_ff = _run_lagged(CIRCLE, TOP, mcf_n, FPVCParams(feedforward=True), 8.0)
    steady_without = sum(without[-1000:]) / 1000
    steady_with = sum(with_ff[-1000:]) / 1000
    assert steady_without == pytest.approx(predicted_mm, rel=0.1)
    assert abs(steady_with) < 0.05 * predicted_mm


def test_normal_lead_restores_the_designed_convergence_rate() -> None:
    """With the lead the realised approach decays at k_n, as designed; without it, faster.

    Without: the lagged loop τ·s² + s + k_n has its slow pole at ≈ −k_n·(1 + k_n·τ). With: the
    error decays as e^(−k_n (t − τ)), the τ being the velocity the pedal lacks when it starts
    from rest, so 10 % of the initial error is reached at ln 10 / k_n + τ.
    """
    start = _on_line(20.0, offset_mm=89.49)
    lead_s = 0.05 + PERIOD_S / 2
    rates = []
    for params in (FPVCParams(feedforward=True, actuator_lag_s=lead_s), DEFAULT_PARAMS):
        errors = _run_lagged(LINE, start, 40.0, params, 3.0)
        rates.append(math.log(errors[500] / errors[1250]) / (750 * PERIOD_S))
        if params.feedforward:
            k_10 = next(k for k, e in enumerate(errors) if e <= 0.1 * errors[0])
            assert k_10 * PERIOD_S == pytest.approx(math.log(10.0) + lead_s, abs=0.01)
    with_lead, without = rates
    assert with_lead == pytest.approx(DEFAULT_PARAMS.k_n_per_s, rel=0.005)
    assert without == pytest.approx(1.0 + lead_s, rel=0.01)


def test_hand_built_desired_velocity_defaults() -> None:
    dv = DesiredVelocity((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0)
    assert dv.feedforward_mm_s == (0.0, 0.0, 0.0)
    assert dv.cap_scale == 1.0
    assert dv.jacobian_point_mm is None


def test_curvature_term_on_a_tilted_circle() -> None:
    """The finite-difference curvature needs nothing but the Trajectory protocol."""
    tilted = Circle(center=(10.0, -650.0, 450.0), radius_mm=80.0, normal=(1.0, 1.0, 0.5))
    for phase in (0.0, 0.3, 0.77):
        p = tilted.point_at(phase)
        ff = feedforward_velocity(p, tilted, 60.0, (0.0, 0.0, 0.0), FF_ONLY_CURVATURE)
        offset = _add(tilted.center, p, -1.0)
        assert _dot(ff, offset) / _norm(offset) == pytest.approx(60.0**2 * 0.05 / 80.0, rel=1e-5)
        assert _norm(ff) == pytest.approx(60.0**2 * 0.05 / 80.0, rel=1e-5)


@pytest.mark.parametrize("trajectory", [CIRCLE, LINE])
def test_passing_the_located_point_changes_nothing(trajectory: Trajectory) -> None:
    p = (3.0, -700.0, 600.0)
    params = FPVCParams(feedforward=True)
    located = trajectory.locate(p)
    assert desired_velocity(p, 35.0, trajectory, params, "cw", located=located) == (
        desired_velocity(p, 35.0, trajectory, params, "cw")
    )
    assert passive_velocity(p, trajectory, 40.0, "cw", params, located=located) == (
        passive_velocity(p, trajectory, 40.0, "cw", params)
    )


def test_point_on_the_circle_axis_is_a_trajectory_error() -> None:
    with pytest.raises(TrajectoryError, match="axis"):
        desired_velocity(CENTER, 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")


def test_no_negative_zero_speed() -> None:
    for trajectory in (CIRCLE, LINE):
        dv = desired_velocity(TOP, -5.0, trajectory, DEFAULT_PARAMS, "cw")
        assert math.copysign(1.0, dv.v_t_mm_s) == 1.0


# --- the loop's tuple form (PlannedVelocity) -----------------------------------------------------


@given(
    st.sampled_from(["circle", "line"]),
    st.tuples(*(st.floats(-150.0, 150.0) for _ in range(3))),
    st.floats(-200.0, 200.0),
    st.sampled_from(
        [
            DEFAULT_PARAMS,
            PAPER_LITERAL_PARAMS,
            DEFAULT_PARAMS.model_copy(update={"feedforward": True}),
            DEFAULT_PARAMS.model_copy(update={"v_max_mm_s": 20.0}),
        ]
    ),
    st.sampled_from(["ccw", "cw"]),
)
def test_plan_velocity_is_desired_velocity_as_a_tuple(
    kind: str, offset: Vec3, mcf_n: float, params: FPVCParams, direction: Literal["ccw", "cw"]
) -> None:
    trajectory: Trajectory = CIRCLE if kind == "circle" else LINE
    base = trajectory.point_at(0.3)
    point = (base[0] + offset[0], base[1] + offset[1], base[2] + offset[2])
    try:
        located = trajectory.locate(point)
    except TrajectoryError:
        return
    full = desired_velocity(point, mcf_n, trajectory, params, direction, located=located)
    plan = plan_velocity(point, mcf_n, trajectory, params, direction, located=located)
    assert plan == (
        full.total_mm_s, full.tangential_mm_s, full.v_n_mm_s, full.v_t_mm_s,
        full.jacobian_point_mm,
    )  # fmt: skip
    if not params.feedforward:
        # Equal, not necessarily the same object: the compiled core re-boxes tuples of floats.
        assert plan.jacobian_point_mm == point
    passive = passive_velocity(point, trajectory, 60.0, direction, params, located=located)
    planned = plan_passive_velocity(point, trajectory, 60.0, direction, params, located=located)
    assert planned == (
        passive.total_mm_s, passive.tangential_mm_s, passive.v_n_mm_s, passive.v_t_mm_s,
        passive.jacobian_point_mm,
    )  # fmt: skip
    assert isinstance(planned, PlannedVelocity)


def test_plan_velocity_refuses_what_desired_velocity_refuses() -> None:
    with pytest.raises(PlannerError, match="point"):
        plan_velocity((math.nan, 0.0, 0.0), 30.0, CIRCLE, DEFAULT_PARAMS, "ccw")
    with pytest.raises(PlannerError, match="mcf_n"):
        plan_velocity(TOP, math.inf, CIRCLE, DEFAULT_PARAMS, "ccw")
    with pytest.raises(PlannerError, match="direction"):
        plan_velocity(TOP, 30.0, CIRCLE, DEFAULT_PARAMS, "up")  # type: ignore[arg-type]
    with pytest.raises(PlannerError, match="speed_mm_s"):
        plan_passive_velocity(TOP, CIRCLE, -1.0, "ccw", DEFAULT_PARAMS)
