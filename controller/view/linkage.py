"""Every point of the HE-LRR linkage, for drawing (pure; DESIGN.md §5 frames, millimetres).

Points in {O-XYZ} (X along OA₂, Y along OA₁, +Z up), with R = R_y(β)·R_x(α):

- ``o``: the universal joint, the origin.
- ``a1`` = (0, a1, 0), ``a2`` = (a2, 0, 0): the base ends of actuators 1 and 2.
- ``b`` = R·(0, 0, l_OB): the point of OD that carries the actuator brackets;
  ``b1`` = R·(0, b1, l_OB), ``b2`` = R·(b2, 0, l_OB): the rod ends of actuators 1 and 2.
- ``d`` = R·(0, 0, l1): the knee (revolute joint, axis X_D = R·X).
- ``f`` = d + R·R_x(γ)·(0, 0, l2): the pedal centre (Eq. 1).
- Actuator 3 spans the elbow at D. ``c`` lies on OD at m1 from D (toward O) and ``c3`` is ``c``
  moved a3 across OD; ``c1`` lies on DF at m2 from D (toward F) and ``c2`` is ``c1`` moved b3
  across DF; actuator 3 runs from ``c3`` to ``c2`` (Table 1: l03 = |C₂C₃|, a3 = |CC₃|,
  b3 = |C₁C₂|, m1 = |CD|, m2 = |C₁D|).

Reading of the figure: the paper does not say to which side the offsets a3 and b3 point. Both
point to the inside of the elbow — a3 from OD toward DF, b3 from DF toward OD, in the plane of
the two links. In that reading the angle C₃DC₂ equals the inner knee angle π − γ minus the two
offset angles atan(a3/m1) and atan(b3/m2), so |C₂C₃|² = A² + B² − 2AB·cos(π − γ − δ)
= A² + B² + 2AB·cos(γ + δ), which is Eq. 8 exactly; an offset pointing outward would flip the
sign of its angle inside δ and contradict Eq. 8. The tests check every actuator's mount distance
against ``controller.kinematics.actuator_lengths``.

Everything here is plain ``math`` on floats and takes its state as arguments.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller.kinematics import Geometry, JointAngles, Vec3, angles_from_lengths

__all__ = [
    "LinkagePoints",
    "actuator_mounts",
    "linkage_from_lengths",
    "linkage_points",
]


class LinkagePoints(NamedTuple):
    """All the drawn points of the linkage in {O-XYZ}, millimetres (see the module docstring)."""

    o: Vec3
    a1: Vec3
    a2: Vec3
    b: Vec3
    b1: Vec3
    b2: Vec3
    c: Vec3
    c3: Vec3
    d: Vec3
    c1: Vec3
    c2: Vec3
    f: Vec3


def _rotate(cos_a: float, sin_a: float, cos_b: float, sin_b: float, v: Vec3) -> Vec3:
    """R_y(β)·R_x(α)·v for a local vector v (any length unit; returns the same unit)."""
    x, y, z = v
    y1 = cos_a * y - sin_a * z
    z1 = sin_a * y + cos_a * z
    return (cos_b * x + sin_b * z1, y1, -sin_b * x + cos_b * z1)


def linkage_points(angles: JointAngles, geometry: Geometry) -> LinkagePoints:
    """Positions of every drawn point of the linkage at a joint-angle set.

    Args:
        angles: α, β, γ in radians (DESIGN.md §5 conventions).
        geometry: the mechanism, millimetres.

    Returns:
        The points in {O-XYZ}, millimetres; ``f`` equals
        ``controller.kinematics.pedal_position(angles, geometry)`` and |b1 − a1|, |b2 − a2|,
        |c2 − c3| equal ``actuator_lengths(angles, geometry)`` (without its stroke check).

    Raises:
        ValueError: a non-finite angle (a NaN must never reach the scene).
    """
    alpha, beta, gamma = angles
    if not (math.isfinite(alpha) and math.isfinite(beta) and math.isfinite(gamma)):
        raise ValueError(f"joint angles must be finite, got {tuple(angles)}")
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    cg, sg = math.cos(gamma), math.sin(gamma)
    l1 = geometry.l1_mm
    l_ob = geometry.l_ob_mm

    def world(v: Vec3) -> Vec3:
        return _rotate(ca, sa, cb, sb, v)

    # In the frame of OD (before R): DF points along (0, −sin γ, cos γ); the inside of the
    # elbow is −Y for OD and (0, −cos γ, −sin γ) for DF (the side facing O).
    inside_od_y = -geometry.a3_mm
    along_df = (0.0, -sg, cg)
    inside_df = (0.0, -cg, -sg)
    m2 = geometry.m2_mm
    b3 = geometry.b3_mm
    l2 = geometry.l2_mm
    c1_local = (0.0, m2 * along_df[1], l1 + m2 * along_df[2])
    c2_local = (
        0.0,
        c1_local[1] + b3 * inside_df[1],
        c1_local[2] + b3 * inside_df[2],
    )
    f_local = (0.0, l2 * along_df[1], l1 + l2 * along_df[2])
    return LinkagePoints(
        o=(0.0, 0.0, 0.0),
        a1=(0.0, geometry.a1_mm, 0.0),
        a2=(geometry.a2_mm, 0.0, 0.0),
        b=world((0.0, 0.0, l_ob)),
        b1=world((0.0, geometry.b1_mm, l_ob)),
        b2=world((geometry.b2_mm, 0.0, l_ob)),
        c=world((0.0, 0.0, l1 - geometry.m1_mm)),
        c3=world((0.0, inside_od_y, l1 - geometry.m1_mm)),
        d=world((0.0, 0.0, l1)),
        c1=world(c1_local),
        c2=world(c2_local),
        f=world(f_local),
    )


def linkage_from_lengths(lengths_mm: Vec3, geometry: Geometry) -> LinkagePoints:
    """Positions of every drawn point of the linkage at measured actuator lengths.

    Args:
        lengths_mm: l01, l02, l03 pin to pin, mm.
        geometry: the mechanism, millimetres.

    Returns:
        As ``linkage_points``.

    Raises:
        controller.kinematics.KinematicsError: the lengths are outside the stroke or close no
            triangle (as ``angles_from_lengths``).
    """
    return linkage_points(angles_from_lengths(lengths_mm, geometry), geometry)


def actuator_mounts(points: LinkagePoints) -> tuple[tuple[Vec3, Vec3], ...]:
    """The (base end, rod end) mount points of actuators 1, 2 and 3, millimetres.

    Args:
        points: the linkage as ``linkage_points`` returns it.

    Returns:
        ((a1, b1), (a2, b2), (c3, c2)); the distance within each pair is that actuator's
        pin-to-pin length.
    """
    return ((points.a1, points.b1), (points.a2, points.b2), (points.c3, points.c2))
