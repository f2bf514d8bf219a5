"""Reference trajectories of the pedal: the MOTomed circle and the CPM line (DESIGN.md §5).

All points and vectors are in {O-XYZ}, millimetres. Both trajectories answer the same questions
about a pedal point P (the ``Trajectory`` protocol):

- ``closest_point(P)``: the foot of the perpendicular from P on the path (for the line, on the
  infinite line: the normal pull is perpendicular; the CPM segment ends [0, length_mm] are the
  planner's business, using ``along_mm``);
- ``tangent(P)``: the unit tangent there, in the positive direction (circle: counter-clockwise
  seen from the tip of its normal — for the default normal +X, turning +Y toward +Z; line: +d);
- ``signed_error(P)``: the signed in-plane distance, mm (circle: ρ − R, positive outside;
  line: positive below); ``distance_mm(P)`` is the full 3-D distance |P − closest_point(P)|,
  which also counts a drift out of the path's plane;
- ``phase(P)``, ``along_mm(P)``: where P is along the path.

``locate(P)`` returns all of them from one projection, for the control tick. Hot-path methods
use plain floats. Undefined cases (P on the circle's axis, a non-finite P) raise
``TrajectoryError``; no method returns a NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final, Literal, NamedTuple, Protocol

from controller.kinematics import Vec3

TrajectoryKind = Literal["circle", "line"]

AXIS_EPS_MM: Final = 1e-6
"""A point closer than this to the circle's axis has no defined closest point (mm)."""

TWO_PI: Final = 2.0 * math.pi


class TrajectoryError(ValueError):
    """A degenerate trajectory definition, or a point where a path quantity is undefined."""


class PathPoint(NamedTuple):
    """Everything the control tick needs about a pedal point relative to a path.

    closest_mm: the closest path point, mm. tangent: unit positive tangent there.
    signed_error_mm: as ``signed_error``, mm. distance_mm: |P − closest|, mm.
    phase: as ``phase``, in [0, 1) (line: [0, 1]). along_mm: as ``along_mm``, mm.

    ``locate`` builds it with ``tuple.__new__``: a NamedTuple's own ``__new__`` is interpreted
    Python, a frame the compiled core would pay for on every tick.
    """

    closest_mm: Vec3
    tangent: Vec3
    signed_error_mm: float
    distance_mm: float
    phase: float
    along_mm: float


class Trajectory(Protocol):
    """A reference path for the pedal (see the module docstring for the conventions)."""

    @property
    def kind(self) -> TrajectoryKind: ...

    @property
    def length_mm(self) -> float: ...

    def closest_point(self, p: Vec3) -> Vec3: ...

    def tangent(self, p: Vec3) -> Vec3: ...

    def signed_error(self, p: Vec3) -> float: ...

    def distance_mm(self, p: Vec3) -> float: ...

    def phase(self, p: Vec3) -> float: ...

    def along_mm(self, p: Vec3) -> float: ...

    def locate(self, p: Vec3) -> PathPoint: ...

    def point_at(self, phase: float) -> Vec3: ...

    def sample(self, n: int) -> tuple[Vec3, ...]: ...


def _finite_vec(value: Vec3, what: str) -> Vec3:
    if len(value) != 3:
        raise TrajectoryError(f"{what} must have 3 coordinates, got {value!r}")
    x, y, z = (float(c) for c in value)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise TrajectoryError(f"{what} must be finite, got {value!r}")
    return (x, y, z)


