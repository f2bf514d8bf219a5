"""The plan stage of a tick in one compiled call: planner → resume cut → speed cap → Jacobian.

The control loop's steps 6–7 (DESIGN.md §2) turn the pedal's state into actuator velocities:
the FPVC planner (active phase), FPVC with a minimum speed (active-assisted segments) or the
passive planner (warm-up, cool-down, passive segments) gives the desired pedal velocity;
after a spasm only its part along the path is slowed (``resume_factor``); the device's
pedal-speed cap scales the whole; the inverse Jacobian maps it onto the actuators,
from the forward kinematics' joint angles when it is evaluated at the pedal itself. Written
out in the loop, the glue between those calls ran interpreted and boxed every float it
touched; here it is part of the compiled core (``controller.core``), and the planner's tuple
never leaves compiled code. The sums and products are those the loop wrote, in the same order,
so the result is the same to the bit (tests/controller/test_core_compiled.py).

Every function returns ``(actuator velocities mm/s, v_n mm/s, v_t mm/s)`` (the approach only
the velocities) and raises what the planner and the kinematics raise (``PlannerError``,
``TrajectoryError``, ``KinematicsError``).
"""

from __future__ import annotations

import math

from controller.fpvc import (
    Direction,
    FPVCParams,
    PlannedVelocity,
    plan_assisted_velocity,
    plan_passive_velocity,
    plan_velocity,
)
from controller.kinematics import Geometry, JointAngles, Vec3, actuator_velocities
from controller.trajectory import PathPoint, Trajectory

__all__ = ["active_command", "approach_command", "assisted_command", "passive_command"]

PlanOutput = tuple[Vec3, float, float]


def active_command(  # noqa: PLR0917 - the loop's hot path: positional is the cheaper call
    pedal: Vec3,
    angles: JointAngles | None,
    filtered_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction,
    where: PathPoint,
    geometry: Geometry,
    cap_mm_s: float,
    resume_factor: float | None,
) -> PlanOutput:
    """The active phase (FPVC): ``plan_velocity`` at ``pedal`` with the force ``filtered_n``.

    ``where`` is this tick's ``trajectory.locate(pedal)``; ``angles`` the forward kinematics'
    joint angles of ``pedal`` (None: the inverse position kinematics is used); ``cap_mm_s`` the
    device's pedal-speed limit; ``resume_factor`` the speed factor along the path after a spasm
    (None: not slowed).
    """
    desired = plan_velocity(pedal, filtered_n, trajectory, params, direction, located=where)
    return _to_actuators(desired, pedal, angles, geometry, cap_mm_s, resume_factor)


def assisted_command(  # noqa: PLR0917 - the loop's hot path: positional is the cheaper call
    pedal: Vec3,
    angles: JointAngles | None,
    filtered_n: float,
    trajectory: Trajectory,
    params: FPVCParams,
    direction: Direction,
    min_speed_mm_s: float,
    heading: int,
    where: PathPoint,
    geometry: Geometry,
    cap_mm_s: float,
    resume_factor: float | None,
) -> PlanOutput:
    """An active-assisted segment: ``plan_assisted_velocity`` (FPVC never slower than
    ``min_speed_mm_s`` along the path; ``heading``: the CPM shuttle's ±1); the other arguments
    as ``active_command``'s."""
    desired = plan_assisted_velocity(
        pedal, filtered_n, trajectory, params, direction, min_speed_mm_s, cpm_heading=heading,
        located=where,
    )  # fmt: skip
    return _to_actuators(desired, pedal, angles, geometry, cap_mm_s, resume_factor)


def passive_command(  # noqa: PLR0917 - the loop's hot path: positional is the cheaper call
    pedal: Vec3,
    angles: JointAngles | None,
    trajectory: Trajectory,
    speed_mm_s: float,
    direction: Direction,
    params: FPVCParams,
    heading: int,
    where: PathPoint,
    geometry: Geometry,
    cap_mm_s: float,
    resume_factor: float | None,
) -> PlanOutput:
    """A passive phase: ``plan_passive_velocity`` at ``speed_mm_s`` (``heading``: the CPM
    shuttle's ±1); the other arguments as ``active_command``'s."""
    desired = plan_passive_velocity(
        pedal, trajectory, speed_mm_s, direction, params, cpm_heading=heading, located=where
    )
    return _to_actuators(desired, pedal, angles, geometry, cap_mm_s, resume_factor)


def approach_command(  # noqa: PLR0917 - the loop's hot path: positional is the cheaper call
    pedal: Vec3,
    angles: JointAngles | None,
    vx: float,
    vy: float,
    vz: float,
    geometry: Geometry,
    cap_mm_s: float,
) -> Vec3:
    """The approach's pedal velocity (vx, vy, vz) mm/s, capped, onto the actuators."""
    speed_sq = vx * vx + vy * vy + vz * vz
    if speed_sq > cap_mm_s * cap_mm_s:
        scale = cap_mm_s / math.sqrt(speed_sq)
        vx, vy, vz = vx * scale, vy * scale, vz * scale
    return actuator_velocities(pedal, (vx, vy, vz), geometry, angles)


def _to_actuators(  # noqa: PLR0917 - private hot-path helper
    desired: PlannedVelocity,
    pedal: Vec3,
    angles: JointAngles | None,
    geometry: Geometry,
    cap_mm_s: float,
    resume_factor: float | None,
) -> PlanOutput:
    (vx, vy, vz), tangential, v_n, v_t, at = desired
    if resume_factor is not None:
        # After a spasm only the motion along the path slows; the pull to it stays.
        cut = 1.0 - resume_factor
        tx, ty, tz = tangential
        vx -= cut * tx
        vy -= cut * ty
        vz -= cut * tz
        v_t *= resume_factor
    speed_sq = vx * vx + vy * vy + vz * vz
    if speed_sq > cap_mm_s * cap_mm_s:
        scale = cap_mm_s / math.sqrt(speed_sq)
        vx *= scale
        vy *= scale
        vz *= scale
    if at == pedal:
        # At the pedal itself the forward kinematics' angles spare the inverse position.
        planned = actuator_velocities(pedal, (vx, vy, vz), geometry, angles)
    else:
        planned = actuator_velocities(at, (vx, vy, vz), geometry)
    return planned, v_n, v_t
