"""The leg model (controller/leg.py) against independent geometry, and the session's ROM checks
(controller/session.py: the path and the approach refused with the joint, angle and place)."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.device import load_default_device
from controller.leg import (
    LegError,
    LegModel,
    RomLimits,
    default_ankle_offset_mm,
    default_hip_mm,
    default_leg_lengths_mm,
    estimate_angles,
    knee_and_ankle,
    pedal_of,
    rom_violation,
    solve,
)
from controller.session import LegSpec, RomSpec, SessionLimitError, SessionSpec
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

DEVICE = load_default_device()
SEAT = DEVICE.seat
TABLE_2 = ((1720.0, 430.0, 400.0), (1670.0, 405.0, 385.0), (1690.0, 415.0, 400.0))
"""The paper's subjects: height, thigh, calf, mm."""


def seated_leg(height_mm: float, thigh_mm: float, calf_mm: float) -> LegModel:
    assert SEAT is not None
    hip = default_hip_mm(height_mm, SEAT.hip_y_mm, SEAT.surface_z_mm)
    offset = default_ankle_offset_mm(height_mm)
    return LegModel(thigh_mm, calf_mm, hip[0], hip[1], offset[0], offset[1])


def leg_spec(height_mm: float = 1720.0, thigh_mm: float = 430.0, calf_mm: float = 400.0,
             **rom: float) -> LegSpec:  # fmt: skip
    model = seated_leg(height_mm, thigh_mm, calf_mm)
    return LegSpec(
        thigh_mm=thigh_mm, calf_mm=calf_mm, hip_mm=(model.hip_y_mm, model.hip_z_mm),
        ankle_offset_mm=(model.ankle_offset_y_mm, model.ankle_offset_z_mm), rom=RomSpec(**rom),
    )  # fmt: skip


def by_circle_intersection(y: float, z: float, leg: LegModel) -> tuple[float, float]:
    """Independent: intersect the thigh's circle about the hip with the calf's about the
    ankle, take the intersection in front of/above the hip→ankle line (cross product > 0), and
    read the angles off the two link vectors with atan2."""
    hy, hz = leg.hip_y_mm, leg.hip_z_mm
    ay, az = y + leg.ankle_offset_y_mm, z + leg.ankle_offset_z_mm
    d = math.hypot(ay - hy, az - hz)
    a = (leg.thigh_mm**2 - leg.calf_mm**2 + d * d) / (2 * d)
    h = math.sqrt(max(leg.thigh_mm**2 - a * a, 0.0))
    my, mz = hy + a * (ay - hy) / d, hz + a * (az - hz) / d
    candidates = [
        (my - h * (az - hz) / d, mz + h * (ay - hy) / d),
        (my + h * (az - hz) / d, mz - h * (ay - hy) / d),
    ]
    (ky, kz), = [
        (cy, cz) for cy, cz in candidates
        if (ay - hy) * (cz - hz) - (az - hz) * (cy - hy) >= 0.0
    ][:1]  # fmt: skip
    thigh = (ky - hy, kz - hz)
    calf = (ay - ky, az - kz)
    hip = math.degrees(math.atan2(thigh[0], -thigh[1]))  # from −Z toward +Y
    cross = thigh[0] * calf[1] - thigh[1] * calf[0]
    dot = thigh[0] * calf[0] + thigh[1] * calf[1]
    knee = -math.degrees(math.atan2(cross, dot))  # calf turned clockwise = flexion
    return hip, knee


def test_standing_and_seated_poses() -> None:
    leg = LegModel(430.0, 400.0, 0.0, 0.0)
    hip, knee = solve(0.0, -830.0, leg)  # hanging straight down
    assert hip == pytest.approx(0.0, abs=1e-9) and knee == pytest.approx(0.0, abs=1e-6)
    # Thigh horizontal forward, calf straight down: hip 90°, knee 90°.
    hip, knee = solve(430.0, -400.0, leg)
    assert hip == pytest.approx(90.0) and knee == pytest.approx(90.0)
    # Foot behind the hip, thigh straight down, calf horizontal backward: hip 0°, knee 90°.
    hip, knee = solve(-400.0, -430.0, leg)
    assert hip == pytest.approx(0.0, abs=1e-9) and knee == pytest.approx(90.0)


