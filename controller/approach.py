"""The approach: a session's first phase, from wherever the pedal stands to the path's start.

Pure geometry and control law, no I/O (DESIGN.md §7). A session starts wherever the pedal was
left, which may be far from the path; the approach brings it to the path's start point
(``start_point``: P₀ of the line, the top of the circle) along a straight segment in {O-XYZ},
under position control, before the program (warm-up, active FPVC, cool-down) begins.

- ``plan_approach`` builds the segment and its speed profile and proves it runnable: every
  point sampled along it (at most ``SAMPLE_SPACING_MM`` apart, both ends included) must be
  reachable by the inverse kinematics, keep cond(J_i) within the geometry's bound, and keep
  each actuator inside its stroke window less the stroke margin (an actuator that already
  stands inside the margin may only move out of it, as the command limiter allows). A start
  that cannot be reached so is an ``ApproachError`` naming the point and the actuator.
- The speed profile (``SpeedProfile``) is a trapezoid: a gentle ramp at ``ACCEL_MM_S2`` up to
  the approach speed, a cruise, the same ramp down to rest at the start point (a triangle when
  the segment is too short to reach the speed).
- The control law (``ApproachPlan.velocity``) follows the moving reference point P_r(t) of the
  profile: V = ṡ(t)·u + k·(P_r(t) − P), the profile's speed along the segment's unit vector u
  (feed-forward) plus a pull toward the reference (``GAIN_PER_S``). The loop then caps the
  pedal speed and the command limiter bounds the actuators as in every phase.
- ``ApproachTracker`` keeps one session's approach: its running time (ticks the loop ran in
  the phase; a pause stops the clock), the tracking error the safety supervisor judges in
  place of the path error, when the start is reached, when it is overdue, and a fresh plan
  from where the pedal stopped after a pause.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from controller.fpvc import PlannerError
from controller.kinematics import Geometry, KinematicsError, Vec3, condition_number, inverse
from controller.trajectory import Trajectory

DEFAULT_SPEED_MM_S: Final = 30.0
"""Approach speed unless the session sets ``program.approach_speed_mm_s``, mm/s."""

MAX_SPEED_MM_S: Final = 60.0
"""Fastest approach a session may ask for, mm/s (the device's pedal-speed cap also applies)."""

ACCEL_MM_S2: Final = 50.0
"""Ramp of the speed profile, mm/s²: 30 mm/s in 0.6 s, gentle for a resting leg."""

GAIN_PER_S: Final = 2.0
"""Pull toward the reference point, 1/s: a 1 mm lag asks for 2 mm/s back toward it."""

SAMPLE_SPACING_MM: Final = 2.0
"""Largest distance between two points of the segment checked by ``plan_approach``, mm."""

REACHED_MM: Final = 1.0
"""The start counts as reached once the profile has ended and the pedal is this close, mm."""

SETTLE_S: Final = 3.0
"""After the profile's end the pedal has this long to come within ``REACHED_MM``, s."""


class ApproachError(PlannerError):
    """An approach that cannot be run: the text names the point and what it violates."""


def _fmt(p: Vec3) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm"


def start_point(trajectory: Trajectory) -> Vec3:
    """Where a session's path begins, {O-XYZ} mm: P₀ of the line, the top of the circle
    (phase 0.25, seen from +X), where the approach ends and the program starts."""
    return trajectory.point_at(0.25 if trajectory.kind == "circle" else 0.0)


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """A rest-to-rest trapezoidal speed profile over ``length_mm``.

    ``speed_mm_s``: cruise speed (reached only if the segment is long enough);
    ``accel_mm_s2``: the ramp both ways. ``peak_mm_s``, ``ramp_s`` and ``duration_s`` follow.
    """

    length_mm: float
    speed_mm_s: float
    accel_mm_s2: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_mm) and self.length_mm >= 0.0):
            raise ApproachError(f"approach length must be finite and >= 0, got {self.length_mm}")
        for name in ("speed_mm_s", "accel_mm_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ApproachError(f"approach {name} must be finite and > 0, got {value}")

    @property
    def peak_mm_s(self) -> float:
        """Highest speed of the profile, mm/s: the cruise speed, or √(a·L) on a short segment."""
        return min(self.speed_mm_s, math.sqrt(self.accel_mm_s2 * self.length_mm))

    @property
    def ramp_s(self) -> float:
        """Time of each ramp, s."""
        return self.peak_mm_s / self.accel_mm_s2

    @property
    def duration_s(self) -> float:
        """Time from rest at the start to rest at the end, s."""
        peak = self.peak_mm_s
        if peak == 0.0:
            return 0.0
        return self.ramp_s + self.length_mm / peak

    def at(self, t_s: float) -> tuple[float, float]:
        """Distance covered (mm, 0 … length) and speed (mm/s, ≥ 0) at time ``t_s`` (s)."""
        peak = self.peak_mm_s
        a = self.accel_mm_s2
        ramp = peak / a
        total = self.duration_s
        if t_s <= 0.0:
            return 0.0, 0.0
        if t_s >= total:
            return self.length_mm, 0.0
        if t_s < ramp:
            return 0.5 * a * t_s * t_s, a * t_s
        left = total - t_s
        if left < ramp:
            return self.length_mm - 0.5 * a * left * left, a * left
        return 0.5 * peak * ramp + peak * (t_s - ramp), peak


@dataclass(frozen=True, slots=True)
class ApproachPlan:
    """A straight approach from ``from_mm`` to ``to_mm`` ({O-XYZ}, mm) with its profile."""

    from_mm: Vec3
    to_mm: Vec3
    profile: SpeedProfile

    @property
    def length_mm(self) -> float:
        return self.profile.length_mm

    @property
    def duration_s(self) -> float:
        return self.profile.duration_s

    @property
    def unit(self) -> Vec3:
        """Unit vector from ``from_mm`` toward ``to_mm`` (zeros for a segment of no length)."""
        length = self.profile.length_mm
        if length == 0.0:
            return (0.0, 0.0, 0.0)
        f, t = self.from_mm, self.to_mm
        return ((t[0] - f[0]) / length, (t[1] - f[1]) / length, (t[2] - f[2]) / length)

    def reference(self, t_s: float) -> tuple[Vec3, Vec3]:
        """The reference point (mm) and its velocity (mm/s) at time ``t_s`` of the approach."""
        s, speed = self.profile.at(t_s)
        ux, uy, uz = self.unit
        f = self.from_mm
        if s >= self.profile.length_mm:
            point = self.to_mm  # exactly the start, not a rounded sum
        else:
            point = (f[0] + s * ux, f[1] + s * uy, f[2] + s * uz)
        return point, (speed * ux, speed * uy, speed * uz)

    def velocity(
        self, t_s: float, pedal_mm: Vec3, gain_per_s: float = GAIN_PER_S
    ) -> tuple[Vec3, float, float]:
        """The position-control law at time ``t_s``: V = ṡ·u + k·(P_r − P).

        Returns the desired pedal velocity (mm/s, {O-XYZ}), the feed-forward speed ṡ (mm/s) and
        the tracking error |P_r − P| (mm).
        """
        (rx, ry, rz), (fx, fy, fz) = self.reference(t_s)
        ex, ey, ez = rx - pedal_mm[0], ry - pedal_mm[1], rz - pedal_mm[2]
        error = math.sqrt(ex * ex + ey * ey + ez * ez)
        ff = math.sqrt(fx * fx + fy * fy + fz * fz)
        return (fx + gain_per_s * ex, fy + gain_per_s * ey, fz + gain_per_s * ez), ff, error

    def samples(self, spacing_mm: float = SAMPLE_SPACING_MM) -> tuple[Vec3, ...]:
        """Points along the segment at most ``spacing_mm`` apart, both ends included."""
        n = max(1, math.ceil(self.profile.length_mm / spacing_mm))
        f, t = self.from_mm, self.to_mm
        return tuple(
            (
                f[0] + (t[0] - f[0]) * i / n,
                f[1] + (t[1] - f[1]) * i / n,
                f[2] + (t[2] - f[2]) * i / n,
            )
            for i in range(n + 1)
        )


def check_reachable(plan: ApproachPlan, geometry: Geometry, stroke_margin_mm: float) -> None:
    """Prove every sampled point of the approach runnable (see the module docstring).

    Raises:
        ApproachError: naming the first point that is out of reach, near-singular, or needs an
            actuator outside its stroke window less the margin.
    """
    low = geometry.stroke_min_mm + stroke_margin_mm
    high = geometry.stroke_max_mm - stroke_margin_mm
    first: Vec3 | None = None
    where = f"approach from {_fmt(plan.from_mm)} to {_fmt(plan.to_mm)}"
    for point in plan.samples():
        try:
            lengths = inverse(point, geometry)
            cond = condition_number(point, geometry)
        except KinematicsError as exc:
            raise ApproachError(f"{where} leaves the workspace at {_fmt(point)}: {exc}") from exc
        if cond > geometry.max_condition:
            raise ApproachError(
                f"{where} passes near a singularity at {_fmt(point)}: cond(J_i) {cond:.1f} "
                f"above {geometry.max_condition:g}"
            )
        if first is None:
            first = lengths
        for i, length in enumerate(lengths):
            # An actuator already inside the margin may move out of it, never further in.
            lo = min(low, first[i])
            hi = max(high, first[i])
            if not lo <= length <= hi:
                raise ApproachError(
                    f"{where} leaves the actuators' strokes at {_fmt(point)}: actuator {i + 1} "
                    f"needs {length:.1f} mm, outside {lo:.1f}–{hi:.1f} mm (stroke less the "
                    f"{stroke_margin_mm:g} mm margin)"
                )


def plan_approach(
    from_mm: Vec3,
    to_mm: Vec3,
    speed_mm_s: float,
    geometry: Geometry,
    *,
    stroke_margin_mm: float,
    accel_mm_s2: float = ACCEL_MM_S2,
) -> ApproachPlan:
    """The straight approach from the pedal at ``from_mm`` to ``to_mm`` ({O-XYZ}, mm), at
    ``speed_mm_s`` with ramps of ``accel_mm_s2``, proved runnable by ``check_reachable``.

    Raises:
        ApproachError: a non-finite point or speed, or a segment that cannot be run.
    """
    for what, p in (("pedal position", from_mm), ("start point", to_mm)):
        if len(p) != 3 or not all(math.isfinite(c) for c in p):
            raise ApproachError(f"approach {what} must be 3 finite coordinates, got {p!r}")
    from_mm = (float(from_mm[0]), float(from_mm[1]), float(from_mm[2]))
    to_mm = (float(to_mm[0]), float(to_mm[1]), float(to_mm[2]))
    length = math.dist(from_mm, to_mm)
    plan = ApproachPlan(from_mm, to_mm, SpeedProfile(length, speed_mm_s, accel_mm_s2))
    check_reachable(plan, geometry, stroke_margin_mm)
    return plan


class ApproachTracker:
    """One session's approach as the loop runs it.

    The clock counts the ticks the loop ran in the phase (``follow`` once per running tick);
    a tick that does not follow the previous one (the session was paused in between) starts a
    fresh plan from where the pedal stands, with a new ramp from rest.
    """

    def __init__(
        self,
        plan: ApproachPlan,
        period_s: float,
        geometry: Geometry,
        stroke_margin_mm: float,
    ) -> None:
        self.plan = plan
        self.first_plan = plan
        self.period_s = period_s
        self.geometry = geometry
        self.stroke_margin_mm = stroke_margin_mm
        self.ticks = 0
        """Ticks run in the approach (all plans)."""
        self._plan_ticks = 0
        self._last_k: int | None = None

    @property
    def elapsed_s(self) -> float:
        """Time into the current plan, s."""
        return self._plan_ticks * self.period_s

    @property
    def running_s(self) -> float:
        """Running time spent in the approach, s (pauses excluded)."""
        return self.ticks * self.period_s

    def tracking_error_mm(self, pedal_mm: Vec3) -> float:
        """|P_r − P| at the current time of the plan, mm."""
        return math.dist(self.plan.reference(self.elapsed_s)[0], pedal_mm)

    def follow(self, k: int, pedal_mm: Vec3) -> tuple[Vec3, float, float]:
        """The desired pedal velocity of loop tick ``k`` (``ApproachPlan.velocity``); advances
        the clock. Raises ``ApproachError`` when a fresh plan after a pause cannot be run."""
        if self._last_k is not None and k != self._last_k + 1:
            profile = self.plan.profile
            self.plan = plan_approach(
                pedal_mm, self.plan.to_mm, profile.speed_mm_s, self.geometry,
                stroke_margin_mm=self.stroke_margin_mm, accel_mm_s2=profile.accel_mm_s2,
            )  # fmt: skip
            self._plan_ticks = 0
        self._last_k = k
        result = self.plan.velocity(self.elapsed_s, pedal_mm)
        self._plan_ticks += 1
        self.ticks += 1
        return result

    def reached(self, pedal_mm: Vec3) -> bool:
        """The pedal stands within ``REACHED_MM`` of the start, and the profile has ended (or
        the plan was shorter than that from the first: a session begun at its start)."""
        return math.dist(pedal_mm, self.plan.to_mm) <= REACHED_MM and (
            self.elapsed_s >= self.plan.duration_s or self.first_plan.length_mm <= REACHED_MM
        )

    def overdue(self) -> bool:
        """``SETTLE_S`` have passed since the profile's end without reaching the start."""
        return self.elapsed_s >= self.plan.duration_s + SETTLE_S


__all__ = [
    "ACCEL_MM_S2",
    "DEFAULT_SPEED_MM_S",
    "GAIN_PER_S",
    "MAX_SPEED_MM_S",
    "REACHED_MM",
    "SAMPLE_SPACING_MM",
    "SETTLE_S",
    "ApproachError",
    "ApproachPlan",
    "ApproachTracker",
    "SpeedProfile",
    "check_reachable",
    "plan_approach",
    "start_point",
]