def _unit(value: Vec3, what: str) -> Vec3:
    x, y, z = _finite_vec(value, what)
    norm = math.sqrt(x * x + y * y + z * z)
    if norm < 1e-12:
        raise TrajectoryError(f"{what} must not be the zero vector, got {value!r}")
    return (x / norm, y / norm, z / norm)


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _positive_length(value: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TrajectoryError(f"{what} must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0.0):
        raise TrajectoryError(f"{what} must be a finite length > 0 mm, got {value}")
    return float(value)


def _fmt(p: Vec3) -> str:
    return f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm"


def _check_samples(n: int, smallest: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < smallest:
        raise TrajectoryError(f"sample count must be an integer ≥ {smallest}, got {n!r}")


@dataclass(frozen=True, slots=True)
class Circle:
    """The MOTomed path: a circle of radius ``radius_mm`` about ``center`` in the plane normal to
    ``normal`` (stored normalised).

    Phase 0 is the point of the circle furthest along the reference direction u, the unit
    projection of +Y on the circle's plane (+Z if the normal is along Y); phase grows
    counter-clockwise seen from the tip of the normal, i.e. toward v = normal × u. For the default
    normal +X: u = +Y, v = +Z, phase 0.25 at the top.

    Raises:
        TrajectoryError: a non-finite centre, a radius that is not a positive length, or a zero
            normal.
    """

    center: Vec3
    radius_mm: float
    normal: Vec3 = (1.0, 0.0, 0.0)
    _u: Vec3 = field(init=False, repr=False, compare=False)
    _v: Vec3 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _finite_vec(self.center, "circle center"))
        object.__setattr__(self, "radius_mm", _positive_length(self.radius_mm, "circle radius_mm"))
        n = _unit(self.normal, "circle normal")
        object.__setattr__(self, "normal", n)
        reference = (0.0, 1.0, 0.0) if abs(n[1]) < 0.9 else (0.0, 0.0, 1.0)
        dot = reference[0] * n[0] + reference[1] * n[1] + reference[2] * n[2]
        u = _unit(
            (reference[0] - dot * n[0], reference[1] - dot * n[1], reference[2] - dot * n[2]),
            "circle reference direction",
        )
        object.__setattr__(self, "_u", u)
        object.__setattr__(self, "_v", _cross(n, u))

    @property
    def kind(self) -> Literal["circle"]:
        return "circle"

    @property
    def length_mm(self) -> float:
        """Circumference 2πR, mm."""
        return TWO_PI * self.radius_mm

    def _radial(self, p: Vec3) -> tuple[float, float, float]:
        """In-plane coordinates (along u, along v) of P − C and the in-plane radius ρ, mm."""
        cx, cy, cz = self.center
        wx = p[0] - cx
        wy = p[1] - cy
        wz = p[2] - cz
        u = self._u
        v = self._v
        cu = wx * u[0] + wy * u[1] + wz * u[2]
        cv = wx * v[0] + wy * v[1] + wz * v[2]
        rho = math.sqrt(cu * cu + cv * cv)
        if not rho >= AXIS_EPS_MM:
            if not math.isfinite(rho):
                raise TrajectoryError(f"pedal point must be finite, got {p!r}")
            raise TrajectoryError(
                f"point {_fmt(p)} is on the circle's axis: its closest point, tangent and phase "
                "are undefined"
            )
        return cu, cv, rho

    def locate(self, p: Vec3) -> PathPoint:
        """Closest point, tangent, signed error, distance, phase and arc length of a point at once.

        Args:
            p: pedal point, mm.

        Returns:
            the PathPoint (see the class and module docstrings for each quantity).

        Raises:
            TrajectoryError: p is not finite or lies on the circle's axis.
        """
        cu, cv, rho = self._radial(p)
        radius = self.radius_mm
        cos_t = cu / rho
        sin_t = cv / rho
        u = self._u
        v = self._v
        cx, cy, cz = self.center
        closest = (
            cx + radius * (cos_t * u[0] + sin_t * v[0]),
            cy + radius * (cos_t * u[1] + sin_t * v[1]),
            cz + radius * (cos_t * u[2] + sin_t * v[2]),
        )
        tangent = (
            cos_t * v[0] - sin_t * u[0],
            cos_t * v[1] - sin_t * u[1],
            cos_t * v[2] - sin_t * u[2],
        )
        dx = p[0] - closest[0]
        dy = p[1] - closest[1]
        dz = p[2] - closest[2]
        phase = _wrap_phase(math.atan2(cv, cu) / TWO_PI)
        distance = math.sqrt(dx * dx + dy * dy + dz * dz)
        along = phase * TWO_PI * radius
        return tuple.__new__(PathPoint, (closest, tangent, rho - radius, distance, phase, along))

    def closest_point(self, p: Vec3) -> Vec3:
        """The circle point nearest to p (the foot of the perpendicular), mm."""
        return self.locate(p).closest_mm

    def tangent(self, p: Vec3) -> Vec3:
        """Unit counter-clockwise tangent at the closest point (dimensionless)."""
        cu, cv, rho = self._radial(p)
        u = self._u
        v = self._v
        cos_t = cu / rho
        sin_t = cv / rho
        return (
            cos_t * v[0] - sin_t * u[0],
            cos_t * v[1] - sin_t * u[1],
            cos_t * v[2] - sin_t * u[2],
        )

    def signed_error(self, p: Vec3) -> float:
        """In-plane signed error ρ − R, mm: positive outside the circle (|P − C| − R in-plane)."""
        return self._radial(p)[2] - self.radius_mm

    def distance_mm(self, p: Vec3) -> float:
        """Full 3-D distance from p to the circle, mm (≥ |signed_error|)."""
        return self.locate(p).distance_mm

    def phase(self, p: Vec3) -> float:
        """Angle of p from the reference direction u, counter-clockwise, over 2π; in [0, 1)."""
        cu, cv, _ = self._radial(p)
        return _wrap_phase(math.atan2(cv, cu) / TWO_PI)

    def along_mm(self, p: Vec3) -> float:
        """Arc length from the reference point (phase 0) to the closest point, in [0, 2πR) mm."""
        return self.phase(p) * TWO_PI * self.radius_mm

    def point_at(self, phase: float) -> Vec3:
        """The circle point at a phase (any finite value; the circle is periodic), mm."""
        if not math.isfinite(phase):
            raise TrajectoryError(f"phase must be finite, got {phase}")
        angle = TWO_PI * phase
        c = math.cos(angle) * self.radius_mm
        s = math.sin(angle) * self.radius_mm
        u = self._u
        v = self._v
        cx, cy, cz = self.center
        return (cx + c * u[0] + s * v[0], cy + c * u[1] + s * v[1], cz + c * u[2] + s * v[2])

    def sample(self, n: int) -> tuple[Vec3, ...]:
        """n ≥ 3 points at phases k/n, k = 0 … n − 1 (close the loop when drawing), mm."""
        _check_samples(n, 3)
        return tuple(self.point_at(k / n) for k in range(n))


def _wrap_phase(value: float) -> float:
    wrapped = value % 1.0
    # x % 1.0 rounds to exactly 1.0 for tiny negative x; the contract is [0, 1).
    return 0.0 if wrapped >= 1.0 else wrapped


@dataclass(frozen=True, slots=True)
class Line:
    """The CPM path: the line through ``point`` (P₀) along ``direction`` d (stored normalised),
    with the training segment from P₀ to P₀ + length_mm·d.

    "Below" is the unit direction b of −Z made perpendicular to d; the signed error is b·(P − P₀)
    (for d = (0, cos θ, sin θ): e = sin θ·(y − y₀) − cos θ·(z − z₀)).

    Raises:
        TrajectoryError: a non-finite point, a zero or vertical direction (below undefined), or a
            length that is not a positive length.
    """

    point: Vec3
    direction: Vec3
    length_mm: float
    _below: Vec3 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _finite_vec(self.point, "line point"))
        d = _unit(self.direction, "line direction")
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "length_mm", _positive_length(self.length_mm, "line length_mm"))
        # b = −Z − (−Z·d) d
        bx = d[2] * d[0]
        by = d[2] * d[1]
        bz = -1.0 + d[2] * d[2]
        if math.sqrt(bx * bx + by * by + bz * bz) < 1e-9:
            raise TrajectoryError(
                f"line direction {self.direction} is vertical: 'below the line' is undefined"
            )
        object.__setattr__(self, "_below", _unit((bx, by, bz), "line below direction"))

    @classmethod
    def from_inclination(cls, point: Vec3, inclination_deg: float, length_mm: float) -> Line:
        """A line in the sagittal plane rising at an inclination above +Y.

        Args:
            point: P₀, mm.
            inclination_deg: angle θ of d = (0, cos θ, sin θ) above the +Y axis, degrees,
                in (−90, 90).
            length_mm: CPM segment length from P₀ along d, mm.
        """
        if not (math.isfinite(inclination_deg) and -90.0 < inclination_deg < 90.0):
            raise TrajectoryError(
                f"line inclination_deg must be within (−90, 90), got {inclination_deg}"
            )
        theta = math.radians(inclination_deg)
        return cls(point, (0.0, math.cos(theta), math.sin(theta)), length_mm)

    @property
    def kind(self) -> Literal["line"]:
        return "line"

    @property
    def inclination_deg(self) -> float:
        """Angle of d above the horizontal plane, degrees."""
        return math.degrees(math.asin(max(-1.0, min(1.0, self.direction[2]))))

    def _along(self, p: Vec3) -> float:
        p0 = self.point
        d = self.direction
        along = (p[0] - p0[0]) * d[0] + (p[1] - p0[1]) * d[1] + (p[2] - p0[2]) * d[2]
        if not math.isfinite(along):
            raise TrajectoryError(f"pedal point must be finite, got {p!r}")
        return along

    def locate(self, p: Vec3) -> PathPoint:
        """Closest point, tangent, signed error, distance, phase and along-distance at once.

        Raises:
            TrajectoryError: p is not finite.
        """
        along = self._along(p)
        p0 = self.point
        d = self.direction
        closest = (p0[0] + along * d[0], p0[1] + along * d[1], p0[2] + along * d[2])
        dx = p[0] - closest[0]
        dy = p[1] - closest[1]
        dz = p[2] - closest[2]
        b = self._below
        signed = dx * b[0] + dy * b[1] + dz * b[2]
        distance = math.sqrt(dx * dx + dy * dy + dz * dz)
        phase = min(1.0, max(0.0, along / self.length_mm))
        return tuple.__new__(PathPoint, (closest, d, signed, distance, phase, along))

    def closest_point(self, p: Vec3) -> Vec3:
        """Foot of the perpendicular from p on the infinite line, mm."""
        along = self._along(p)
        p0 = self.point
        d = self.direction
        return (p0[0] + along * d[0], p0[1] + along * d[1], p0[2] + along * d[2])

    def tangent(self, p: Vec3) -> Vec3:
        """The unit direction d (forward), whatever p."""
        self._along(p)
        return self.direction

    def signed_error(self, p: Vec3) -> float:
        """Signed distance below the line, b·(P − P₀), mm (positive below)."""
        b = self._below
        p0 = self.point
        error = (p[0] - p0[0]) * b[0] + (p[1] - p0[1]) * b[1] + (p[2] - p0[2]) * b[2]
        if not math.isfinite(error):
            raise TrajectoryError(f"pedal point must be finite, got {p!r}")
        return error

    def distance_mm(self, p: Vec3) -> float:
        """Full 3-D distance from p to the infinite line, mm (≥ |signed_error|)."""
        return self.locate(p).distance_mm

    def phase(self, p: Vec3) -> float:
        """Position along the segment, clamp(along_mm / length_mm, 0, 1); 1.0 is the far end."""
        return min(1.0, max(0.0, self._along(p) / self.length_mm))

    def along_mm(self, p: Vec3) -> float:
        """Signed distance of the closest point from P₀ along d, mm (not clamped)."""
        return self._along(p)

    def point_at(self, phase: float) -> Vec3:
        """The segment point P₀ + phase·length_mm·d for a phase in [0, 1], mm."""
        if not (math.isfinite(phase) and 0.0 <= phase <= 1.0):
            raise TrajectoryError(f"line phase must be within [0, 1], got {phase}")
        s = phase * self.length_mm
        p0 = self.point
        d = self.direction
        return (p0[0] + s * d[0], p0[1] + s * d[1], p0[2] + s * d[2])

    def sample(self, n: int) -> tuple[Vec3, ...]:
        """n ≥ 2 points from P₀ to the far end inclusive, evenly spaced, mm."""
        _check_samples(n, 2)
        return tuple(self.point_at(k / (n - 1)) for k in range(n))