def test_the_knee_flexes_and_never_hyperextends() -> None:
    # Both pedal positions have a mirror solution bent backward; the model takes the flexed
    # one: the knee in front of the hip→ankle line, knee angle ≥ 0.
    leg = LegModel(430.0, 400.0, 0.0, 0.0)
    for y, z in ((300.0, -500.0), (-200.0, -700.0), (600.0, -100.0)):
        hip, knee = solve(y, z, leg)
        ky, kz, _, _ = knee_and_ankle(hip, knee, leg)
        assert knee > 0.0
        assert y * kz - z * ky > 0.0  # the knee is counter-clockwise of hip→ankle


@settings(max_examples=300, deadline=None)
@given(
    st.floats(200.0, 600.0), st.floats(200.0, 600.0),
    st.floats(-1.0, 1.0), st.floats(0.05, 0.999),
    st.tuples(st.floats(-80.0, 80.0), st.floats(-80.0, 80.0)),
)  # fmt: skip
def test_law_of_cosines_agrees_with_circle_intersection(
    thigh: float, calf: float, direction: float, reach: float, offset: tuple[float, float]
) -> None:
    off_y, off_z = offset
    leg = LegModel(thigh, calf, -1050.0, 930.0, off_y, off_z)
    low, high = abs(thigh - calf), thigh + calf
    r = low + (high - low) * reach
    assume(r > 1.0 and r - low > 1e-3 * high and high - r > 1e-3 * high)
    angle = math.pi * direction
    y = leg.hip_y_mm + r * math.cos(angle) - off_y
    z = leg.hip_z_mm + r * math.sin(angle) - off_z
    hip, knee = solve(y, z, leg)
    hip2, knee2 = by_circle_intersection(y, z, leg)
    assert knee == pytest.approx(knee2, abs=1e-6)
    assert math.remainder(hip - hip2, 360.0) == pytest.approx(0.0, abs=1e-6)
    assert 0.0 <= knee <= 180.0 and -180.0 < hip <= 180.0


@settings(max_examples=300, deadline=None)
@given(st.floats(-60.0, 150.0), st.floats(0.5, 170.0), st.floats(250.0, 550.0))
def test_round_trip_through_forward_kinematics(hip: float, knee: float, thigh: float) -> None:
    leg = LegModel(thigh, 400.0, -1050.0, 930.0, 0.0, 66.0)
    y, z = pedal_of(hip, knee, leg)
    hip2, knee2 = solve(y, z, leg)
    assert hip2 == pytest.approx(hip, abs=1e-6) and knee2 == pytest.approx(knee, abs=1e-6)
    ky, kz, ay, az = knee_and_ankle(hip, knee, leg)
    assert math.hypot(ky - leg.hip_y_mm, kz - leg.hip_z_mm) == pytest.approx(thigh)
    assert math.hypot(ay - ky, az - kz) == pytest.approx(400.0)


def test_out_of_reach_is_refused_by_solve_and_clamped_per_tick() -> None:
    leg = LegModel(430.0, 400.0, 0.0, 0.0)
    with pytest.raises(LegError, match="beyond the leg's reach 830 mm"):
        solve(0.0, -900.0, leg)
    with pytest.raises(LegError, match="nearer than the folded leg's 30 mm"):
        solve(0.0, -10.0, leg)
    with pytest.raises(LegError, match="not finite"):
        solve(math.nan, 0.0, leg)
    assert estimate_angles(0.0, -900.0, leg) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert estimate_angles(0.0, -10.0, leg)[1] == pytest.approx(180.0)


def test_bad_models_and_limits_are_refused() -> None:
    with pytest.raises(LegError, match="thigh_mm and calf_mm must be > 0"):
        LegModel(0.0, 400.0, 0.0, 0.0)
    with pytest.raises(LegError, match="hip_y_mm must be finite"):
        LegModel(430.0, 400.0, math.inf, 0.0)
    with pytest.raises(LegError, match="knee_flexion_deg must be above knee_extension_deg"):
        RomLimits(knee_flexion_deg=10.0, knee_extension_deg=20.0)
    with pytest.raises(ValueError, match="hip_flexion_deg must be above"):
        RomSpec(hip_flexion_deg=0.0, hip_extension_deg=-10.0)


