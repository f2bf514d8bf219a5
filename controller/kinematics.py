"""Kinematics of the HE-LRR leg mechanism (Tian et al. 2024, §2.2, with the errata of DESIGN.md §5).

Frames and conventions (all lengths in millimetres, angles in radians):

- {O-XYZ} sits at the universal joint: X along OA₂, Y along OA₁, Z = X × Y, +Z up.
- The rod OD (length l1) is rotated by R = R_y(β)·R_x(α): +α tilts OD from +Z toward −Y,
  +β toward +X. The link DF (length l2) turns by γ relative to OD about the revolute axis X_D;
  the working branch is γ ∈ (0, π) (the knee bends one way only).
- Actuator 1 runs from A₁ = (0, a1, 0) to B₁ = R·(0, b1, l_OB), actuator 2 from A₂ = (a2, 0, 0) to
  B₂ = R·(b2, 0, l_OB), actuator 3 from C₃ on OD (m1 from D, offset a3) to C₂ on DF (m2 from D,
  offset b3), both offsets on the inside of the elbow.

The chain used here:

- ``joint_angles`` (Eq. 2 in a robust atan2 form) and ``pedal_position`` (Eq. 1),
- ``actuator_lengths`` (Eq. 5 corrected, Eq. 8) and ``angles_from_lengths`` (the forward chain
  of DESIGN.md §5 with Eq. 7 keeping δ),
- ``forward`` = pedal_position ∘ angles_from_lengths,
  ``inverse`` = actuator_lengths ∘ joint_angles,
- ``inverse_jacobian`` J_i = J2·J1 (Eq. 11 in the right order, J33 with the right sign), the
  exact derivative of ``inverse``; ``actuator_velocities`` is the same product in plain floats.
- ``forward_angles`` is ``forward`` that also returns the joint angles; handed to
  ``actuator_velocities`` (or ``actuator_velocities_from_angles``) they replace the inverse
  position kinematics of a pedal the caller has just computed (the control loop's tick).

Hot-path functions (``forward``, ``forward_angles``, ``actuator_velocities``) use ``math`` on
plain floats: a numpy 3×3 operation costs more than the whole control tick in floats. Their
constants (sums and products of link lengths) come precomputed with the geometry, in the
association the formulas are written in, so they give the same floats as the formulas.

The condition guard (cond(J_i) ≤ ``Geometry.max_condition``) is decided by a closed-form upper
bound first, κ₂(J) ≤ ‖J‖_F·‖J⁻¹‖_F (at most 3 times κ₂), and by the exact σmax/σmin only when
the bound cannot decide, so the configurations accepted are exactly those with cond(J_i) within
the limit (to rounding); on both reference trajectories and 100 mm around them the bound alone
decides. The point form takes ‖J⁻¹‖_F from the adjugate; the angles form from
J_i⁻¹ = J1⁻¹·J2⁻¹, with J1⁻¹ = ∂F/∂(α, β, γ) from Eq. 1 and J2 triangular.

Every failure is a ``KinematicsError`` naming the quantity and its value; no function returns a
NaN. The singular sets are sin γ = 0 (leg straight or folded), ρ = 0 (the pedal on the Y axis,
β undefined) and each actuator's line passing through its own joint axis (J11, J22 or J33 = 0).
The position maps (``joint_angles``, ``inverse``, ``forward``) refuse points outside the reach
annulus (REACH_MARGIN_MM), within MIN_RHO_MM of the Y axis, and lengths outside the stroke window
(``check_stroke``); the Jacobian functions (``inverse_jacobian``, ``actuator_velocities``)
also refuse configurations whose condition number exceeds ``Geometry.max_condition``, which is
what keeps the commanded velocities away from the singular sets. With the default geometry the
actuator singularities lie outside the stroke window, but ρ → 0 does not (cond(J_i) reaches ≈ 34
inside it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt

Vec3 = tuple[float, float, float]

REACH_MARGIN_MM: Final = 1.0
"""A pedal point must lie this far inside the annulus |l1 − l2| < |OF| < l1 + l2 (mm)."""

MIN_RHO_MM: Final = 1.0
"""A pedal point must lie this far from the Y axis, where β is undefined (mm)."""

STROKE_TOLERANCE_MM: Final = 1e-6
"""Rounding allowance at the stroke ends, so that a length exactly at an end survives a
forward/inverse round trip (mm; far below any encoder's resolution)."""

MIN_SIN: Final = 1e-6
"""Smallest |sin| accepted for a joint angle next to an exact singularity (numerical guard)."""


class KinematicsError(ValueError):
    """A point, angle set or length set that the mechanism cannot take, or one too near a singular
    configuration; the message names the quantity and its value."""


@dataclass(frozen=True)
class Geometry:
    """Link lengths of the HE-LRR leg mechanism and its actuator stroke window, in millimetres.

    Fields (Table 1 of the paper): ``l1_mm`` |OD|, ``l2_mm`` |DF|, ``l_ob_mm`` |OB|,
    ``a1_mm`` |OA₁|, ``b1_mm`` |BB₁|, ``a2_mm`` |OA₂|, ``b2_mm`` |BB₂|, ``m1_mm`` |CD|,
    ``a3_mm`` |CC₃|, ``m2_mm`` |C₁D|, ``b3_mm`` |C₁C₂|; ``stroke_min_mm``/``stroke_max_mm`` the
    pin-to-pin length window of every actuator; ``max_condition`` the largest 2-norm condition
    number of the inverse Jacobian accepted by ``inverse_jacobian`` and ``actuator_velocities``
    (dimensionless; J_i maps mm/s to mm/s).

    Raises:
        KinematicsError: a field is not finite, a link length is not positive (the offsets
            b2, a3, b3 may be zero), the stroke window is empty, or max_condition < 1.
    """

    l1_mm: float
    l2_mm: float
    l_ob_mm: float
    a1_mm: float
    b1_mm: float
    a2_mm: float
    b2_mm: float
    m1_mm: float
    a3_mm: float
    m2_mm: float
    b3_mm: float
    stroke_min_mm: float
    stroke_max_mm: float
    max_condition: float = 10.0

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise KinematicsError(f"geometry {field.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise KinematicsError(f"geometry {field.name} must be finite, got {value}")
        offsets = ("b2_mm", "a3_mm", "b3_mm")
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name in offsets:
                if value < 0.0:
                    raise KinematicsError(f"geometry {field.name} must be ≥ 0 mm, got {value}")
            elif field.name != "max_condition" and value <= 0.0:
                raise KinematicsError(f"geometry {field.name} must be > 0 mm, got {value}")
        if self.stroke_min_mm >= self.stroke_max_mm:
            raise KinematicsError(
                f"geometry stroke_min_mm ({self.stroke_min_mm}) must be below "
                f"stroke_max_mm ({self.stroke_max_mm})"
            )
        if self.max_condition < 1.0:
            raise KinematicsError(
                f"geometry max_condition must be ≥ 1 (a condition number), got {self.max_condition}"
            )
        if abs(self.l1_mm - self.l2_mm) + 2.0 * REACH_MARGIN_MM >= self.l1_mm + self.l2_mm:
            raise KinematicsError(
                f"geometry l1_mm ({self.l1_mm}) and l2_mm ({self.l2_mm}) leave no reachable "
                f"annulus wider than twice the {REACH_MARGIN_MM} mm margin"
            )

    @property
    def _derived(self) -> _Derived:
        # Cached beside the class, not in the instance: it stays out of fields(), equality and
        # hashing, and the compiled core's Geometry has no instance __dict__ (where a
        # cached_property would recompute on every read). The cache keeps its geometries alive,
        # so an id is never reused while cached; it is bounded (a handful in real use).
        entry = _DERIVED_CACHE.get(id(self))
        if entry is not None:
            return entry[1]
        derived = self._compute_derived()
        if len(_DERIVED_CACHE) >= _DERIVED_CACHE_SIZE:
            _DERIVED_CACHE.clear()
        _DERIVED_CACHE[id(self)] = (self, derived)
        return derived

    def _compute_derived(self) -> _Derived:
        big_a = math.hypot(self.m1_mm, self.a3_mm)
        big_b = math.hypot(self.m2_mm, self.b3_mm)
        r_min = abs(self.l1_mm - self.l2_mm) + REACH_MARGIN_MM
        r_max = self.l1_mm + self.l2_mm - REACH_MARGIN_MM
        r1 = math.hypot(self.b1_mm, self.l_ob_mm)
        a1, a2, b2, l_ob = self.a1_mm, self.a2_mm, self.b2_mm, self.l_ob_mm
        return _Derived(
            r1=r1,
            theta1=math.atan2(l_ob, self.b1_mm),
            big_a=big_a,
            big_b=big_b,
            delta=math.atan2(self.b3_mm, self.m2_mm) + math.atan2(self.a3_mm, self.m1_mm),
            r_min_sq=r_min * r_min,
            r_max_sq=r_max * r_max,
            fk1_sum_sq=a1 * a1 + r1 * r1,
            fk1_two_prod=2.0 * a1 * r1,
            fk2_sum_sq=a2 * a2 + b2 * b2 + l_ob * l_ob,
            fk2_two_a2=2.0 * a2,
            fk3_sum_sq=big_a * big_a + big_b * big_b,
            fk3_two_prod=2.0 * big_a * big_b,
            min_lever=MIN_SIN * l_ob,
            stroke_lo=self.stroke_min_mm - STROKE_TOLERANCE_MM,
            stroke_hi=self.stroke_max_mm + STROKE_TOLERANCE_MM,
            max_condition_sq=self.max_condition * self.max_condition,
            l1_l2=self.l1_mm * self.l2_mm,
            l1_sq=self.l1_mm * self.l1_mm,
            l2_sq=self.l2_mm * self.l2_mm,
            two_l1=2.0 * self.l1_mm,
            len1_sum_sq=a1 * a1 + self.b1_mm * self.b1_mm + l_ob * l_ob,
            len1_cos=2.0 * a1 * self.b1_mm,
            len1_sin=2.0 * a1 * l_ob,
            len2_sum_sq=a2 * a2 + b2 * b2 + l_ob * l_ob,
            len2_cos=2.0 * a2 * b2,
            len2_sin=2.0 * a2 * l_ob,
            a1_l_ob=a1 * l_ob,
            a1_b1=a1 * self.b1_mm,
            a2_l_ob=a2 * l_ob,
            a2_b2=a2 * b2,
            minus_a_b=-big_a * big_b,
        )


@dataclass(frozen=True, slots=True)
class _Derived:
    # A slotted dataclass, not a NamedTuple: the compiled core reads its fields natively.
    r1: float  # |B B₁ O| lever of actuator 1: √(b1² + l_OB²), mm
    theta1: float  # atan2(l_OB, b1), rad
    big_a: float  # A = √(m1² + a3²), mm
    big_b: float  # B = √(m2² + b3²), mm
    delta: float  # δ = atan(b3/m2) + atan(a3/m1), rad
    r_min_sq: float  # smallest accepted |OF|², mm²
    r_max_sq: float  # largest accepted |OF|², mm²
    # Constants of the forward chain (angles_from_lengths), so the hot path only adds lengths.
    fk1_sum_sq: float  # a1² + R1², mm²
    fk1_two_prod: float  # 2·a1·R1, mm²
    fk2_sum_sq: float  # a2² + b2² + l_OB², mm²
    fk2_two_a2: float  # 2·a2, mm
    fk3_sum_sq: float  # A² + B², mm²
    fk3_two_prod: float  # 2·A·B, mm²
    min_lever: float  # smallest accepted lever arm of actuator 2, MIN_SIN·l_OB, mm
    stroke_lo: float  # stroke_min_mm − STROKE_TOLERANCE_MM, mm
    stroke_hi: float  # stroke_max_mm + STROKE_TOLERANCE_MM, mm
    max_condition_sq: float  # max_condition², dimensionless
    # Products of the Jacobian (_rows), each in the association the formulas are written in.
    l1_l2: float  # l1·l2, mm²
    l1_sq: float  # l1², mm²
    l2_sq: float  # l2², mm²
    two_l1: float  # 2·l1, mm
    len1_sum_sq: float  # a1² + b1² + l_OB², mm²
    len1_cos: float  # 2·a1·b1, mm²
    len1_sin: float  # 2·a1·l_OB, mm²
    len2_sum_sq: float  # a2² + b2² + l_OB², mm²
    len2_cos: float  # 2·a2·b2, mm²
    len2_sin: float  # 2·a2·l_OB, mm²
    a1_l_ob: float  # a1·l_OB, mm²
    a1_b1: float  # a1·b1, mm²
    a2_l_ob: float  # a2·l_OB, mm²
    a2_b2: float  # a2·b2, mm²
    minus_a_b: float  # −A·B, mm²


_DERIVED_CACHE_SIZE: Final = 256
_DERIVED_CACHE: dict[int, tuple[Geometry, _Derived]] = {}


DEFAULT_GEOMETRY: Final = Geometry(
    l1_mm=650.0,
    l2_mm=450.0,
    l_ob_mm=300.0,
    a1_mm=380.0,
    b1_mm=280.0,
    a2_mm=350.0,
    b2_mm=40.0,
    m1_mm=490.0,
    a3_mm=40.0,
    m2_mm=200.0,
    b3_mm=50.0,
    stroke_min_mm=365.0,
    stroke_max_mm=575.0,
    max_condition=10.0,
)
"""The proposed geometry of DESIGN.md §5 (the paper publishes no link lengths), LEC606 actuators."""


class JointAngles(NamedTuple):
    """Joint angles in radians: α, β of the universal joint at O, γ of the knee joint D.

    The hot path builds it with ``tuple.__new__(JointAngles, (α, β, γ))``: a NamedTuple's own
    ``__new__`` is interpreted Python, a frame the compiled core would pay for on every tick.
    """

    alpha_rad: float
    beta_rad: float
    gamma_rad: float


def _fmt(point: Vec3) -> str:
    return f"({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) mm"


def _check_finite(values: Vec3, what: str) -> None:
    for value in values:
        if not math.isfinite(value):
            raise KinematicsError(f"{what} must be finite, got {values}")


def joint_angles(point: Vec3, geometry: Geometry) -> JointAngles:
    """Joint angles of a pedal point (inverse position kinematics, Eq. 2 in an atan2 form).

    Args:
        point: pedal centre F in {O-XYZ}, mm.
        geometry: the mechanism.

    Returns:
        α, β, γ in radians, on the branch γ ∈ (0, π) with ρ > 0.

    Raises:
        KinematicsError: a non-finite coordinate, |OF| outside the annulus
            |l1 − l2| + margin .. l1 + l2 − margin, or F within MIN_RHO_MM of the Y axis.
    """
    fx, fy, fz = point
    rho_sq = fx * fx + fz * fz
    r_sq = rho_sq + fy * fy
    derived = geometry._derived
    if not r_sq >= derived.r_min_sq or not r_sq <= derived.r_max_sq:
        _check_finite(point, "pedal point")
        raise KinematicsError(
            f"pedal point {_fmt(point)} is unreachable: |OF| = {math.sqrt(r_sq):.1f} mm is outside "
            f"{math.sqrt(derived.r_min_sq):.1f}–{math.sqrt(derived.r_max_sq):.1f} mm"
        )
    if rho_sq < MIN_RHO_MM * MIN_RHO_MM:
        raise KinematicsError(
            f"pedal point {_fmt(point)} is {math.sqrt(rho_sq):.3f} mm from the Y axis "
            f"(singular: β undefined; at least {MIN_RHO_MM} mm needed)"
        )
    l1 = geometry.l1_mm
    l2 = geometry.l2_mm
    r = math.sqrt(r_sq)
    cos_gamma = (r_sq - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    # The annulus check keeps both cosines inside (−1, 1); the clamp only removes rounding.
    cos_gamma = min(1.0, max(-1.0, cos_gamma))
    cos_phi = (l1 * l1 + r_sq - l2 * l2) / (2.0 * l1 * r)
    cos_phi = min(1.0, max(-1.0, cos_phi))
    alpha = math.atan2(-fy, math.sqrt(rho_sq)) - math.acos(cos_phi)
    beta = math.atan2(fx, fz)
    return tuple.__new__(JointAngles, (alpha, beta, math.acos(cos_gamma)))


def pedal_position(angles: JointAngles, geometry: Geometry) -> Vec3:
    """Pedal centre F of a joint-angle set (Eq. 1).

    Args:
        angles: α, β, γ in radians.
        geometry: the mechanism.

    Returns:
        F in {O-XYZ}, mm.

    Raises:
        KinematicsError: a non-finite angle.
    """
    alpha, beta, gamma = angles
    if not (math.isfinite(alpha) and math.isfinite(beta) and math.isfinite(gamma)):
        raise KinematicsError(f"joint angles must be finite, got {tuple(angles)}")
    rho = geometry.l1_mm * math.cos(alpha) + geometry.l2_mm * math.cos(alpha + gamma)
    fy = -(geometry.l1_mm * math.sin(alpha) + geometry.l2_mm * math.sin(alpha + gamma))
    return (rho * math.sin(beta), fy, rho * math.cos(beta))


def check_stroke(lengths: Vec3, geometry: Geometry) -> None:
    """Raise unless every actuator length lies inside the stroke window.

    Args:
        lengths: actuator lengths l01, l02, l03 pin to pin, mm.
        geometry: the mechanism (its stroke window).

    Raises:
        KinematicsError: naming the first actuator (1-based) outside the window by more than
            STROKE_TOLERANCE_MM, or a NaN.
    """
    low = geometry.stroke_min_mm
    high = geometry.stroke_max_mm
    for index, length in enumerate(lengths):
        if not low - STROKE_TOLERANCE_MM <= length <= high + STROKE_TOLERANCE_MM:
            raise KinematicsError(
                f"actuator {index + 1} length {length:.1f} mm is outside the stroke window "
                f"{low:g}–{high:g} mm"
            )


def _lengths_unchecked(angles: JointAngles, geometry: Geometry) -> Vec3:
    alpha, beta, gamma = angles
    derived = geometry._derived
    a1 = geometry.a1_mm
    b1 = geometry.b1_mm
    a2 = geometry.a2_mm
    b2 = geometry.b2_mm
    l_ob = geometry.l_ob_mm
    cos_alpha = math.cos(alpha)
    sq1 = (
        a1 * a1
        + b1 * b1
        + l_ob * l_ob
        - 2.0 * a1 * b1 * cos_alpha
        + 2.0 * a1 * l_ob * math.sin(alpha)
    )
    sq2 = (
        a2 * a2
        + b2 * b2
        + l_ob * l_ob
        - 2.0 * a2 * b2 * math.cos(beta)
        - 2.0 * a2 * l_ob * cos_alpha * math.sin(beta)
    )
    big_a = derived.big_a
    big_b = derived.big_b
    sq3 = big_a * big_a + big_b * big_b + 2.0 * big_a * big_b * math.cos(gamma + derived.delta)
    # Squared distances are ≥ 0 up to rounding; the clamp keeps sqrt defined at a coincidence.
    return (math.sqrt(max(sq1, 0.0)), math.sqrt(max(sq2, 0.0)), math.sqrt(max(sq3, 0.0)))


def actuator_lengths(angles: JointAngles, geometry: Geometry) -> Vec3:
    """Actuator lengths of a joint-angle set (Eq. 5 corrected, Eq. 8).

    l01² = a1² + b1² + l_OB² − 2·a1·b1·cos α + 2·a1·l_OB·sin α
    l02² = a2² + b2² + l_OB² − 2·a2·b2·cos β − 2·a2·l_OB·cos α·sin β
    l03² = A² + B² + 2·A·B·cos(γ + δ)

    Args:
        angles: α, β, γ in radians.
        geometry: the mechanism.

    Returns:
        l01, l02, l03 pin to pin, mm.

    Raises:
        KinematicsError: a non-finite angle, or a length outside the stroke window.
    """
    if not all(math.isfinite(angle) for angle in angles):
        raise KinematicsError(f"joint angles must be finite, got {tuple(angles)}")
    lengths = _lengths_unchecked(angles, geometry)
    check_stroke(lengths, geometry)
    return lengths


def _acos_checked(cos_value: float, what: str) -> float:
    if not -1.0 <= cos_value <= 1.0:
        raise KinematicsError(f"{what}: no triangle closes (cosine {cos_value:.6f})")
    return math.acos(cos_value)


def _angles(lengths: Vec3, geometry: Geometry) -> tuple[float, float, float]:
    """α, β, γ (rad) of actuator lengths (mm): ``angles_from_lengths`` as plain floats.

    The hot path of the loop and the simulator: the constants come precomputed from
    ``Geometry._derived`` (the same sums in the same order, so the results are bit-identical to
    the formulas written out) and the checks only branch into their error messages on failure.
    """
    l01, l02, l03 = lengths
    derived = geometry._derived
    lo = derived.stroke_lo
    hi = derived.stroke_hi
    if not (lo <= l01 <= hi and lo <= l02 <= hi and lo <= l03 <= hi):
        check_stroke(lengths, geometry)  # raises, naming the actuator (a NaN included)
    cos1 = (derived.fk1_sum_sq - l01 * l01) / derived.fk1_two_prod
    if not -1.0 <= cos1 <= 1.0:
        _acos_checked(cos1, "actuator 1")
    alpha = math.acos(cos1) - derived.theta1
    b2 = geometry.b2_mm
    lever = geometry.l_ob_mm * math.cos(alpha)
    m = math.hypot(b2, lever)
    if m < derived.min_lever:
        raise KinematicsError(
            f"actuator 2 has no lever arm at α = {alpha:.4f} rad (singular configuration)"
        )
    cos2 = (derived.fk2_sum_sq - l02 * l02) / derived.fk2_two_a2 / m
    if not -1.0 <= cos2 <= 1.0:
        _acos_checked(cos2, "actuator 2")
    beta = math.atan2(lever, b2) - math.acos(cos2)
    cos3 = (derived.fk3_sum_sq - l03 * l03) / derived.fk3_two_prod
    if not -1.0 <= cos3 <= 1.0:
        _acos_checked(cos3, "actuator 3")
    gamma = math.pi - math.acos(cos3) - derived.delta
    if not MIN_SIN < gamma < math.pi - MIN_SIN:
        raise KinematicsError(
            f"actuator 3 length {l03:.1f} mm gives γ = {gamma:.4f} rad, outside the knee's (0, π)"
        )
    return alpha, beta, gamma


def angles_from_lengths(lengths: Vec3, geometry: Geometry) -> JointAngles:
    """Joint angles of an actuator-length set (the forward chain of DESIGN.md §5).

    α = acos((a1² + R1² − l01²)/(2·a1·R1)) − θ1,  R1 = √(b1² + l_OB²), θ1 = atan2(l_OB, b1);
    β = φ2 − acos(K/M),  K = (a2² + b2² + l_OB² − l02²)/(2·a2), M = √(b2² + (l_OB·cos α)²),
    φ2 = atan2(l_OB·cos α, b2);  γ = π − acos((A² + B² − l03²)/(2·A·B)) − δ (Eq. 7 keeping δ).

    Args:
        lengths: l01, l02, l03 pin to pin, mm.
        geometry: the mechanism.

    Returns:
        α, β, γ in radians, on the branches the mechanism is assembled in.

    Raises:
        KinematicsError: a length outside the stroke window, a length no triangle closes with,
            or a γ outside (0, π).
    """
    return tuple.__new__(JointAngles, _angles(lengths, geometry))


def forward(lengths: Vec3, geometry: Geometry) -> Vec3:
    """Pedal position from actuator lengths (forward kinematics; hot path, plain floats).

    Args:
        lengths: l01, l02, l03 pin to pin, mm.
        geometry: the mechanism.

    Returns:
        pedal centre F in {O-XYZ}, mm.

    Raises:
        KinematicsError: as ``angles_from_lengths``.
    """
    alpha, beta, gamma = _angles(lengths, geometry)
    # Eq. 1 (pedal_position) inline: the angles of a forward chain are finite by construction.
    l1 = geometry.l1_mm
    l2 = geometry.l2_mm
    rho = l1 * math.cos(alpha) + l2 * math.cos(alpha + gamma)
    fy = -(l1 * math.sin(alpha) + l2 * math.sin(alpha + gamma))
    return (rho * math.sin(beta), fy, rho * math.cos(beta))


def forward_angles(lengths: Vec3, geometry: Geometry) -> tuple[Vec3, JointAngles]:
    """Pedal position and the joint angles it follows from (forward kinematics; hot path).

    The control loop keeps the angles for ``actuator_velocities_from_angles``, which then skips
    the inverse position kinematics of the pedal it already knows.

    Args:
        lengths: l01, l02, l03 pin to pin, mm.
        geometry: the mechanism.

    Returns:
        (pedal centre F in {O-XYZ}, mm; α, β, γ in radians), exactly ``forward(lengths)`` and
        ``angles_from_lengths(lengths)``.

    Raises:
        KinematicsError: as ``angles_from_lengths``.
    """
    alpha, beta, gamma = _angles(lengths, geometry)
    l1 = geometry.l1_mm
    l2 = geometry.l2_mm
    rho = l1 * math.cos(alpha) + l2 * math.cos(alpha + gamma)
    fy = -(l1 * math.sin(alpha) + l2 * math.sin(alpha + gamma))
    pedal = (rho * math.sin(beta), fy, rho * math.cos(beta))
    return pedal, tuple.__new__(JointAngles, (alpha, beta, gamma))


def inverse(point: Vec3, geometry: Geometry) -> Vec3:
    """Actuator lengths that put the pedal at a point (inverse kinematics).

    Args:
        point: pedal centre F in {O-XYZ}, mm.
        geometry: the mechanism.

    Returns:
        l01, l02, l03 pin to pin, mm.

    Raises:
        KinematicsError: as ``joint_angles``, or a length outside the stroke window.
    """
    return actuator_lengths(joint_angles(point, geometry), geometry)


Rows = tuple[float, float, float, float, float, float, float, float, float]
"""J_i row-major: ∂l01/∂(Fx, Fy, Fz), then ∂l02/∂F, then ∂l03/∂F (one flat tuple)."""


def _jacobian_rows(point: Vec3, geometry: Geometry) -> Rows:
    """J_i = J2·J1 row-major; the exact derivative of actuator_lengths ∘ joint_angles."""
    alpha, beta, gamma = joint_angles(point, geometry)
    fx, fy, fz = point
    return _rows(
        fx, fy, fz, fx * fx + fz * fz,
        math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta), gamma, geometry,
    )  # fmt: skip


_Factors = tuple[float, float, float, float, float, float, float, float, float, float]
"""J1 and J2 of J_i = J2·J1: ∂α/∂F (3), ∂β/∂F (x and z; y is 0), g with ∂γ/∂F = g·F, and
j11, j21, j22, j33 (Eq. 9)."""


def _factors(  # noqa: PLR0917 - private hot-path helper: floats in, no tuple packing
    fx: float,
    fy: float,
    fz: float,
    rho_sq: float,
    sin_alpha: float,
    cos_alpha: float,
    sin_beta: float,
    cos_beta: float,
    gamma: float,
    geometry: Geometry,
) -> _Factors:
    """J1 and J2 at pedal F = (fx, fy, fz) mm, ρ² = fx² + fz², whose joint angles are α, β
    (given by their sines and cosines) and γ (rad). The products of link lengths come
    precomputed from ``Geometry._derived`` in the association of the formulas written out (the
    same floats)."""
    derived = geometry._derived
    sin_gamma = math.sin(gamma)
    if sin_gamma < MIN_SIN:
        raise KinematicsError(f"knee angle γ = {gamma:.6f} rad is singular (sin γ ≈ 0)")
    rho = math.sqrt(rho_sq)
    r_sq = rho_sq + fy * fy

    # J1 = ∂(α, β, γ)/∂F, from Eq. 2.
    # γ = acos((r² − l1² − l2²)/(2 l1 l2))  ⇒  ∂γ/∂F = −F/(l1 l2 sin γ).
    g = -1.0 / (derived.l1_l2 * sin_gamma)
    # β = atan2(Fx, Fz): ∂β/∂F = (Fz, 0, −Fx)/ρ².
    dbeta_x = fz / rho_sq
    dbeta_z = -fx / rho_sq
    # α = atan2(−Fy, ρ) − acos(e),  e = (l1² + r² − l2²)/(2 l1 r); √(1 − e²) = l2 sin γ / r
    # (law of sines in triangle ODF), so ∂acos(e)/∂r = −(r² − l1² + l2²)/(2 l1 r l2 sin γ).
    t = fy / (rho * r_sq)
    de = (r_sq - derived.l1_sq + derived.l2_sq) / (
        derived.two_l1 * r_sq * geometry.l2_mm * sin_gamma
    )
    dalpha_x = t * fx + de * fx
    dalpha_y = -rho / r_sq + de * fy
    dalpha_z = t * fz + de * fz

    # J2 = ∂(l01, l02, l03)/∂(α, β, γ), Eq. 9 with J33's sign corrected; the lengths are
    # _lengths_unchecked's (Eq. 5 corrected, Eq. 8), written out to share the sines and cosines.
    knee = gamma + derived.delta
    sq1 = derived.len1_sum_sq - derived.len1_cos * cos_alpha + derived.len1_sin * sin_alpha
    sq2 = (
        derived.len2_sum_sq - derived.len2_cos * cos_beta - derived.len2_sin * cos_alpha * sin_beta
    )
    sq3 = derived.fk3_sum_sq + derived.fk3_two_prod * math.cos(knee)
    l01 = math.sqrt(sq1 if sq1 > 0.0 else 0.0)
    l02 = math.sqrt(sq2 if sq2 > 0.0 else 0.0)
    l03 = math.sqrt(sq3 if sq3 > 0.0 else 0.0)
    if l01 <= 0.0 or l02 <= 0.0 or l03 <= 0.0:
        raise KinematicsError(f"an actuator has zero length at {_fmt((fx, fy, fz))}")
    j11 = (derived.a1_l_ob * cos_alpha + derived.a1_b1 * sin_alpha) / l01
    j21 = derived.a2_l_ob * sin_alpha * sin_beta / l02
    j22 = (derived.a2_b2 * sin_beta - derived.a2_l_ob * cos_alpha * cos_beta) / l02
    j33 = derived.minus_a_b * math.sin(knee) / l03
    return (dalpha_x, dalpha_y, dalpha_z, dbeta_x, dbeta_z, g, j11, j21, j22, j33)


def _rows(  # noqa: PLR0917 - private hot-path helper: floats in, no tuple packing
    fx: float,
    fy: float,
    fz: float,
    rho_sq: float,
    sin_alpha: float,
    cos_alpha: float,
    sin_beta: float,
    cos_beta: float,
    gamma: float,
    geometry: Geometry,
) -> Rows:
    """J_i at a pedal point and its joint angles (arguments as ``_factors``)."""
    dalpha_x, dalpha_y, dalpha_z, dbeta_x, dbeta_z, g, j11, j21, j22, j33 = _factors(
        fx, fy, fz, rho_sq, sin_alpha, cos_alpha, sin_beta, cos_beta, gamma, geometry
    )
    # Eq. 11 in the right order: l̇ = J2·(J1·Ḟ).
    return (
        j11 * dalpha_x,
        j11 * dalpha_y,
        j11 * dalpha_z,
        j21 * dalpha_x + j22 * dbeta_x,
        j21 * dalpha_y,
        j21 * dalpha_z + j22 * dbeta_z,
        j33 * (g * fx),
        j33 * (g * fy),
        j33 * (g * fz),
    )


def _condition(rows: Rows) -> float:
    """2-norm condition number σmax/σmin of a 3×3 matrix, in floats, from the eigenvalues of JᵀJ.

    The largest eigenvalue comes from the trigonometric solution of the characteristic cubic (well
    conditioned for the largest root); the smallest from the invariants λ2·λ3 = det²/λ1 and
    λ2 + λ3 = tr − λ1 in the cancellation-free form of the quadratic formula.
    """
    a, b, c, d, e, f, g, h, i = rows
    # S = JᵀJ (symmetric).
    s11 = a * a + d * d + g * g
    s22 = b * b + e * e + h * h
    s33 = c * c + f * f + i * i
    s12 = a * b + d * e + g * h
    s13 = a * c + d * f + g * i
    s23 = b * c + e * f + h * i
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    det_sq = det * det
    trace = s11 + s22 + s33
    if det_sq == 0.0 or trace == 0.0:
        return math.inf
    q = trace / 3.0
    off = s12 * s12 + s13 * s13 + s23 * s23
    p2 = (s11 - q) ** 2 + (s22 - q) ** 2 + (s33 - q) ** 2 + 2.0 * off
    if p2 <= 0.0:
        return 1.0
    p = math.sqrt(p2 / 6.0)
    b11 = (s11 - q) / p
    b22 = (s22 - q) / p
    b33 = (s33 - q) / p
    b12 = s12 / p
    b13 = s13 / p
    b23 = s23 / p
    half_det = 0.5 * (
        b11 * (b22 * b33 - b23 * b23)
        - b12 * (b12 * b33 - b23 * b13)
        + b13 * (b12 * b23 - b22 * b13)
    )
    phi = math.acos(min(1.0, max(-1.0, half_det))) / 3.0
    lam1 = q + 2.0 * p * math.cos(phi)
    rest = trace - lam1
    product = det_sq / lam1
    disc = max(rest * rest - 4.0 * product, 0.0)
    lam3 = 2.0 * product / (rest + math.sqrt(disc))
    if lam3 <= 0.0:
        return math.inf
    return math.sqrt(lam1 / lam3)


def _within_condition(rows: Rows, max_condition_sq: float) -> bool:
    """Whether cond(J) ≤ √max_condition_sq is guaranteed by a closed-form bound (no eigenvalues).

    κ₂(J) = ‖J‖₂·‖J⁻¹‖₂ ≤ ‖J‖_F·‖J⁻¹‖_F, and J⁻¹ = adj(J)/det J, so
    κ₂² ≤ ‖J‖_F²·‖adj J‖_F² / det². The bound over-estimates κ₂ by at most a factor 3 (each
    Frobenius norm is at most √3 times the 2-norm), so True proves the guard holds; False only
    means the exact condition number has to decide. A NaN, an infinity, an underflowing or zero
    determinant all give False.
    """
    a, b, c, d, e, f, g, h, i = rows
    c11 = e * i - f * h
    c12 = f * g - d * i
    c13 = d * h - e * g
    c21 = c * h - b * i
    c22 = a * i - c * g
    c23 = b * g - a * h
    c31 = b * f - c * e
    c32 = c * d - a * f
    c33 = a * e - b * d
    det = a * c11 + b * c12 + c * c13
    det_sq = det * det
    if not det_sq > 0.0:
        return False
    frobenius_sq = a * a + b * b + c * c + d * d + e * e + f * f + g * g + h * h + i * i
    adjugate_sq = (
        c11 * c11 + c12 * c12 + c13 * c13
        + c21 * c21 + c22 * c22 + c23 * c23
        + c31 * c31 + c32 * c32 + c33 * c33
    )  # fmt: skip
    return frobenius_sq * adjugate_sq / det_sq <= max_condition_sq


def _guard(rows: Rows, point: Vec3, geometry: Geometry) -> None:
    """Raise unless cond(J_i) ≤ geometry.max_condition: the cheap bound first, then the exact
    condition number only where the bound cannot decide (the accepted set is the exact one)."""
    if _within_condition(rows, geometry._derived.max_condition_sq):
        return
    cond = _condition(rows)
    if not cond <= geometry.max_condition:
        raise KinematicsError(
            f"pedal point {_fmt(point)} is too near a singular configuration: cond(J_i) = "
            f"{cond:.3g} exceeds {geometry.max_condition:g}"
        )


def _checked_rows(point: Vec3, geometry: Geometry) -> Rows:
    rows = _jacobian_rows(point, geometry)
    _guard(rows, point, geometry)
    return rows


def inverse_jacobian(point: Vec3, geometry: Geometry) -> npt.NDArray[np.float64]:
    """Inverse Jacobian J_i = J2·J1 at a pedal point: actuator velocities = J_i @ pedal velocity.

    Args:
        point: pedal centre F in {O-XYZ}, mm.
        geometry: the mechanism.

    Returns:
        3×3 array, row k = ∂l0k/∂(Fx, Fy, Fz), dimensionless (mm/s per mm/s).

    Raises:
        KinematicsError: as ``joint_angles``, or cond(J_i) > geometry.max_condition.
    """
    return np.array(_checked_rows(point, geometry), dtype=np.float64).reshape(3, 3)


def actuator_velocities(
    point: Vec3,
    velocity_mm_s: Vec3,
    geometry: Geometry,
    angles: JointAngles | None = None,
) -> Vec3:
    """Actuator velocities that move the pedal at a velocity (J_i·v in plain floats; hot path).

    Args:
        point: pedal centre F in {O-XYZ}, mm.
        velocity_mm_s: desired pedal velocity in {O-XYZ}, mm/s.
        geometry: the mechanism.
        angles: the joint angles of ``point`` if the caller has them (``forward_angles``):
            they replace its inverse position kinematics (Eq. 2); they must put the pedal
            within 1e-6 mm of ``point``.

    Returns:
        l̇01, l̇02, l̇03, mm/s (positive = extending).

    Raises:
        KinematicsError: as ``inverse_jacobian``, a non-finite velocity, or (with ``angles``)
            as ``actuator_velocities_from_angles`` and angles that do not match the point.
    """
    if angles is not None:
        return _velocities_from_angles(angles, velocity_mm_s, geometry, point)
    vx, vy, vz = velocity_mm_s
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
        raise KinematicsError(f"pedal velocity must be finite, got {velocity_mm_s} mm/s")
    a, b, c, d, e, f, g, h, i = _checked_rows(point, geometry)
    return (a * vx + b * vy + c * vz, d * vx + e * vy + f * vz, g * vx + h * vy + i * vz)


def actuator_velocities_from_angles(
    angles: JointAngles, velocity_mm_s: Vec3, geometry: Geometry
) -> Vec3:
    """``actuator_velocities`` at the pedal of a joint-angle set (hot path, plain floats).

    For a caller that already has the angles, e.g. from ``forward_angles``: the pedal point
    follows from Eq. 1, so the inverse position kinematics (Eq. 2) is skipped. The result, and
    every configuration refused, is that of ``actuator_velocities(pedal_position(angles), …)``
    to rounding.

    Args:
        angles: α, β, γ in radians on the working branch (γ ∈ (0, π), ρ > 0).
        velocity_mm_s: desired pedal velocity in {O-XYZ}, mm/s.
        geometry: the mechanism.

    Returns:
        l̇01, l̇02, l̇03, mm/s (positive = extending).

    Raises:
        KinematicsError: non-finite angles or velocity, a pedal outside the reach annulus or
            within MIN_RHO_MM of the Y axis (as ``joint_angles``), angles off the working
            branch, or cond(J_i) > geometry.max_condition.
    """
    return _velocities_from_angles(angles, velocity_mm_s, geometry, None)


_MIN_RHO_SQ: Final = MIN_RHO_MM * MIN_RHO_MM
_POINT_MATCH_MM: Final = 1e-6
"""How far the pedal of given joint angles may lie from the point they are said to be of (mm)."""


def _velocities_from_angles(
    angles: JointAngles, velocity_mm_s: Vec3, geometry: Geometry, point: Vec3 | None
) -> Vec3:
    vx, vy, vz = velocity_mm_s
    alpha, beta, gamma = angles
    # One sum instead of six isfinite() calls: a NaN or an infinity makes it non-finite.
    total = vx + vy + vz + alpha + beta + gamma
    if total - total != 0.0:
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            raise KinematicsError(f"pedal velocity must be finite, got {velocity_mm_s} mm/s")
        if not (math.isfinite(alpha) and math.isfinite(beta) and math.isfinite(gamma)):
            raise KinematicsError(f"joint angles must be finite, got {tuple(angles)}")
    l1 = geometry.l1_mm
    l2 = geometry.l2_mm
    sin_alpha = math.sin(alpha)
    cos_alpha = math.cos(alpha)
    sin_beta = math.sin(beta)
    cos_beta = math.cos(beta)
    sin_ag = math.sin(alpha + gamma)
    cos_ag = math.cos(alpha + gamma)
    rho = l1 * cos_alpha + l2 * cos_ag
    fy = -(l1 * sin_alpha + l2 * sin_ag)
    fx = rho * sin_beta
    fz = rho * cos_beta
    tol = _POINT_MATCH_MM
    if point is not None and not (
        -tol <= point[0] - fx <= tol
        and -tol <= point[1] - fy <= tol
        and -tol <= point[2] - fz <= tol
    ):
        raise KinematicsError(
            f"joint angles {tuple(angles)} put the pedal at {_fmt((fx, fy, fz))}, not at the "
            f"point {_fmt(point)} they were given for"
        )
    rho_sq = fx * fx + fz * fz
    r_sq = rho_sq + fy * fy
    derived = geometry._derived
    if not (derived.r_min_sq <= r_sq <= derived.r_max_sq and rho_sq >= _MIN_RHO_SQ):
        joint_angles((fx, fy, fz), geometry)  # raises with its message (unreachable, Y axis)
    if rho < 0.0 or math.sin(gamma) <= -MIN_SIN:
        raise KinematicsError(
            f"joint angles {tuple(angles)} are off the working branch (γ ∈ (0, π), ρ > 0)"
        )
    dax, day, daz, dbx, dbz, g, j11, j21, j22, j33 = _factors(
        fx, fy, fz, rho_sq, sin_alpha, cos_alpha, sin_beta, cos_beta, gamma, geometry
    )
    # The condition guard, in closed form (see _within_condition for the bound): ‖J_i‖_F² from
    # the rows J2·J1, and ‖J_i⁻¹‖_F² from J_i⁻¹ = J1⁻¹·J2⁻¹, where J1⁻¹ = ∂F/∂(α, β, γ) has the
    # columns c_α = (Fy sin β, −ρ, Fy cos β), c_β = (Fz, 0, −Fx) and
    # c_γ = −l2·(sin(α+γ) sin β, cos(α+γ), sin(α+γ) cos β) (Eq. 1), and J2⁻¹ is triangular.
    r2x = j21 * dax + j22 * dbx
    r2z = j21 * daz + j22 * dbz
    gj33 = g * j33
    j_sq = (
        j11 * j11 * (dax * dax + day * day + daz * daz)
        + r2x * r2x + (j21 * day) ** 2 + r2z * r2z
        + gj33 * gj33 * r_sq
    )  # fmt: skip
    try:
        k21 = j21 / j22
        e1x = (fy * sin_beta - fz * k21) / j11
        e1y = -rho / j11
        e1z = (fy * cos_beta + fx * k21) / j11
        inverse_sq = (
            e1x * e1x + e1y * e1y + e1z * e1z
            + (fz * fz + fx * fx) / (j22 * j22)
            + l2 * l2 / (j33 * j33)
        )  # fmt: skip
        within = j_sq * inverse_sq <= derived.max_condition_sq
    except ZeroDivisionError:  # an actuator's line through its joint axis: exactly singular
        within = False
    if not within:
        _guard(
            _rows(fx, fy, fz, rho_sq, sin_alpha, cos_alpha, sin_beta, cos_beta, gamma, geometry),
            (fx, fy, fz),
            geometry,
        )
    # Eq. 11 as l̇ = J2·(J1·Ḟ): the joint rates first, then the actuator rates.
    alpha_rate = dax * vx + day * vy + daz * vz
    beta_rate = dbx * vx + dbz * vz
    gamma_rate = g * (fx * vx + fy * vy + fz * vz)
    return (j11 * alpha_rate, j21 * alpha_rate + j22 * beta_rate, j33 * gamma_rate)


def condition_number(point: Vec3, geometry: Geometry) -> float:
    """2-norm condition number of the inverse Jacobian J_i at a pedal point.

    Unlike ``inverse_jacobian`` this reports values above geometry.max_condition instead of
    raising, so that workspace maps can show how near a singularity a point is.

    Args:
        point: pedal centre F in {O-XYZ}, mm.
        geometry: the mechanism.

    Returns:
        σmax/σmin of J_i, ≥ 1, dimensionless.

    Raises:
        KinematicsError: as ``joint_angles``, or J_i exactly singular (an actuator's line through
            its joint axis).
    """
    cond = _condition(_jacobian_rows(point, geometry))
    if math.isinf(cond):
        raise KinematicsError(
            f"inverse Jacobian is singular at {_fmt(point)} (an actuator's line passes through "
            "its joint axis)"
        )
    return cond
