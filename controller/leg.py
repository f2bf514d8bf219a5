"""The patient's leg in the sagittal plane: hip and knee angles for a pedal position.

A pure module (no I/O, plain floats: the loop calls ``estimate_angles`` every tick, and
``controller.core`` compiles it with the rest of the per-tick core).

Model (docs/leg-model.md). The leg is two rigid links in the robot's sagittal plane x = 0 of
{O-XYZ} (DESIGN.md §5): the thigh from the hip joint H to the knee K (``thigh_mm``), the calf
from the knee to the ankle A (``calf_mm``), both from the subject's measurements (Table 2 of the
paper). The foot is strapped to the pedal, so the ankle is the pedal centre F plus a fixed
offset (``ankle_offset_y_mm``, ``ankle_offset_z_mm``, robot frame). The hip is fixed for the
session (the patient sits; ``hip_y_mm``, ``hip_z_mm`` measured at set-up, or
``default_hip_mm`` from the subject's height and the robot's seat). The patient faces +Y (the
robot's column stands at O, the pedal reaches toward the seat on the −Y side).

Angles, degrees, in the clinical convention (neutral zero, Norkin & White):

- hip flexion: the thigh's angle from the downward vertical (−Z) toward the front (+Y) —
  0° thigh hanging straight down (standing), 90° thigh horizontal (seated), negative values
  are extension (thigh behind the vertical). The trunk is taken upright: a reclined backrest
  adds its recline to every true hip flexion, so the set-up should measure the hip with the
  patient seated as trained.
- knee flexion: the angle between the thigh's line and the calf — 0° straight, positive
  flexed.

Which knee solution. For a given hip–ankle distance r two knee positions satisfy both link
lengths, mirror images about the line H→A. The knee flexes (the calf turns backward, toward
−Y, relative to the thigh); it does not hyperextend. With the patient facing +Y that puts the
knee on the left of H→A (seen from +X, +Y to the right and +Z up: counter-clockwise from it,
in front of and above the line), and the knee angle is the law-of-cosines angle in [0°, 180°],
never negative. The other solution is the same leg bent backward at the knee, which no joint
does.

Reach. Beyond r = thigh + calf the leg cannot be stretched; below |thigh − calf| it cannot
fold. ``solve`` raises ``LegError`` there (planning refuses such a path); ``estimate_angles``,
for the loop, clamps instead (a leg out of reach reads as straight, or folded) because a tick
must return numbers: the planning checks already refused such a path, and the other triggers
(position error, MCF) act on a pedal dragged away from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

_DEG: Final = 180.0 / math.pi

# Clinical norms for the default range-of-motion limits, degrees: the American Academy of
# Orthopaedic Surgeons' normal values (AAOS, "Joint Motion: Method of Measuring and Recording",
# 1965; repeated in Norkin & White, "Measurement of Joint Motion: A Guide to Goniometry",
# 5th ed., 2016, Appendix A): hip flexion 0–120°, hip extension 0–30°, knee flexion 0–135°,
# knee extension to 0° (full extension; no hyperextension is trained).
DEFAULT_HIP_FLEXION_DEG: Final = 120.0
DEFAULT_HIP_EXTENSION_DEG: Final = 30.0
DEFAULT_KNEE_FLEXION_DEG: Final = 135.0
DEFAULT_KNEE_EXTENSION_DEG: Final = 0.0

DEFAULT_MARGIN_DEG: Final = 5.0
"""How far past a limit the running session may go before ``rom_limit`` stops it, degrees: the
plan keeps the path within the limits; 5° covers the path error the FPVC allows (the pedal
tracks within a few mm, ≈ 1° of knee at these lengths) and the uncertainty of a hip measured
with a tape, without letting a real excursion through."""

# Anthropometric ratios (Winter, "Biomechanics and Motor Control of Human Movement", 4th ed.,
# 2009, Fig. 4.1, fractions of body height H): thigh (hip to knee) 0.245 H, calf (knee to
# ankle) 0.246 H, ankle height above the sole 0.039 H.
THIGH_PER_HEIGHT: Final = 0.245
CALF_PER_HEIGHT: Final = 0.246
ANKLE_PER_HEIGHT: Final = 0.039
HIP_ABOVE_SEAT_PER_HEIGHT: Final = 0.05
"""Hip joint centre above the seat surface, fraction of body height (≈ 85 mm at 1.70 m: the
greater trochanter over the ischial tuberosities; an approximation to be replaced by the
set-up's measurement)."""


class LegError(ValueError):
    """A leg model or pedal position the leg cannot take; the message names the quantity."""


@dataclass(frozen=True, slots=True)
class LegModel:
    """The patient's leg and where the hip is, mm, robot frame {O-XYZ} (sagittal plane).

    Raises:
        LegError: a non-finite value or a non-positive link length.
    """

    thigh_mm: float
    calf_mm: float
    hip_y_mm: float
    hip_z_mm: float
    ankle_offset_y_mm: float = 0.0
    ankle_offset_z_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("thigh_mm", "calf_mm", "hip_y_mm", "hip_z_mm"):
            if not math.isfinite(getattr(self, name)):
                raise LegError(f"{name} must be finite, got {getattr(self, name)!r}")
        for name in ("ankle_offset_y_mm", "ankle_offset_z_mm"):
            if not math.isfinite(getattr(self, name)):
                raise LegError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (self.thigh_mm > 0.0 and self.calf_mm > 0.0):
            raise LegError(
                f"thigh_mm and calf_mm must be > 0, got {self.thigh_mm!r}, {self.calf_mm!r}"
            )


@dataclass(frozen=True, slots=True)
class RomLimits:
    """The joint ranges the patient may be moved through, degrees (clinical convention above).

    Attributes:
        hip_flexion_deg: most hip flexion allowed.
        hip_extension_deg: most hip extension allowed (beyond neutral, as a positive number:
            the hip angle must stay ≥ −hip_extension_deg).
        knee_flexion_deg: most knee flexion allowed.
        knee_extension_deg: the most extended the knee may be, as the least knee flexion (0° =
            full extension; 15° for a patient who lacks the last 15°).
        margin_deg: how far past a limit a running session may go before ``rom_limit`` stops
            it (planning allows no margin).

    Raises:
        LegError: non-finite values or an empty range.
    """

    hip_flexion_deg: float = DEFAULT_HIP_FLEXION_DEG
    hip_extension_deg: float = DEFAULT_HIP_EXTENSION_DEG
    knee_flexion_deg: float = DEFAULT_KNEE_FLEXION_DEG
    knee_extension_deg: float = DEFAULT_KNEE_EXTENSION_DEG
    margin_deg: float = DEFAULT_MARGIN_DEG

    def __post_init__(self) -> None:
        for name in (
            "hip_flexion_deg", "hip_extension_deg", "knee_flexion_deg", "knee_extension_deg",
            "margin_deg",
        ):  # fmt: skip
            if not math.isfinite(getattr(self, name)):
                raise LegError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.hip_flexion_deg <= -self.hip_extension_deg:
            raise LegError("hip_flexion_deg must be above −hip_extension_deg (an empty range)")
        if self.knee_flexion_deg <= self.knee_extension_deg:
            raise LegError("knee_flexion_deg must be above knee_extension_deg (an empty range)")
        if self.margin_deg < 0.0:
            raise LegError(f"margin_deg must be ≥ 0, got {self.margin_deg!r}")


@dataclass(frozen=True, slots=True)
class RomViolation:
    """A joint angle outside its limit.

    Attributes:
        joint: "hip" or "knee"; limit: the ``RomLimits`` field crossed.
        angle_deg: the angle; limit_deg: the allowed extreme, as an angle (hip extension
            limit 30° is −30°).
    """

    joint: str
    limit: str
    angle_deg: float
    limit_deg: float

    def describe(self) -> str:
        """One line: "knee flexion 141.2° beyond the limit 135°"."""
        motion = "flexion" if self.limit.endswith("flexion_deg") else "extension"
        return f"{self.joint} {motion} {self.angle_deg:.1f}° beyond the limit {self.limit_deg:g}°"


def solve(pedal_y_mm: float, pedal_z_mm: float, leg: LegModel) -> tuple[float, float]:
    """Hip and knee flexion, degrees, for the pedal centre at (y, z) mm in {O-XYZ}.

    Raises:
        LegError: a non-finite position, or an ankle the leg cannot reach (too far to stretch
            to, or too near to fold to), naming the distance.
    """
    if not (math.isfinite(pedal_y_mm) and math.isfinite(pedal_z_mm)):
        raise LegError(f"pedal position ({pedal_y_mm!r}, {pedal_z_mm!r}) mm is not finite")
    u = pedal_y_mm + leg.ankle_offset_y_mm - leg.hip_y_mm
    w = pedal_z_mm + leg.ankle_offset_z_mm - leg.hip_z_mm
    r = math.sqrt(u * u + w * w)
    t, c = leg.thigh_mm, leg.calf_mm
    if r > t + c:
        raise LegError(
            f"the ankle is {r:.1f} mm from the hip, beyond the leg's reach {t + c:g} mm "
            f"(thigh {t:g} + calf {c:g})"
        )
    if r < abs(t - c) or r == 0.0:
        raise LegError(
            f"the ankle is {r:.1f} mm from the hip, nearer than the folded leg's {abs(t - c):g} mm"
        )
    return estimate_angles(pedal_y_mm, pedal_z_mm, leg)


def estimate_angles(pedal_y_mm: float, pedal_z_mm: float, leg: LegModel) -> tuple[float, float]:
    """Hip and knee flexion, degrees, for the pedal centre at (y, z) mm — the per-tick form.

    The same angles as ``solve`` where the leg reaches; out of reach, the law of cosines is
    clamped (the leg reads straight, or folded), so a tick always gets finite numbers for
    finite inputs. A handful of float operations: no allocation beyond the result.
    """
    u = pedal_y_mm + leg.ankle_offset_y_mm - leg.hip_y_mm
    w = pedal_z_mm + leg.ankle_offset_z_mm - leg.hip_z_mm
    r2 = u * u + w * w
    r = math.sqrt(r2)
    t, c = leg.thigh_mm, leg.calf_mm
    # Interior knee angle (thigh–calf), law of cosines.
    cos_knee = (t * t + c * c - r2) / (2.0 * t * c)
    if cos_knee > 1.0:
        cos_knee = 1.0
    elif cos_knee < -1.0:
        cos_knee = -1.0
    knee_deg = 180.0 - math.acos(cos_knee) * _DEG
    # Angle at the hip between H→A and the thigh; the thigh lies counter-clockwise of H→A.
    if r > 0.0:
        cos_hip = (t * t + r2 - c * c) / (2.0 * t * r)
        if cos_hip > 1.0:
            cos_hip = 1.0
        elif cos_hip < -1.0:
            cos_hip = -1.0
        thigh_rad = math.atan2(w, u) + math.acos(cos_hip)
    else:
        thigh_rad = 0.0
    # From the downward vertical (atan2 angle −90°) toward +Y.
    hip_deg = thigh_rad * _DEG + 90.0
    if hip_deg > 180.0:
        hip_deg -= 360.0
    return hip_deg, knee_deg


def knee_and_ankle(
    hip_deg: float, knee_deg: float, leg: LegModel
) -> tuple[float, float, float, float]:
    """Forward kinematics: (knee y, knee z, ankle y, ankle z), mm in {O-XYZ}, of the angles."""
    thigh = (hip_deg - 90.0) / _DEG
    calf = thigh - knee_deg / _DEG
    ky = leg.hip_y_mm + leg.thigh_mm * math.cos(thigh)
    kz = leg.hip_z_mm + leg.thigh_mm * math.sin(thigh)
    return ky, kz, ky + leg.calf_mm * math.cos(calf), kz + leg.calf_mm * math.sin(calf)


def pedal_of(hip_deg: float, knee_deg: float, leg: LegModel) -> tuple[float, float]:
    """Forward kinematics: the pedal centre (y, z), mm in {O-XYZ}, of hip and knee flexion."""
    _, _, ay, az = knee_and_ankle(hip_deg, knee_deg, leg)
    return ay - leg.ankle_offset_y_mm, az - leg.ankle_offset_z_mm


def rom_violation(
    hip_deg: float, knee_deg: float, limits: RomLimits, margin_deg: float = 0.0
) -> RomViolation | None:
    """The first limit the angles cross by more than ``margin_deg`` (hip first), else None."""
    if hip_deg > limits.hip_flexion_deg + margin_deg:
        return RomViolation("hip", "hip_flexion_deg", hip_deg, limits.hip_flexion_deg)
    if hip_deg < -limits.hip_extension_deg - margin_deg:
        return RomViolation("hip", "hip_extension_deg", hip_deg, -limits.hip_extension_deg)
    if knee_deg > limits.knee_flexion_deg + margin_deg:
        return RomViolation("knee", "knee_flexion_deg", knee_deg, limits.knee_flexion_deg)
    if knee_deg < limits.knee_extension_deg - margin_deg:
        return RomViolation("knee", "knee_extension_deg", knee_deg, limits.knee_extension_deg)
    return None


def default_leg_lengths_mm(height_mm: float) -> tuple[float, float]:
    """Thigh and calf length, mm, estimated from body height (Winter's ratios)."""
    return THIGH_PER_HEIGHT * height_mm, CALF_PER_HEIGHT * height_mm


def default_ankle_offset_mm(height_mm: float) -> tuple[float, float]:
    """The ankle relative to the pedal centre, (y, z) mm: the foot flat on the pedal, the ankle
    joint its height above the sole (Winter's ratio) straight above the pedal centre."""
    return 0.0, ANKLE_PER_HEIGHT * height_mm


def default_hip_mm(
    height_mm: float, seat_hip_y_mm: float, seat_surface_z_mm: float
) -> tuple[float, float]:
    """The hip joint (y, z), mm in {O-XYZ}, of a patient of ``height_mm`` on the robot's seat:
    at the seat's hip line along Y, above its surface by a fraction of the height."""
    return seat_hip_y_mm, seat_surface_z_mm + HIP_ABOVE_SEAT_PER_HEIGHT * height_mm


__all__ = [
    "DEFAULT_HIP_EXTENSION_DEG",
    "DEFAULT_HIP_FLEXION_DEG",
    "DEFAULT_KNEE_EXTENSION_DEG",
    "DEFAULT_KNEE_FLEXION_DEG",
    "DEFAULT_MARGIN_DEG",
    "LegError",
    "LegModel",
    "RomLimits",
    "RomViolation",
    "default_ankle_offset_mm",
    "default_hip_mm",
    "default_leg_lengths_mm",
    "estimate_angles",
    "knee_and_ankle",
    "pedal_of",
    "rom_violation",
    "solve",
]