def test_rom_violation_names_the_joint_and_respects_the_margin() -> None:
    limits = RomLimits()
    assert rom_violation(119.9, 134.9, limits) is None
    assert rom_violation(-29.9, 0.1, limits) is None
    v = rom_violation(121.0, 50.0, limits)
    assert v is not None and v.describe() == "hip flexion 121.0° beyond the limit 120°"
    v = rom_violation(-31.0, 50.0, limits)
    assert v is not None and (v.joint, v.limit, v.limit_deg) == ("hip", "hip_extension_deg", -30)
    v = rom_violation(60.0, 136.0, limits)
    assert v is not None and v.describe() == "knee flexion 136.0° beyond the limit 135°"
    assert rom_violation(60.0, 139.0, limits, margin_deg=5.0) is None
    assert rom_violation(60.0, 141.0, limits, margin_deg=5.0) is not None


def test_default_lengths_follow_winter() -> None:
    thigh, calf = default_leg_lengths_mm(1700.0)
    assert (thigh, calf) == pytest.approx((416.5, 418.2))
    assert default_ankle_offset_mm(1700.0) == pytest.approx((0.0, 66.3))


@pytest.mark.parametrize(("height", "thigh", "calf"), TABLE_2)
def test_the_paper_subjects_sit_within_the_default_limits_on_both_paths(
    height: float, thigh: float, calf: float
) -> None:
    leg = seated_leg(height, thigh, calf)
    for path in (DEFAULT_CIRCLE, DEFAULT_LINE):
        for point in path.sample(360):
            hip, knee = solve(point[1], point[2], leg)
            assert rom_violation(hip, knee, RomLimits()) is None
            assert 45.0 < hip < 115.0 and 20.0 < knee < 125.0  # a seated cycling posture


def motomed(**overrides: object) -> SessionSpec:
    data: dict[str, object] = {"session_id": "s", "mode": "motomed", "duration_s": 60.0}
    data.update(overrides)
    return SessionSpec.model_validate(data)


def test_a_path_beyond_the_range_is_refused_with_joint_angle_and_place() -> None:
    motomed(leg=leg_spec()).validate_for(DEVICE)
    with pytest.raises(SessionLimitError) as caught:
        motomed(leg=leg_spec(knee_flexion_deg=100.0)).validate_for(DEVICE)
    assert caught.value.field == "trajectory"
    message = str(caught.value)
    assert "knee flexion" in message and "beyond the limit 100°" in message
    assert "% of the path, pedal at (0.0, " in message
    # The angle quoted is the model's angle at the point quoted.
    at = message.split("pedal at (")[1].split(")", maxsplit=1)[0]
    _, y, z = (float(c) for c in at.split(", "))
    angle = float(message.split("knee flexion ")[1].split("°", maxsplit=1)[0])
    assert solve(y, z, leg_spec().model())[1] == pytest.approx(angle, abs=0.05)
    assert angle == pytest.approx(114.3, abs=0.1)  # the worst point: the path's most flexion
    with pytest.raises(SessionLimitError, match="hip extension"):
        motomed(leg=leg_spec(hip_extension_deg=-85.0)).validate_for(DEVICE)


def test_an_unreachable_path_for_the_leg_is_refused() -> None:
    with pytest.raises(SessionLimitError, match="beyond the leg's reach"):
        motomed(leg=leg_spec(height_mm=1720.0, thigh_mm=250.0, calf_mm=250.0)).validate_for(DEVICE)


def test_an_approach_beyond_the_range_is_refused() -> None:
    spec = motomed(leg=leg_spec(knee_flexion_deg=118.0))
    spec.validate_for(DEVICE)  # the path itself stays within 118°
    near = (0.0, -720.0, 640.0)  # the pedal parked up toward the seat: knee 122°
    with pytest.raises(SessionLimitError) as caught:
        spec.plan_approach(DEVICE, near)
    message = str(caught.value)
    assert caught.value.field == "trajectory"
    assert message.startswith("trajectory: knee flexion")
    assert "on the approach to the path's start, 0 mm of its" in message
    # Without a leg the same approach is planned.
    motomed().plan_approach(DEVICE, near)
