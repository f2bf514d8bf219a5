"""Kinematics: round trips, finite-difference Jacobians, singular sets, the paper's errata, and
the facts DESIGN.md §5 states about the default geometry."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller import kinematics
from controller.kinematics import (
    DEFAULT_GEOMETRY,
    MIN_RHO_MM,
    REACH_MARGIN_MM,
    Geometry,
    JointAngles,
    KinematicsError,
    Vec3,
    actuator_lengths,
    actuator_velocities,
    actuator_velocities_from_angles,
    angles_from_lengths,
    check_stroke,
    condition_number,
    forward,
    forward_angles,
    inverse,
    inverse_jacobian,
    joint_angles,
    pedal_position,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

G = DEFAULT_GEOMETRY
# The same linkage with a stroke window wide enough to reach every point tested; the Jacobian
# does not depend on the stroke window, so finite-difference checks can leave the real one.
WIDE = dataclasses.replace(G, stroke_min_mm=1.0, stroke_max_mm=2000.0, max_condition=1e12)

Array = npt.NDArray[np.float64]

stroke_lengths = st.tuples(
    *(st.floats(G.stroke_min_mm, G.stroke_max_mm, allow_nan=False) for _ in range(3))
)


def lengths_of(angles: JointAngles, geometry: Geometry) -> Array:
    return np.array(actuator_lengths(angles, geometry))


def fd_jacobian_of_inverse(point: Vec3, geometry: Geometry, h: float = 1e-3) -> Array:
    columns = []
    for k in range(3):
        plus = list(point)
        minus = list(point)
        plus[k] += h
        minus[k] -= h
        columns.append(
            (np.array(inverse(tuple(plus), geometry)) - np.array(inverse(tuple(minus), geometry)))
            / (2.0 * h)
        )
    return np.column_stack(columns)


def fd_j1(point: Vec3, geometry: Geometry, h: float = 1e-3) -> Array:
    """∂(α, β, γ)/∂F by central differences of joint_angles."""
    columns = []
    for k in range(3):
        plus = list(point)
        minus = list(point)
        plus[k] += h
        minus[k] -= h
        a = np.array(joint_angles(tuple(plus), geometry))
        b = np.array(joint_angles(tuple(minus), geometry))
        columns.append((a - b) / (2.0 * h))
    return np.column_stack(columns)


def fd_j2(angles: JointAngles, geometry: Geometry, h: float = 1e-6) -> Array:
    """∂(l01, l02, l03)/∂(α, β, γ) by central differences of actuator_lengths."""
    columns = []
    for k in range(3):
        plus = list(angles)
        minus = list(angles)
        plus[k] += h
        minus[k] -= h
        columns.append(
            (lengths_of(JointAngles(*plus), geometry) - lengths_of(JointAngles(*minus), geometry))
            / (2.0 * h)
        )
    return np.column_stack(columns)


def rotation(angles: JointAngles) -> Array:
    """R = R_y(β)·R_x(α), built from matrices independently of the closed forms."""
    alpha, beta, _ = angles
    rx = np.array(
        [[1, 0, 0], [0, math.cos(alpha), -math.sin(alpha)], [0, math.sin(alpha), math.cos(alpha)]]
    )
    ry = np.array(
        [[math.cos(beta), 0, math.sin(beta)], [0, 1, 0], [-math.sin(beta), 0, math.cos(beta)]]
    )
    return ry @ rx


def vector_lengths(angles: JointAngles, g: Geometry) -> Array:
    """Actuator lengths from attachment-point vectors (DESIGN.md §5), not from Eq. 5/8."""
    r = rotation(angles)
    a1 = np.array([0.0, g.a1_mm, 0.0])
    b1 = r @ np.array([0.0, g.b1_mm, g.l_ob_mm])
    a2 = np.array([g.a2_mm, 0.0, 0.0])
    b2 = r @ np.array([g.b2_mm, 0.0, g.l_ob_mm])
    # Actuator 3 in the leg plane, knee D at the origin, OD direction +w, DF at γ from it.
    gamma = angles.gamma_rad
    to_o = np.array([0.0, -1.0])  # (v, w): D → O
    to_f = np.array([-math.sin(gamma), math.cos(gamma)])  # D → F
    inside_o = np.array([-1.0, 0.0])  # perpendicular to DO, toward DF's side
    inside_f = np.array([-math.cos(gamma), -math.sin(gamma)])  # perpendicular to DF, toward DO
    c3 = g.m1_mm * to_o + g.a3_mm * inside_o
    c2 = g.m2_mm * to_f + g.b3_mm * inside_f
    return np.array([np.linalg.norm(b1 - a1), np.linalg.norm(b2 - a2), np.linalg.norm(c2 - c3)])


def workspace_points() -> list[Vec3]:
    """Points along both reference trajectories and up to 100 mm off them (in and out of the
    sagittal plane)."""
    points: list[Vec3] = []
    for offset in (-100.0, -50.0, 0.0, 50.0, 100.0):
        for k in range(24):
            theta = 2.0 * math.pi * k / 24
            radius = DEFAULT_CIRCLE.radius_mm + offset
            _, cy, cz = DEFAULT_CIRCLE.center
            points.append((0.0, cy + radius * math.cos(theta), cz + radius * math.sin(theta)))
        for k in range(11):
            x, y, z = DEFAULT_LINE.point_at(k / 10)
            # below direction of the line: (0, sin θ, −cos θ)
            theta = math.radians(10.0)
            points.append((x, y + offset * math.sin(theta), z - offset * math.cos(theta)))
    for x in (-100.0, 100.0):
        for p in DEFAULT_CIRCLE.sample(8) + DEFAULT_LINE.sample(5):
            points.append((x, p[1], p[2]))
    return points


# --- round trips -------------------------------------------------------------------------


@given(stroke_lengths)
def test_lengths_point_lengths_round_trip(lengths: Vec3) -> None:
    point = forward(lengths, G)
    assert np.allclose(inverse(point, G), lengths, rtol=0.0, atol=1e-9)


@given(stroke_lengths)
def test_point_lengths_point_round_trip(lengths: Vec3) -> None:
    point = forward(lengths, G)
    again = forward(inverse(point, G), G)
    assert math.dist(again, point) < 1e-9


@given(
    st.floats(-100.0, 100.0),
    st.floats(-900.0, -450.0),
    st.floats(150.0, 650.0),
)
def test_random_workspace_point_round_trip(x: float, y: float, z: float) -> None:
    point = (x, y, z)
    try:
        lengths = inverse(point, G)
    except KinematicsError:
        assume(False)
        return
    assert math.dist(forward(lengths, G), point) < 1e-9


@given(st.floats(-0.5, 1.2), st.floats(-1.0, 1.0), st.floats(0.1, math.pi - 0.1))
def test_angles_point_angles_round_trip(alpha: float, beta: float, gamma: float) -> None:
    angles = JointAngles(alpha, beta, gamma)
    rho = G.l1_mm * math.cos(alpha) + G.l2_mm * math.cos(alpha + gamma)
    assume(rho > 5.0)
    again = joint_angles(pedal_position(angles, G), G)
    assert np.allclose(again, angles, rtol=0.0, atol=1e-11)
    # 1e-11 rad on a ≈1 m arm is 1e-8 mm; compare positions too, as the contract states mm.
    assert math.dist(pedal_position(again, G), pedal_position(angles, G)) < 1e-9


@given(stroke_lengths)
def test_lengths_angles_lengths_round_trip(lengths: Vec3) -> None:
    angles = angles_from_lengths(lengths, G)
    assert np.allclose(actuator_lengths(angles, G), lengths, rtol=0.0, atol=1e-9)


def test_joint_angles_at_the_circle_centre() -> None:
    alpha, beta, gamma = joint_angles((0.0, -670.0, 470.0), G)
    assert beta == 0.0
    assert 0.0 < gamma < math.pi
    assert pedal_position(JointAngles(alpha, beta, gamma), G) == pytest.approx(
        (0.0, -670.0, 470.0), abs=1e-9
    )


# --- the Jacobian ------------------------------------------------------------------------


@pytest.mark.parametrize("point", workspace_points())
def test_jacobian_matches_finite_differences_of_inverse(point: Vec3) -> None:
    exact = inverse_jacobian(point, WIDE)
    numeric = fd_jacobian_of_inverse(point, WIDE)
    assert np.linalg.norm(exact - numeric) <= 1e-6 * np.linalg.norm(exact)


@given(stroke_lengths)
def test_jacobian_matches_finite_differences_in_the_stroke_window(lengths: Vec3) -> None:
    point = forward(lengths, WIDE)
    exact = inverse_jacobian(point, WIDE)
    numeric = fd_jacobian_of_inverse(point, WIDE, h=1e-4)
    assert np.linalg.norm(exact - numeric) <= 1e-6 * np.linalg.norm(exact)


@given(
    stroke_lengths,
    st.tuples(*(st.floats(-200.0, 200.0) for _ in range(3))),
)
def test_actuator_velocities_equal_jacobian_times_velocity(lengths: Vec3, v: Vec3) -> None:
    point = forward(lengths, G)
    try:
        jacobian = inverse_jacobian(point, G)
    except KinematicsError:
        assume(False)
        return
    expected = jacobian @ np.array(v)
    assert np.allclose(actuator_velocities(point, v, G), expected, rtol=1e-12, atol=1e-12)


def test_actuator_velocities_return_plain_floats() -> None:
    result = actuator_velocities((0.0, -670.0, 570.0), (0.0, -80.0, 0.0), G)
    assert type(result) is tuple
    assert all(type(value) is float for value in result)


@pytest.mark.parametrize("point", workspace_points()[::7])
def test_condition_number_matches_numpy(point: Vec3) -> None:
    expected = float(np.linalg.cond(inverse_jacobian(point, WIDE)))
    assert condition_number(point, WIDE) == pytest.approx(expected, rel=1e-9)


def test_condition_number_agrees_with_numpy_near_a_singularity() -> None:
    # Toward the Y axis ρ → 0 and cond(J_i) grows without bound.
    point = (0.0, -700.0, 3.0)
    expected = float(np.linalg.cond(inverse_jacobian(point, WIDE)))
    assert expected > 100.0
    assert condition_number(point, WIDE) == pytest.approx(expected, rel=1e-6)


def test_jacobian_refuses_condition_above_the_bound() -> None:
    point = (0.0, -700.0, 3.0)
    cond = condition_number(point, WIDE)
    tight = dataclasses.replace(WIDE, max_condition=cond * 0.99)
    loose = dataclasses.replace(WIDE, max_condition=cond * 1.01)
    inverse_jacobian(point, loose)
    with pytest.raises(KinematicsError, match=r"cond\(J_i\)"):
        inverse_jacobian(point, tight)
    with pytest.raises(KinematicsError, match=r"cond\(J_i\)"):
        actuator_velocities(point, (1.0, 0.0, 0.0), tight)


def test_actuator_velocities_reject_non_finite_velocity() -> None:
    with pytest.raises(KinematicsError, match="velocity"):
        actuator_velocities((0.0, -670.0, 470.0), (math.nan, 0.0, 0.0), G)


# --- singular sets and bad input ----------------------------------------------------------


def test_fully_stretched_and_folded_legs_are_unreachable() -> None:
    stretched = (0.0, -(G.l1_mm + G.l2_mm), 0.5 * MIN_RHO_MM + 10.0)
    reach = math.hypot(*stretched)
    point_at = (0.0, -(G.l1_mm + G.l2_mm) * 0.6, (G.l1_mm + G.l2_mm) * 0.8)  # |OF| = l1 + l2
    folded = (0.0, -(G.l1_mm - G.l2_mm) * 0.6, (G.l1_mm - G.l2_mm) * 0.8)  # |OF| = l1 − l2
    assert reach > G.l1_mm + G.l2_mm
    for point in (stretched, point_at, folded):
        with pytest.raises(KinematicsError, match="unreachable"):
            joint_angles(point, WIDE)
        with pytest.raises(KinematicsError, match="unreachable"):
            inverse_jacobian(point, WIDE)
    inside = 1.0 - 2.0 * REACH_MARGIN_MM / (G.l1_mm + G.l2_mm)
    joint_angles((point_at[0], point_at[1] * inside, point_at[2] * inside), WIDE)


def test_near_stretched_leg_is_refused_by_the_condition_bound() -> None:
    # γ → 0 (sin γ → 0): γ = 0.1 rad is just inside the reach margin, but J_i blows up.
    angles = JointAngles(0.4, 0.0, 0.1)
    point = pedal_position(angles, WIDE)
    assert condition_number(point, WIDE) > 40.0
    with pytest.raises(KinematicsError, match="singular"):
        inverse_jacobian(point, dataclasses.replace(WIDE, max_condition=10.0))


def test_point_on_the_y_axis_is_singular() -> None:
    with pytest.raises(KinematicsError, match="Y axis"):
        joint_angles((0.0, -800.0, 0.0), WIDE)
    with pytest.raises(KinematicsError, match="Y axis"):
        inverse((0.1, -800.0, 0.2), WIDE)


def actuator_singular_points() -> dict[str, Vec3]:
    derived_theta1 = math.atan2(G.l_ob_mm, G.b1_mm)
    alpha = 0.3
    phi2 = math.atan2(G.l_ob_mm * math.cos(alpha), G.b2_mm)
    delta = math.atan2(G.b3_mm, G.m2_mm) + math.atan2(G.a3_mm, G.m1_mm)
    return {
        # J11 = 0: actuator 1's line through the α axis (α + θ1 = 0).
        "J11": pedal_position(JointAngles(-derived_theta1, 0.0, 1.5), G),
        # J22 = 0: actuator 2's line through the β axis (β = φ2).
        "J22": pedal_position(JointAngles(alpha, phi2, 1.2), G),
        # J33 = 0: actuator 3's line through the knee axis (γ + δ = π).
        "J33": pedal_position(JointAngles(0.9, 0.0, math.pi - delta), G),
    }


@pytest.mark.parametrize("name", ["J11", "J22", "J33"])
def test_actuator_singularities_raise(name: str) -> None:
    point = actuator_singular_points()[name]
    bounded = dataclasses.replace(WIDE, max_condition=G.max_condition)
    with pytest.raises(KinematicsError, match="singular"):
        inverse_jacobian(point, bounded)
    with pytest.raises(KinematicsError, match="singular"):
        actuator_velocities(point, (0.0, 1.0, 1.0), bounded)
    try:
        cond = condition_number(point, WIDE)
    except KinematicsError:
        return
    assert cond > 1e6


def test_actuator_singularities_lie_outside_the_default_stroke_window() -> None:
    for point in actuator_singular_points().values():
        with pytest.raises(KinematicsError, match="stroke window"):
            inverse(point, G)


def test_stroke_window_message_names_actuator_and_value() -> None:
    with pytest.raises(KinematicsError) as info:
        forward((450.0, 431.4, 590.2), G)
    assert str(info.value) == "actuator 3 length 590.2 mm is outside the stroke window 365–575 mm"
    with pytest.raises(KinematicsError, match=r"actuator 1 length 364\.9 mm"):
        check_stroke((364.9, 450.0, 450.0), G)
    check_stroke((365.0, 575.0, 470.0), G)


def test_inverse_refuses_points_outside_the_stroke_window() -> None:
    with pytest.raises(KinematicsError, match="stroke window"):
        inverse((0.0, -670.0, 700.0), G)  # 230 mm above the circle's centre


@pytest.mark.parametrize(
    "point",
    [(math.nan, -670.0, 470.0), (0.0, math.inf, 470.0), (0.0, -670.0, -math.inf)],
)
def test_non_finite_points_raise(point: Vec3) -> None:
    with pytest.raises(KinematicsError, match="finite"):
        joint_angles(point, G)
    with pytest.raises(KinematicsError):
        actuator_velocities(point, (0.0, 0.0, 0.0), G)


@pytest.mark.parametrize("lengths", [(math.nan, 431.4, 480.0), (450.0, 431.4, math.inf)])
def test_non_finite_lengths_raise(lengths: Vec3) -> None:
    with pytest.raises(KinematicsError, match="stroke window"):
        forward(lengths, G)


def test_non_finite_angles_raise() -> None:
    with pytest.raises(KinematicsError, match="finite"):
        pedal_position(JointAngles(math.nan, 0.0, 1.0), G)
    with pytest.raises(KinematicsError, match="finite"):
        actuator_lengths(JointAngles(0.3, math.inf, 1.0), G)


def test_lengths_that_close_no_triangle_raise() -> None:
    # Actuator 2 too long for the lever it has at this α: no β closes the triangle.
    with pytest.raises(KinematicsError, match="actuator 2"):
        angles_from_lengths((450.0, 1500.0, 480.0), WIDE)
    with pytest.raises(KinematicsError, match="actuator 1"):
        angles_from_lengths((1900.0, 431.4, 480.0), WIDE)


def test_knee_outside_its_branch_raises() -> None:
    # The longest actuator 3 (A + B) would put γ at −δ, below the knee's branch (0, π).
    big_a = math.hypot(G.m1_mm, G.a3_mm)
    big_b = math.hypot(G.m2_mm, G.b3_mm)
    with pytest.raises(KinematicsError, match="γ"):
        angles_from_lengths((450.0, 431.4, big_a + big_b - 1e-6), WIDE)


# --- errata of the printed equations (each test fails on the printed form) ------------------


@given(stroke_lengths)
def test_eq5_lengths_match_the_attachment_vectors(lengths: Vec3) -> None:
    angles = angles_from_lengths(lengths, G)
    assert np.allclose(actuator_lengths(angles, G), vector_lengths(angles, G), atol=1e-9)


def printed_eq5(angles: JointAngles, g: Geometry) -> tuple[float, float]:
    alpha, beta, _ = angles
    l01 = math.sqrt(
        g.a1_mm**2
        + g.b1_mm**2
        + g.l_ob_mm**2
        - 1 * g.a1_mm * g.b1_mm * math.cos(alpha)
        + 2 * g.l_ob_mm * g.a1_mm * math.sin(alpha)
    )
    l02 = math.sqrt(
        g.a2_mm**2
        + g.b2_mm**2
        + g.l_ob_mm**2
        - 1 * g.a2_mm * g.b2_mm * math.cos(beta)
        + 2 * g.l_ob_mm * g.a2_mm * math.sin(beta)
    )
    return l01, l02


def test_eq5_printed_l01_with_minus_one_is_wrong() -> None:
    angles = joint_angles((0.0, -670.0, 470.0), G)
    truth = vector_lengths(angles, G)
    printed_l01, _ = printed_eq5(angles, G)
    assert abs(printed_l01 - truth[0]) > 50.0
    assert actuator_lengths(angles, G)[0] == pytest.approx(truth[0], abs=1e-9)


def test_eq5_printed_l02_is_wrong() -> None:
    # Off the sagittal plane the printed l02 neither depends on α nor has the right sign of sin β.
    angles = joint_angles((60.0, -670.0, 470.0), G)
    truth = vector_lengths(angles, G)
    _, printed_l02 = printed_eq5(angles, G)
    assert abs(printed_l02 - truth[1]) > 20.0
    assert actuator_lengths(angles, G)[1] == pytest.approx(truth[1], abs=1e-9)


def test_eq7_printed_without_delta_breaks_the_round_trip() -> None:
    angles = joint_angles((0.0, -670.0, 470.0), G)
    l03 = actuator_lengths(angles, G)[2]
    big_a = math.hypot(G.m1_mm, G.a3_mm)
    big_b = math.hypot(G.m2_mm, G.b3_mm)
    delta = math.atan2(G.b3_mm, G.m2_mm) + math.atan2(G.a3_mm, G.m1_mm)
    printed = math.pi - math.acos((big_a**2 + big_b**2 - l03**2) / (2 * big_a * big_b))
    assert printed - angles.gamma_rad == pytest.approx(delta, abs=1e-12)
    assert angles_from_lengths(inverse((0.0, -670.0, 470.0), G), G).gamma_rad == pytest.approx(
        angles.gamma_rad, abs=1e-12
    )


@pytest.mark.parametrize("point", [(0.0, -670.0, 470.0), (40.0, -600.0, 400.0)])
def test_eq9_j33_is_negative(point: Vec3) -> None:
    angles = joint_angles(point, G)
    j2 = fd_j2(angles, G)
    big_a = math.hypot(G.m1_mm, G.a3_mm)
    big_b = math.hypot(G.m2_mm, G.b3_mm)
    delta = math.atan2(G.b3_mm, G.m2_mm) + math.atan2(G.a3_mm, G.m1_mm)
    l03 = actuator_lengths(angles, G)[2]
    printed_j33 = math.sin(angles.gamma_rad + delta) * big_a * big_b / l03
    assert printed_j33 > 0.0
    assert j2[2, 2] == pytest.approx(-printed_j33, rel=1e-6)
    # Row 3 of J_i is J33·∂γ/∂F; with the printed sign it would be the negative of the truth.
    j1 = fd_j1(point, G)
    assert inverse_jacobian(point, G)[2] == pytest.approx(j2[2, 2] * j1[2], rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("point", [(0.0, -670.0, 470.0), (50.0, -720.0, 300.0)])
def test_eq11_order_is_j2_times_j1(point: Vec3) -> None:
    j1 = fd_j1(point, G)
    j2 = fd_j2(joint_angles(point, G), G)
    exact = inverse_jacobian(point, G)
    scale = np.linalg.norm(exact)
    assert np.linalg.norm(j2 @ j1 - exact) < 1e-5 * scale
    assert np.linalg.norm(j1 @ j2 - exact) > 0.1 * scale


def test_jacobian_entries_of_eq9_match_finite_differences() -> None:
    angles = joint_angles((30.0, -650.0, 450.0), G)
    alpha, beta, _ = angles
    l01, l02, _ = actuator_lengths(angles, G)
    j2 = fd_j2(angles, G)
    j11 = (G.a1_mm * G.l_ob_mm * math.cos(alpha) + G.a1_mm * G.b1_mm * math.sin(alpha)) / l01
    j21 = G.a2_mm * G.l_ob_mm * math.sin(alpha) * math.sin(beta) / l02
    j22 = (
        G.a2_mm * G.b2_mm * math.sin(beta) - G.a2_mm * G.l_ob_mm * math.cos(alpha) * math.cos(beta)
    ) / l02
    assert j2[0, 0] == pytest.approx(j11, rel=1e-7)
    assert j2[1, 0] == pytest.approx(j21, rel=1e-6)
    assert j2[1, 1] == pytest.approx(j22, rel=1e-7)
    assert j2[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert j2[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert j2[1, 2] == pytest.approx(0.0, abs=1e-9)


# --- DESIGN.md §5 facts for the default geometry -------------------------------------------


@given(st.floats(-900.0, -450.0), st.floats(150.0, 650.0))
@settings(max_examples=50)
def test_actuator_2_holds_in_the_sagittal_plane(y: float, z: float) -> None:
    try:
        lengths = inverse((0.0, y, z), G)
    except KinematicsError:
        assume(False)
        return
    assert lengths[1] == pytest.approx(math.sqrt(186100.0), abs=1e-9)
    assert round(lengths[1], 1) == 431.4


STARTS: tuple[Vec3, ...] = (
    (0.0, -670.0, 620.0),
    (0.0, -670.0, 520.0),
    (0.0, -725.0, 400.0),
    (0.0, -720.0, 215.0),
)


def reference_workspace() -> list[Vec3]:
    """Both trajectories, the four starts and the straight paths from each start to its path."""
    points = list(DEFAULT_CIRCLE.sample(720)) + list(DEFAULT_LINE.sample(251))
    for start, path in zip(STARTS, (DEFAULT_CIRCLE,) * 2 + (DEFAULT_LINE,) * 2, strict=True):
        target = path.closest_point(start)
        for k in range(51):
            t = k / 50
            points.append(
                (
                    start[0] + t * (target[0] - start[0]),
                    start[1] + t * (target[1] - start[1]),
                    start[2] + t * (target[2] - start[2]),
                )
            )
    return points


def test_reference_workspace_stays_inside_the_stroke_with_margin() -> None:
    lengths = np.array([inverse(p, G) for p in reference_workspace()])
    margin = min(lengths.min() - G.stroke_min_mm, G.stroke_max_mm - lengths.max())
    # DESIGN.md §5 states ≥ 22 mm; measured here: 30.2 mm (on the circle, actuator 1 at 395.2).
    assert margin >= 22.0
    assert margin == pytest.approx(30.2, abs=0.1)


def test_reference_workspace_condition_number_range() -> None:
    conds = [condition_number(p, G) for p in reference_workspace()]
    # DESIGN.md §5 states 1.6–2.8; measured here: 1.641–2.739 (both on the circle).
    assert 1.6 <= min(conds) <= max(conds) <= 2.8
    assert min(conds) == pytest.approx(1.641, abs=1e-3)
    assert max(conds) == pytest.approx(2.739, abs=1e-3)


# --- geometry validation -----------------------------------------------------------------


@pytest.mark.parametrize(
    "field", ["l1_mm", "l2_mm", "l_ob_mm", "a1_mm", "b1_mm", "a2_mm", "m1_mm", "m2_mm"]
)
def test_geometry_rejects_non_positive_lengths(field: str) -> None:
    with pytest.raises(KinematicsError, match=field):
        dataclasses.replace(G, **{field: 0.0})


@pytest.mark.parametrize("field", ["b2_mm", "a3_mm", "b3_mm"])
def test_geometry_allows_zero_offsets_but_not_negative(field: str) -> None:
    dataclasses.replace(G, **{field: 0.0})
    with pytest.raises(KinematicsError, match=field):
        dataclasses.replace(G, **{field: -1.0})


@pytest.mark.parametrize("value", [math.nan, math.inf, True])
def test_geometry_rejects_non_finite_or_non_numbers(value: object) -> None:
    with pytest.raises(KinematicsError, match="l1_mm"):
        dataclasses.replace(G, l1_mm=value)


def test_geometry_rejects_a_string() -> None:
    # The compiled core's typed constructor refuses it before __post_init__ (TypeError); the
    # sources raise KinematicsError. Device files are checked before either (DeviceError).
    with pytest.raises((KinematicsError, TypeError)):
        dataclasses.replace(G, l1_mm="650")


def test_geometry_rejects_empty_stroke_and_bad_condition_bound() -> None:
    with pytest.raises(KinematicsError, match="stroke_min_mm"):
        dataclasses.replace(G, stroke_min_mm=575.0)
    with pytest.raises(KinematicsError, match="max_condition"):
        dataclasses.replace(G, max_condition=0.5)
    with pytest.raises(KinematicsError, match="annulus"):
        dataclasses.replace(G, l1_mm=1.0, l2_mm=1.0)


def test_geometry_is_frozen_and_hashable() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        G.l1_mm = 1.0  # type: ignore[misc]
    forward((450.0, 431.4, 480.0), G)  # fills the derived-constant cache
    assert dataclasses.replace(G) == G
    assert hash(G) == hash(dataclasses.replace(G))
    assert [f.name for f in dataclasses.fields(G)][-1] == "max_condition"


def test_kinematics_error_is_a_value_error() -> None:
    assert issubclass(KinematicsError, ValueError)


# --- the hot-path forms (forward_angles, angles handed to the Jacobian, the condition bound) ---


@given(stroke_lengths)
def test_forward_angles_is_forward_and_angles_from_lengths(lengths: Vec3) -> None:
    try:
        expected_point = forward(lengths, G)
    except KinematicsError:
        with pytest.raises(KinematicsError):
            forward_angles(lengths, G)
        return
    point, angles = forward_angles(lengths, G)
    assert point == expected_point
    assert angles == angles_from_lengths(lengths, G)
    assert type(angles) is JointAngles


@given(stroke_lengths, st.tuples(*(st.floats(-200.0, 200.0) for _ in range(3))))
def test_actuator_velocities_with_the_forward_angles_match_the_point_form(
    lengths: Vec3, v: Vec3
) -> None:
    point, angles = forward_angles(lengths, G)
    try:
        expected = actuator_velocities(point, v, G)
    except KinematicsError as exc:
        # The same configurations are refused, for the same reason.
        reason = "cond" if "cond(J_i)" in str(exc) else str(exc)[:20]
        with pytest.raises(KinematicsError, match=re.escape(reason)):
            actuator_velocities(point, v, G, angles)
        return
    scale = 1.0 + max(abs(c) for c in v)
    for got in (
        actuator_velocities(point, v, G, angles),
        actuator_velocities_from_angles(angles, v, G),
    ):
        assert got == pytest.approx(expected, rel=1e-9, abs=1e-9 * scale)


def test_angles_that_do_not_match_the_point_are_refused() -> None:
    point, angles = forward_angles((450.0, 431.4, 480.0), G)
    moved = (point[0], point[1] + 0.01, point[2])
    with pytest.raises(KinematicsError, match="not at the point"):
        actuator_velocities(moved, (10.0, 0.0, 0.0), G, angles)


def test_angles_form_refuses_what_the_point_form_refuses() -> None:
    v = (1.0, 2.0, 3.0)
    with pytest.raises(KinematicsError, match="finite"):
        actuator_velocities_from_angles(JointAngles(math.nan, 0.0, 1.0), v, G)
    with pytest.raises(KinematicsError, match="velocity"):
        actuator_velocities_from_angles(JointAngles(0.3, 0.0, 1.5), (math.inf, 0.0, 0.0), G)
    # The other knee branch and a pedal behind the Y axis are not the mechanism's.
    with pytest.raises(KinematicsError, match="working branch"):
        actuator_velocities_from_angles(JointAngles(0.3, 0.0, -1.5), v, WIDE)
    with pytest.raises(KinematicsError, match="working branch"):
        actuator_velocities_from_angles(JointAngles(2.6, 0.0, 1.5), v, WIDE)
    # Fully stretched: unreachable, as joint_angles says; near the Y axis: β undefined.
    with pytest.raises(KinematicsError, match="unreachable"):
        actuator_velocities_from_angles(JointAngles(0.3, 0.0, 0.0), v, WIDE)
    alpha = math.atan2(G.l1_mm, G.l2_mm)  # l1·cos α = l2·sin α: ρ = 0 with γ = π/2
    with pytest.raises(KinematicsError, match="Y axis"):
        actuator_velocities_from_angles(JointAngles(alpha, 0.0, math.pi / 2), v, WIDE)
    # Near-singular, as the point form: the condition bound of the geometry.
    angles = JointAngles(0.4, 0.0, 0.1)
    tight = dataclasses.replace(WIDE, max_condition=10.0)
    with pytest.raises(KinematicsError, match=r"cond\(J_i\)|singular"):
        actuator_velocities_from_angles(angles, v, tight)
    actuator_velocities_from_angles(JointAngles(0.4, 0.0, math.pi / 2), v, WIDE)


def _random_rows(rng: np.random.Generator) -> kinematics.Rows:
    # Matrices from well conditioned to nearly singular: singular values spread over decades.
    u, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    w, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    s = np.sort(10.0 ** rng.uniform(-3.0, 1.0, size=3))[::-1]
    a, b, c, d, e, f, g, h, i = (float(x) for x in (u @ np.diag(s) @ w.T).ravel())
    return (a, b, c, d, e, f, g, h, i)


def test_the_condition_bound_never_accepts_a_matrix_beyond_the_limit() -> None:
    rng = np.random.default_rng(7)
    accepted = 0
    for _ in range(3000):
        rows = _random_rows(rng)
        limit = float(10.0 ** rng.uniform(0.2, 2.0))
        cond = float(np.linalg.cond(np.array(rows).reshape(3, 3)))
        if kinematics._within_condition(rows, limit * limit):
            accepted += 1
            assert cond <= limit * (1.0 + 1e-12)
        elif cond * 3.0 < limit * (1.0 - 1e-9):
            # The bound over-estimates by at most √3·√3 = 3.
            raise AssertionError(f"bound refused cond {cond} with limit {limit}")
    assert accepted > 300
    assert not kinematics._within_condition((0.0,) * 9, 100.0)
    assert not kinematics._within_condition((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0), 1e6)
    assert not kinematics._within_condition((math.nan, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), 1e6)


@pytest.mark.parametrize("point", [*workspace_points()[::5], (0.0, -700.0, 3.0)])
def test_the_guard_accepts_exactly_the_points_within_the_condition_limit(point: Vec3) -> None:
    # Both forms: the point form (adjugate bound) and the angles form (closed-form bound from
    # J1⁻¹ = ∂F/∂(α, β, γ)); a bound below the true condition number would accept 0.999·cond.
    cond = condition_number(point, WIDE)
    angles = joint_angles(point, WIDE)
    for limit in (cond * 0.999, cond * 1.001, 2.0 * cond, 3.5 * cond):
        geometry = dataclasses.replace(WIDE, max_condition=limit)
        for form in (
            lambda g: actuator_velocities(point, (1.0, 1.0, 1.0), g),
            lambda g: actuator_velocities_from_angles(angles, (1.0, 1.0, 1.0), g),
        ):
            if cond <= limit:
                form(geometry)
            else:
                with pytest.raises(KinematicsError, match=r"cond\(J_i\)"):
                    form(geometry)


def test_the_bound_decides_alone_on_the_reference_workspace() -> None:
    # Over both reference trajectories and 100 mm around them the closed-form bound proves
    # cond(J_i) ≤ 10 everywhere, so the eigenvalue solution is never needed there.
    for point in workspace_points():
        rows = kinematics._jacobian_rows(point, WIDE)
        assert kinematics._within_condition(rows, G.max_condition**2)