DEFAULT_CIRCLE: Final = Circle(center=(0.0, -670.0, 470.0), radius_mm=100.0)
"""The paper's MOTomed circle (§3.1): centre (0, −670, 470) mm, radius 100 mm, sagittal plane."""

DEFAULT_LINE: Final = Line.from_inclination((0.0, -810.0, 290.0), 10.0, 250.0)
"""The paper's CPM line (§3.1): through (0, −810, 290) mm at 10°; a 250 mm segment (ours)."""


class CycleCounter:
    """Counts completed training cycles from the along-path position, O(1) per update.

    Feed it ``along_mm`` of every tick (``PathPoint.along_mm``); ``count`` is the number of
    completed cycles.

    Circle: the position is unwrapped (steps shorter than half the circumference per update are
    assumed, i.e. < 314 mm per tick on the default circle), and a revolution is counted when the
    unwrapped position is a full circumference away from where the last one was completed (the
    start, at first), in either direction. The next count needs another full turn from there, so
    jitter around the completion point, or around the 0/1 phase wrap, can never count twice.

    Line: a cycle is one forward-and-back excursion. A turning point is a reversal of at least
    ``hysteresis_mm`` from the furthest point reached in the current direction (so noise smaller
    than that is not a reversal). After a far turning point (forward → back), the cycle counts when
    the pedal is back within ``hysteresis_mm`` of where the excursion started, or, if it turns
    forward again before that, at that near turning point — once per excursion.

    Args:
        kind: "circle" or "line".
        length_mm: the circle's circumference or the line's segment length, mm.
        hysteresis_mm: the line's reversal threshold, mm (unused for the circle).

    Raises:
        TrajectoryError: an unknown kind, a non-positive length, or a hysteresis outside
            (0, length_mm / 2).
    """

    __slots__ = (
        "_anchor",
        "_count",
        "_direction",
        "_extreme",
        "_hysteresis",
        "_kind",
        "_last",
        "_length",
        "_outbound",
        "_start",
        "_unwrapped",
    )

    def __init__(self, kind: TrajectoryKind, length_mm: float, hysteresis_mm: float = 10.0):
        if kind not in ("circle", "line"):
            raise TrajectoryError(f"cycle counter kind must be 'circle' or 'line', got {kind!r}")
        self._kind: TrajectoryKind = kind
        self._length = _positive_length(length_mm, "cycle counter length_mm")
        hysteresis = _positive_length(hysteresis_mm, "cycle counter hysteresis_mm")
        if hysteresis >= self._length / 2.0:
            raise TrajectoryError(
                f"cycle counter hysteresis_mm ({hysteresis}) must be below half the path length "
                f"({self._length / 2.0:.1f} mm)"
            )
        self._hysteresis = hysteresis
        self._count = 0
        self._last: float | None = None
        self._unwrapped = 0.0
        self._anchor = 0.0
        self._direction = 0
        self._extreme = 0.0
        self._start = 0.0
        self._outbound = False

    @classmethod
    def for_trajectory(cls, trajectory: Trajectory, hysteresis_mm: float = 10.0) -> CycleCounter:
        """A counter for a trajectory's kind and length."""
        return cls(trajectory.kind, trajectory.length_mm, hysteresis_mm)

    @property
    def count(self) -> int:
        """Completed cycles so far."""
        return self._count

    def reset(self) -> None:
        """Forget all history: the next update is the new start, and the count returns to 0."""
        self._count = 0
        self._last = None
        self._direction = 0
        self._outbound = False

    def update(self, along_mm: float) -> int:
        """Take one along-path position, mm; return the completed-cycle count.

        Raises:
            TrajectoryError: a non-finite position.
        """
        if not math.isfinite(along_mm):
            raise TrajectoryError(f"cycle counter position must be finite, got {along_mm}")
        if self._kind == "circle":
            self._update_circle(along_mm)
        else:
            self._update_line(along_mm)
        return self._count

    def _update_circle(self, along_mm: float) -> None:
        length = self._length
        if self._last is None:
            self._last = along_mm
            self._unwrapped = along_mm
            self._anchor = along_mm
            return
        step = (along_mm - self._last) % length
        if step >= length / 2.0:
            step -= length
        self._last = along_mm
        self._unwrapped += step
        progress = self._unwrapped - self._anchor
        if progress >= length:
            self._count += 1
            self._anchor += length
        elif progress <= -length:
            self._count += 1
            self._anchor -= length

    def _update_line(self, along_mm: float) -> None:
        hysteresis = self._hysteresis
        if self._last is None:
            self._last = along_mm
            self._extreme = along_mm
            self._start = along_mm
            return
        self._last = along_mm
        if self._direction == 0:
            if along_mm >= self._start + hysteresis:
                self._direction = 1
                self._extreme = along_mm
            elif along_mm <= self._start - hysteresis:
                self._direction = -1
                self._extreme = along_mm
            return
        if self._direction > 0:
            if along_mm > self._extreme:
                self._extreme = along_mm
            elif along_mm <= self._extreme - hysteresis:
                # Far turning point: the excursion that began at _start now heads back.
                self._direction = -1
                self._extreme = along_mm
                self._outbound = True
            return
        self._extreme = min(self._extreme, along_mm)
        if self._outbound and along_mm <= self._start + hysteresis:
            self._count += 1
            self._outbound = False
        if along_mm >= self._extreme + hysteresis:
            # Near turning point: a new excursion starts here.
            self._direction = 1
            if self._outbound:
                self._count += 1
                self._outbound = False
            self._start = self._extreme
            self._extreme = along_mm
