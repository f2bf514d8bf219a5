"""The command limiter of the control loop's tick (step 8, DESIGN.md §2): speed, acceleration
and stroke limits on the planned actuator velocities, in plain floats.

Its own module so that the per-tick pure core (kinematics, trajectory, FPVC, limiter,
supervisor) can be compiled ahead of time; ``controller.loop`` re-exports both names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from controller.device import DeviceConfig
from controller.kinematics import Vec3
from controller.safety import SupervisorFlags

_F_LIMITED: Final = int(SupervisorFlags.COMMAND_LIMITED)
_F_STROKE: Final = int(SupervisorFlags.STROKE_GUARD)


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """The command limiter's bounds for one period, as plain floats.

    ``speed_mm_s``: actuator speed cap; ``step_mm_s``: largest change of a command per tick
    (acceleration cap × period); ``soft_lo_mm``/``soft_hi_mm``: the stroke window less the
    stroke margin; ``brake_2a_mm_s2``: 2·a of the braking profile toward a stroke end, with a
    = half the acceleration cap (the other half is headroom for the actuators' lag);
    ``guard_from_mm``: the room beyond which even the speed cap passes that profile untouched.
    """

    speed_mm_s: float
    step_mm_s: float
    soft_lo_mm: float
    soft_hi_mm: float
    brake_2a_mm_s2: float
    guard_from_mm: float
    clear_lo_mm: float = -math.inf
    clear_hi_mm: float = math.inf
    """Lengths within [clear_lo_mm, clear_hi_mm] are farther than ``guard_from_mm`` from both
    margins (set by ``for_device``; the defaults make every length look near an end)."""

    @classmethod
    def for_device(cls, device: DeviceConfig, period_s: float) -> CommandLimits:
        limits = device.limits
        geometry = device.geometry
        soft_lo_mm = geometry.stroke_min_mm + limits.stroke_margin_mm
        soft_hi_mm = geometry.stroke_max_mm - limits.stroke_margin_mm
        guard_from_mm = limits.max_actuator_speed_mm_s**2 / limits.max_actuator_accel_mm_s2
        return cls(
            speed_mm_s=limits.max_actuator_speed_mm_s,
            step_mm_s=limits.max_actuator_accel_mm_s2 * period_s,
            soft_lo_mm=soft_lo_mm,
            soft_hi_mm=soft_hi_mm,
            brake_2a_mm_s2=limits.max_actuator_accel_mm_s2,
            guard_from_mm=guard_from_mm,
            # A hair inside, so that rounding never clears a length the test below would not.
            clear_lo_mm=soft_lo_mm + guard_from_mm * (1.0 + 1e-9),
            clear_hi_mm=soft_hi_mm - guard_from_mm * (1.0 + 1e-9),
        )


def _stroke_guard(v: float, length: float, bounds: CommandLimits) -> float:
    if v < 0.0:
        room = length - bounds.soft_lo_mm
        allowed = math.sqrt(bounds.brake_2a_mm_s2 * room) if room > 0.0 else 0.0
        return -allowed if -v > allowed else v
    room = bounds.soft_hi_mm - length
    allowed = math.sqrt(bounds.brake_2a_mm_s2 * room) if room > 0.0 else 0.0
    return allowed if v > allowed else v


def limit_command(
    planned_mm_s: Vec3, previous_mm_s: Vec3, lengths_mm: Vec3, bounds: CommandLimits
) -> tuple[Vec3, int]:
    """Limit a planned actuator command (mm/s) for the next tick.

    1. Speed: if any actuator exceeds the cap, all three are scaled by the same factor, so the
       pedal keeps its direction and only slows.
    2. Acceleration: the change from ``previous_mm_s`` is scaled, again jointly, to at most
       ``step_mm_s`` per actuator; this is also what ramps every controlled stop to rest.
    3. Stroke: toward a stroke end, an actuator at ``lengths_mm`` gets at most √(2·a·room) with
       room its distance to the margin, so it can still stop there; at or beyond the margin it
       is never commanded further in (motion back out is always allowed).

    Returns the command and ``SupervisorFlags`` bits (COMMAND_LIMITED, STROKE_GUARD) as an int.
    """
    flags = 0
    p1, p2, p3 = planned_mm_s
    cap = bounds.speed_mm_s
    # The chained comparisons only pick the rare ticks that need the exact test below.
    if not (-cap <= p1 <= cap and -cap <= p2 <= cap and -cap <= p3 <= cap):
        biggest = max(abs(p1), abs(p2), abs(p3))
        if biggest > cap:
            scale = cap / biggest
            p1 *= scale
            p2 *= scale
            p3 *= scale
            flags |= _F_LIMITED
    c1, c2, c3 = previous_mm_s
    d1, d2, d3 = p1 - c1, p2 - c2, p3 - c3
    step = bounds.step_mm_s
    if not (-step <= d1 <= step and -step <= d2 <= step and -step <= d3 <= step):
        biggest = max(abs(d1), abs(d2), abs(d3))
        if biggest > step:
            scale = step / biggest
            p1 = c1 + d1 * scale
            p2 = c2 + d2 * scale
            p3 = c3 + d3 * scale
            flags |= _F_LIMITED
    # Far from both ends no command can need braking within one tick's worth of room.
    l1, l2, l3 = lengths_mm
    clear_lo = bounds.clear_lo_mm
    clear_hi = bounds.clear_hi_mm
    if (
        clear_lo <= l1 <= clear_hi and clear_lo <= l2 <= clear_hi and clear_lo <= l3 <= clear_hi
    ):  # the common case: one chained test per actuator
        return (p1, p2, p3), flags
    near = bounds.guard_from_mm
    lo = bounds.soft_lo_mm
    hi = bounds.soft_hi_mm
    if (
        l1 - lo < near or hi - l1 < near
        or l2 - lo < near or hi - l2 < near
        or l3 - lo < near or hi - l3 < near
    ):  # fmt: skip
        # A cleared actuator's guard is a no-op (its √(2a·room) exceeds the speed cap).
        g1 = p1 if clear_lo <= l1 <= clear_hi else _stroke_guard(p1, l1, bounds)
        g2 = p2 if clear_lo <= l2 <= clear_hi else _stroke_guard(p2, l2, bounds)
        g3 = p3 if clear_lo <= l3 <= clear_hi else _stroke_guard(p3, l3, bounds)
        if g1 != p1 or g2 != p2 or g3 != p3:
            flags |= _F_STROKE
            p1, p2, p3 = g1, g2, g3
    return (p1, p2, p3), flags


__all__ = ["CommandLimits", "limit_command"]
