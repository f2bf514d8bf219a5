"""Reference trajectories and the cycle counter: the paper's start errors, projection
properties, sign and direction conventions, degenerate input, and counting under noise."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from controller.kinematics import Vec3
from controller.trajectory import (
    DEFAULT_CIRCLE,
    DEFAULT_LINE,
    Circle,
    CycleCounter,
    Line,
    Trajectory,
    TrajectoryError,
)

coordinate = st.floats(-1000.0, 1000.0, allow_nan=False)
points = st.tuples(coordinate, coordinate, coordinate)
sagittal_points = st.tuples(st.just(0.0), st.floats(-900.0, -400.0), st.floats(150.0, 700.0))
unit_components = st.floats(-1.0, 1.0, allow_nan=False)


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def norm(a: Vec3) -> float:
    return math.sqrt(dot(a, a))


# --- the paper's starts (§3.1) -------------------------------------------------------------


@pytest.mark.parametrize(
    ("trajectory", "start", "error_mm"),
    [
        (DEFAULT_CIRCLE, (0.0, -670.0, 620.0), 50.00),
        (DEFAULT_CIRCLE, (0.0, -670.0, 520.0), -50.00),
        (DEFAULT_LINE, (0.0, -725.0, 400.0), -93.57),
        (DEFAULT_LINE, (0.0, -720.0, 215.0), 89.49),
    ],
)
def test_paper_start_errors(trajectory: Trajectory, start: Vec3, error_mm: float) -> None:
    assert trajectory.signed_error(start) == pytest.approx(error_mm, abs=0.01)
    assert trajectory.locate(start).signed_error_mm == pytest.approx(error_mm, abs=0.01)
    assert trajectory.distance_mm(start) == pytest.approx(abs(error_mm), abs=0.01)


def test_defaults_are_the_paper_paths() -> None:
    assert DEFAULT_CIRCLE.center == (0.0, -670.0, 470.0)
    assert DEFAULT_CIRCLE.radius_mm == 100.0
    assert DEFAULT_CIRCLE.normal == (1.0, 0.0, 0.0)
    assert DEFAULT_LINE.point == (0.0, -810.0, 290.0)
    assert DEFAULT_LINE.inclination_deg == pytest.approx(10.0, abs=1e-12)
    assert DEFAULT_LINE.length_mm == 250.0
    assert DEFAULT_CIRCLE.kind == "circle"
    assert DEFAULT_LINE.kind == "line"
    assert DEFAULT_CIRCLE.length_mm == pytest.approx(2.0 * math.pi * 100.0)


# --- circle -------------------------------------------------------------------------------


@given(sagittal_points)
def test_circle_projection_properties(p: Vec3) -> None:
    c = DEFAULT_CIRCLE
    assume(norm(sub(p, c.center)) > 1e-3)  # the axis is covered by its own test
    closest = c.closest_point(p)
    assert norm(sub(closest, c.center)) == pytest.approx(c.radius_mm, abs=1e-9)
    tangent = c.tangent(p)
    assert norm(tangent) == pytest.approx(1.0, abs=1e-12)
    assert dot(sub(p, closest), tangent) == pytest.approx(0.0, abs=1e-7)
    assert c.signed_error(p) == pytest.approx(norm(sub(p, c.center)) - c.radius_mm, abs=1e-9)
    assert 0.0 <= c.phase(p) < 1.0
    assert c.point_at(c.phase(p)) == pytest.approx(closest, abs=1e-9)
    assert c.along_mm(p) == pytest.approx(c.phase(p) * c.length_mm, abs=1e-9)


@given(points)
def test_circle_closest_point_is_nearest_of_all_samples(p: Vec3) -> None:
    c = DEFAULT_CIRCLE
    try:
        distance = c.distance_mm(p)
    except TrajectoryError:
        return
    assert distance == pytest.approx(norm(sub(p, c.closest_point(p))), abs=1e-9)
    assert abs(c.signed_error(p)) <= distance + 1e-9
    assert distance <= min(norm(sub(p, q)) for q in c.sample(720)) + 1e-9


def test_circle_direction_is_counter_clockwise_seen_from_plus_x() -> None:
    c = DEFAULT_CIRCLE
    # Phase 0 is the +Y side of the centre; 0.25 the top.
    assert c.point_at(0.0) == pytest.approx((0.0, -570.0, 470.0))
    assert c.point_at(0.25) == pytest.approx((0.0, -670.0, 570.0))
    assert c.tangent((0.0, -550.0, 470.0)) == pytest.approx((0.0, 0.0, 1.0))  # +Y → +Z
    assert c.tangent((0.0, -670.0, 600.0)) == pytest.approx((0.0, -1.0, 0.0))  # top → −Y
    assert c.phase((0.0, -670.0, 600.0)) == pytest.approx(0.25)
    assert c.phase((0.0, -770.0, 470.0)) == pytest.approx(0.5)
    assert c.phase((0.0, -670.0, 300.0)) == pytest.approx(0.75)


def test_circle_sign_convention() -> None:
    assert DEFAULT_CIRCLE.signed_error((0.0, -670.0, 600.0)) == pytest.approx(30.0)
    assert DEFAULT_CIRCLE.signed_error((0.0, -670.0, 540.0)) == pytest.approx(-30.0)


def test_circle_phase_stays_below_one_just_under_the_reference() -> None:
    c = DEFAULT_CIRCLE
    phase = c.phase((0.0, -570.0, 470.0 - 1e-15))
    assert 0.0 <= phase < 1.0
    assert c.along_mm((0.0, -570.0, 470.0 - 1e-9)) < c.length_mm


def test_circle_out_of_plane_error_and_distance() -> None:
    c = DEFAULT_CIRCLE
    p = (30.0, -670.0, 610.0)
    assert c.signed_error(p) == pytest.approx(40.0)  # in-plane part
    assert c.distance_mm(p) == pytest.approx(50.0)  # 3-D: √(40² + 30²)
    assert c.closest_point(p) == pytest.approx((0.0, -670.0, 570.0))


@given(st.tuples(unit_components, unit_components, unit_components), sagittal_points)
def test_circle_with_any_normal(normal: Vec3, p: Vec3) -> None:
    if norm(normal) < 1e-3:
        return
    c = Circle(center=(0.0, -670.0, 470.0), radius_mm=80.0, normal=normal)
    n = c.normal
    assert norm(n) == pytest.approx(1.0)
    try:
        located = c.locate(p)
    except TrajectoryError:
        return
    radial = sub(located.closest_mm, c.center)
    assert dot(radial, n) == pytest.approx(0.0, abs=1e-9)
    assert norm(radial) == pytest.approx(80.0, abs=1e-9)
    # counter-clockwise seen from the tip of the normal: tangent = n × radial / R
    expected = (
        (n[1] * radial[2] - n[2] * radial[1]) / 80.0,
        (n[2] * radial[0] - n[0] * radial[2]) / 80.0,
        (n[0] * radial[1] - n[1] * radial[0]) / 80.0,
    )
    assert located.tangent == pytest.approx(expected, abs=1e-9)
    assert c.point_at(located.phase) == pytest.approx(located.closest_mm, abs=1e-9)


def test_circle_reference_direction_for_a_normal_along_y() -> None:
    c = Circle(center=(0.0, 0.0, 0.0), radius_mm=1.0, normal=(0.0, 2.0, 0.0))
    assert c.normal == (0.0, 1.0, 0.0)
    assert c.point_at(0.0) == pytest.approx((0.0, 0.0, 1.0))


# --- line ---------------------------------------------------------------------------------


@given(points)
def test_line_projection_properties(p: Vec3) -> None:
    line = DEFAULT_LINE
    closest = line.closest_point(p)
    d = line.direction
    offset = sub(closest, line.point)
    # The closest point is on the infinite line, and the pull p → closest is perpendicular.
    assert norm(sub(offset, tuple(dot(offset, d) * c for c in d))) == pytest.approx(  # type: ignore[arg-type]
        0.0, abs=1e-9
    )
    assert dot(sub(p, closest), d) == pytest.approx(0.0, abs=1e-8)
    assert line.along_mm(p) == pytest.approx(dot(sub(p, line.point), d), abs=1e-9)
    assert line.tangent(p) == d
    theta = math.radians(10.0)
    _, y0, z0 = line.point
    expected = math.sin(theta) * (p[1] - y0) - math.cos(theta) * (p[2] - z0)
    assert line.signed_error(p) == pytest.approx(expected, abs=1e-9)
    assert abs(line.signed_error(p)) <= line.distance_mm(p) + 1e-9
    assert 0.0 <= line.phase(p) <= 1.0


def test_line_sign_convention_and_phase_clamp() -> None:
    line = DEFAULT_LINE
    assert line.signed_error((0.0, -810.0, 280.0)) > 0.0  # below
    assert line.signed_error((0.0, -810.0, 300.0)) < 0.0  # above
    assert line.phase(line.point_at(0.4)) == pytest.approx(0.4)
    assert line.phase((0.0, -900.0, 290.0)) == 0.0
    assert line.phase((0.0, -400.0, 290.0)) == 1.0
    assert line.along_mm((0.0, -900.0, 290.0)) < 0.0
    assert line.point_at(1.0) == pytest.approx(
        (
            0.0,
            -810.0 + 250.0 * math.cos(math.radians(10)),
            290.0 + 250.0 * math.sin(math.radians(10)),
        )
    )


def test_line_direction_is_normalised_and_forward_is_plus_d() -> None:
    line = Line((0.0, 0.0, 0.0), (0.0, 3.0, 0.0), 100.0)
    assert line.direction == (0.0, 1.0, 0.0)
    assert line.tangent((5.0, 5.0, 5.0)) == (0.0, 1.0, 0.0)
    assert line.signed_error((0.0, 0.0, -2.0)) == pytest.approx(2.0)


@given(sagittal_points)
def test_locate_agrees_with_the_single_queries(p: Vec3) -> None:
    trajectories: tuple[Trajectory, ...] = (DEFAULT_CIRCLE, DEFAULT_LINE)
    for trajectory in trajectories:
        try:
            located = trajectory.locate(p)
        except TrajectoryError:
            continue
        assert located.closest_mm == pytest.approx(trajectory.closest_point(p), abs=1e-12)
        assert located.tangent == pytest.approx(trajectory.tangent(p), abs=1e-12)
        assert located.signed_error_mm == pytest.approx(trajectory.signed_error(p), abs=1e-12)
        assert located.distance_mm == pytest.approx(trajectory.distance_mm(p), abs=1e-12)
        assert located.phase == pytest.approx(trajectory.phase(p), abs=1e-12)
        assert located.along_mm == pytest.approx(trajectory.along_mm(p), abs=1e-9)


def test_samples() -> None:
    circle_points = DEFAULT_CIRCLE.sample(8)
    assert len(circle_points) == 8
    assert all(
        DEFAULT_CIRCLE.signed_error(p) == pytest.approx(0.0, abs=1e-9) for p in circle_points
    )
    line_points = DEFAULT_LINE.sample(6)
    assert line_points[0] == DEFAULT_LINE.point
    assert DEFAULT_LINE.along_mm(line_points[-1]) == pytest.approx(250.0)
    assert [DEFAULT_LINE.along_mm(p) for p in line_points] == pytest.approx(
        [0, 50, 100, 150, 200, 250]
    )


# --- degenerate input ---------------------------------------------------------------------


def test_point_on_the_circle_axis_raises() -> None:
    for query in ("closest_point", "tangent", "signed_error", "phase", "along_mm", "locate"):
        with pytest.raises(TrajectoryError, match="axis"):
            getattr(DEFAULT_CIRCLE, query)((25.0, -670.0, 470.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_points_raise(bad: float) -> None:
    trajectories: tuple[Trajectory, ...] = (DEFAULT_CIRCLE, DEFAULT_LINE)
    for trajectory in trajectories:
        for query in ("closest_point", "tangent", "signed_error", "phase", "along_mm", "locate"):
            with pytest.raises(TrajectoryError, match="finite"):
                getattr(trajectory, query)((0.0, bad, 470.0))


def test_degenerate_definitions_raise() -> None:
    with pytest.raises(TrajectoryError, match="direction must not be the zero vector"):
        Line((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 100.0)
    with pytest.raises(TrajectoryError, match="vertical"):
        Line((0.0, 0.0, 0.0), (0.0, 0.0, -2.0), 100.0)
    with pytest.raises(TrajectoryError, match="length_mm"):
        Line((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0)
    with pytest.raises(TrajectoryError, match="line point must be finite"):
        Line((math.nan, 0.0, 0.0), (0.0, 1.0, 0.0), 10.0)
    with pytest.raises(TrajectoryError, match="inclination_deg"):
        Line.from_inclination((0.0, 0.0, 0.0), 90.0, 100.0)
    with pytest.raises(TrajectoryError, match="radius_mm"):
        Circle((0.0, 0.0, 0.0), -1.0)
    with pytest.raises(TrajectoryError, match="radius_mm"):
        Circle((0.0, 0.0, 0.0), math.nan)
    with pytest.raises(TrajectoryError, match="normal must not be the zero vector"):
        Circle((0.0, 0.0, 0.0), 1.0, (0.0, 0.0, 0.0))
    with pytest.raises(TrajectoryError, match="center must be finite"):
        Circle((0.0, math.inf, 0.0), 1.0)


def test_bad_phases_and_sample_counts_raise() -> None:
    with pytest.raises(TrajectoryError, match="phase"):
        DEFAULT_LINE.point_at(1.5)
    with pytest.raises(TrajectoryError, match="phase"):
        DEFAULT_CIRCLE.point_at(math.nan)
    assert DEFAULT_CIRCLE.point_at(1.25) == pytest.approx(DEFAULT_CIRCLE.point_at(0.25))
    with pytest.raises(TrajectoryError, match="sample count"):
        DEFAULT_CIRCLE.sample(2)
    with pytest.raises(TrajectoryError, match="sample count"):
        DEFAULT_LINE.sample(1)


def test_trajectory_error_is_a_value_error() -> None:
    assert issubclass(TrajectoryError, ValueError)


# --- cycle counter: circle ----------------------------------------------------------------


def circle_positions(phases: list[float], noise_mm: float, seed: int = 1) -> list[float]:
    """Along-path positions of a pedal at the given unwrapped phases, as the loop would see them
    (the wrapped along_mm of a noisy point)."""
    rng = random.Random(seed)
    c = DEFAULT_CIRCLE
    out = []
    for phase in phases:
        x, y, z = c.point_at(phase)
        noisy = (x, y + rng.gauss(0.0, noise_mm), z + rng.gauss(0.0, noise_mm))
        out.append(c.along_mm(noisy))
    return out


def run(counter: CycleCounter, positions: list[float]) -> list[int]:
    return [counter.update(p) for p in positions]


def test_circle_counts_forward_revolutions() -> None:
    counter = CycleCounter.for_trajectory(DEFAULT_CIRCLE)
    phases = [0.1 + 3.5 * k / 3500 for k in range(3501)]
    counts = run(counter, circle_positions(phases, noise_mm=0.5))
    assert counts[-1] == 3
    # No revolution is counted before a full turn has been made.
    first = counts.index(1)
    assert phases[first] == pytest.approx(1.1, abs=0.01)


def test_circle_counts_backward_revolutions() -> None:
    counter = CycleCounter("circle", DEFAULT_CIRCLE.length_mm)
    phases = [0.3 - 2.2 * k / 2200 for k in range(2201)]
    assert run(counter, circle_positions(phases, noise_mm=0.5))[-1] == 2


def test_circle_jitter_at_the_wrap_never_counts() -> None:
    counter = CycleCounter("circle", DEFAULT_CIRCLE.length_mm)
    # Noise of 3 mm across phase 0/1: the wrapped position flips between ~0 and ~628 mm.
    positions = circle_positions([0.0] * 5000, noise_mm=3.0)
    assert max(positions) > DEFAULT_CIRCLE.length_mm - 20.0
    assert min(positions) < 20.0
    assert run(counter, positions)[-1] == 0


def test_circle_jitter_at_the_completion_point_counts_once() -> None:
    counter = CycleCounter("circle", DEFAULT_CIRCLE.length_mm)
    phases = [0.5 + k / 1000 for k in range(1001)] + [1.5] * 3000
    counts = run(counter, circle_positions(phases, noise_mm=3.0))
    assert counts[-1] == 1


def test_circle_reversal_counts_each_full_turn() -> None:
    counter = CycleCounter("circle", DEFAULT_CIRCLE.length_mm)
    half_and_back = [0.6 * k / 600 for k in range(601)] + [0.6 - 0.6 * k / 600 for k in range(601)]
    assert run(counter, circle_positions(half_and_back, noise_mm=0.2))[-1] == 0
    counter.reset()
    there_and_back = [1.05 * k / 1050 for k in range(1051)] + [
        1.05 - 1.1 * k / 1100 for k in range(1101)
    ]
    assert run(counter, circle_positions(there_and_back, noise_mm=0.2))[-1] == 2


# --- cycle counter: line ------------------------------------------------------------------


def line_positions(n_cycles: int, noise_mm: float, dwell: int = 200, seed: int = 2) -> list[float]:
    """Full 0 → 250 → 0 strokes, 400 samples each, dwelling (with noise) at both ends."""
    rng = random.Random(seed)
    out: list[float] = []
    for _ in range(n_cycles):
        out += [rng.gauss(0.0, noise_mm) for _ in range(dwell)]
        out += [
            125.0 - 125.0 * math.cos(math.pi * k / 200) + rng.gauss(0.0, noise_mm)
            for k in range(200)
        ]
        out += [250.0 + rng.gauss(0.0, noise_mm) for _ in range(dwell)]
        out += [
            125.0 + 125.0 * math.cos(math.pi * k / 200) + rng.gauss(0.0, noise_mm)
            for k in range(200)
        ]
    return out + [rng.gauss(0.0, noise_mm) for _ in range(dwell)]


def test_line_counts_full_strokes_under_noise_at_the_ends() -> None:
    counter = CycleCounter.for_trajectory(DEFAULT_LINE, hysteresis_mm=10.0)
    counts = run(counter, line_positions(5, noise_mm=1.5))
    assert counts[-1] == 5
    assert sorted(set(counts)) == [0, 1, 2, 3, 4, 5]


def test_line_counts_on_the_return_not_at_the_far_end() -> None:
    counter = CycleCounter("line", 250.0, hysteresis_mm=10.0)
    forward = [2.5 * k for k in range(101)]
    assert run(counter, forward)[-1] == 0
    assert run(counter, [250.0 - 2.5 * k for k in range(1, 90)])[-1] == 0  # back to 27.5 mm
    assert counter.update(7.5) == 1  # within 10 mm of where the excursion started


def test_line_partial_return_counts_at_the_near_turning_point() -> None:
    counter = CycleCounter("line", 250.0, hysteresis_mm=10.0)
    up = [float(k) for k in range(0, 201)]
    down = [float(k) for k in range(200, 99, -1)]  # back only to 100 mm
    up_again = [float(k) for k in range(100, 251)]
    assert run(counter, up)[-1] == 0
    assert run(counter, down)[-1] == 0
    counts = run(counter, up_again)
    assert counts[-1] == 1
    assert counts.index(1) == 10  # reversal of 10 mm above the 100 mm turning point


def test_line_noise_smaller_than_the_hysteresis_never_counts() -> None:
    rng = random.Random(3)
    counter = CycleCounter("line", 250.0, hysteresis_mm=10.0)
    for end in (0.0, 250.0, 125.0):
        run(counter, [end + rng.uniform(-4.9, 4.9) for _ in range(3000)])
    # Sudden 125 mm jumps between the dwells are excursions, but none returned: still 0.
    assert counter.count == 0


def test_line_starting_backward_counts_only_complete_excursions() -> None:
    counter = CycleCounter("line", 250.0, hysteresis_mm=10.0)
    back = [125.0 - k for k in range(126)]  # first motion backward to 0
    out = [float(k) for k in range(0, 251)]
    home = [250.0 - k for k in range(251)]
    assert run(counter, back)[-1] == 0
    assert run(counter, out)[-1] == 0
    assert run(counter, home)[-1] == 1


def test_counter_reset_and_errors() -> None:
    counter = CycleCounter("line", 250.0)
    run(counter, line_positions(2, noise_mm=0.5))
    assert counter.count == 2
    counter.reset()
    assert counter.count == 0
    assert run(counter, line_positions(1, noise_mm=0.5))[-1] == 1
    with pytest.raises(TrajectoryError, match="finite"):
        counter.update(math.nan)
    with pytest.raises(TrajectoryError, match="kind"):
        CycleCounter("spiral", 100.0)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="hysteresis_mm"):
        CycleCounter("line", 250.0, hysteresis_mm=125.0)
    with pytest.raises(TrajectoryError, match="length_mm"):
        CycleCounter("circle", 0.0)
