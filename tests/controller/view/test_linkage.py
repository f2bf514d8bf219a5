"""The drawn linkage agrees with the kinematics it illustrates."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.kinematics import (
    DEFAULT_GEOMETRY,
    Geometry,
    JointAngles,
    KinematicsError,
    Vec3,
    actuator_lengths,
    inverse,
    joint_angles,
    pedal_position,
)
from controller.view.linkage import actuator_mounts, linkage_from_lengths, linkage_points


def _dist(p: Vec3, q: Vec3) -> float:
    return math.dist(p, q)


def _sub(p: Vec3, q: Vec3) -> Vec3:
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _dot(p: Vec3, q: Vec3) -> float:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def _reachable_angles(alpha: float, beta: float, gamma: float, geometry: Geometry) -> JointAngles:
    angles = JointAngles(alpha, beta, gamma)
    try:
        actuator_lengths(angles, geometry)
    except KinematicsError:
        assume(False)
    return angles


angle_alpha = st.floats(min_value=-1.2, max_value=1.2)
angle_beta = st.floats(min_value=-0.6, max_value=0.6)
angle_gamma = st.floats(min_value=0.05, max_value=math.pi - 0.05)


# The default links with the stroke window opened up, so that every angle set is "reachable"
# and the whole angle box is exercised; the next test keeps the real window.
WIDE_DEFAULT = dataclasses.replace(DEFAULT_GEOMETRY, stroke_min_mm=1.0, stroke_max_mm=5000.0)


@settings(max_examples=300, deadline=None)
@given(angle_alpha, angle_beta, angle_gamma)
def test_mount_distances_equal_actuator_lengths(alpha: float, beta: float, gamma: float) -> None:
    angles = _reachable_angles(alpha, beta, gamma, WIDE_DEFAULT)
    lengths = actuator_lengths(angles, WIDE_DEFAULT)
    points = linkage_points(angles, WIDE_DEFAULT)
    for (base_end, rod_end), length in zip(actuator_mounts(points), lengths, strict=True):
        assert _dist(base_end, rod_end) == pytest.approx(length, abs=1e-9)
    assert points.f == pytest.approx(pedal_position(angles, WIDE_DEFAULT), abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(min_value=-120.0, max_value=120.0),
    st.floats(min_value=-850.0, max_value=-550.0),
    st.floats(min_value=200.0, max_value=650.0),
)
def test_default_workspace_mounts_match(x: float, y: float, z: float) -> None:
    # Pedal points around both reference trajectories, with the real stroke window.
    try:
        angles = joint_angles((x, y, z), DEFAULT_GEOMETRY)
        lengths = actuator_lengths(angles, DEFAULT_GEOMETRY)
    except KinematicsError:
        assume(False)
        raise
    points = linkage_points(angles, DEFAULT_GEOMETRY)
    for (base_end, rod_end), length in zip(actuator_mounts(points), lengths, strict=True):
        assert _dist(base_end, rod_end) == pytest.approx(length, abs=1e-9)
    assert points.f == pytest.approx((x, y, z), abs=1e-6)


# A geometry with every offset distinct and non-zero, so that a swapped or mis-signed offset
# cannot cancel out by symmetry.
SKEWED = Geometry(
    l1_mm=600.0,
    l2_mm=500.0,
    l_ob_mm=260.0,
    a1_mm=330.0,
    b1_mm=210.0,
    a2_mm=310.0,
    b2_mm=70.0,
    m1_mm=420.0,
    a3_mm=65.0,
    m2_mm=170.0,
    b3_mm=35.0,
    stroke_min_mm=50.0,
    stroke_max_mm=2000.0,
)


@settings(max_examples=300, deadline=None)
@given(angle_alpha, angle_beta, angle_gamma)
def test_skewed_geometry_mounts_match(alpha: float, beta: float, gamma: float) -> None:
    angles = _reachable_angles(alpha, beta, gamma, SKEWED)
    lengths = actuator_lengths(angles, SKEWED)
    points = linkage_points(angles, SKEWED)
    for (base_end, rod_end), length in zip(actuator_mounts(points), lengths, strict=True):
        assert _dist(base_end, rod_end) == pytest.approx(length, abs=1e-9)
    assert points.f == pytest.approx(pedal_position(angles, SKEWED), abs=1e-9)


def test_link_lengths_and_offsets_are_the_geometry() -> None:
    g = SKEWED
    points = linkage_points(JointAngles(0.3, -0.2, 1.1), g)
    assert _dist(points.o, points.d) == pytest.approx(g.l1_mm)
    assert _dist(points.d, points.f) == pytest.approx(g.l2_mm)
    assert _dist(points.o, points.b) == pytest.approx(g.l_ob_mm)
    assert _dist(points.o, points.a1) == pytest.approx(g.a1_mm)
    assert _dist(points.o, points.a2) == pytest.approx(g.a2_mm)
    assert _dist(points.b, points.b1) == pytest.approx(g.b1_mm)
    assert _dist(points.b, points.b2) == pytest.approx(g.b2_mm)
    assert _dist(points.c, points.d) == pytest.approx(g.m1_mm)
    assert _dist(points.c, points.c3) == pytest.approx(g.a3_mm)
    assert _dist(points.c1, points.d) == pytest.approx(g.m2_mm)
    assert _dist(points.c1, points.c2) == pytest.approx(g.b3_mm)


def test_elbow_offsets_point_inside_the_knee() -> None:
    # Inside the elbow: C3 lies on F's side of the line OD, C2 on O's side of the line DF.
    points = linkage_points(JointAngles(0.4, 0.1, 1.3), DEFAULT_GEOMETRY)

    def side(p: Vec3, q: Vec3, r: Vec3, s: Vec3) -> float:
        # Sign of (s − p) across line pq, within the plane of p, q and r.
        u = _sub(q, p)
        w = _sub(r, p)
        k = _dot(w, u) / _dot(u, u)
        perp_w = (w[0] - k * u[0], w[1] - k * u[1], w[2] - k * u[2])
        return _dot(_sub(s, p), perp_w)

    assert side(points.o, points.d, points.f, points.c3) > 0.0
    assert side(points.d, points.f, points.o, points.c2) > 0.0


def test_sagittal_points_stay_in_the_plane_x_zero() -> None:
    points = linkage_points(joint_angles((0.0, -670.0, 470.0), DEFAULT_GEOMETRY), DEFAULT_GEOMETRY)
    for name in ("o", "a1", "b", "b1", "c", "c3", "d", "c1", "c2", "f"):
        assert getattr(points, name)[0] == pytest.approx(0.0, abs=1e-9), name


def test_from_lengths_round_trips_a_pedal_point() -> None:
    target = (0.0, -720.0, 215.0)
    points = linkage_from_lengths(inverse(target, DEFAULT_GEOMETRY), DEFAULT_GEOMETRY)
    assert points.f == pytest.approx(target, abs=1e-6)


def test_from_lengths_rejects_lengths_outside_the_stroke() -> None:
    with pytest.raises(KinematicsError, match="actuator 2"):
        linkage_from_lengths((450.0, 900.0, 450.0), DEFAULT_GEOMETRY)


def test_non_finite_angles_are_refused() -> None:
    with pytest.raises(ValueError, match="finite"):
        linkage_points(JointAngles(math.nan, 0.0, 1.0), DEFAULT_GEOMETRY)
