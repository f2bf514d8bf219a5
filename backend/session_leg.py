"""The patient's leg for a planned session: the controller's ``LegSpec`` completed from the
plan's set-up (``LegSetup``), the subject's measurements and range-of-motion limits, and the
robot's seat (docs/leg-model.md).

What comes from where:

- thigh and calf: the subject's Table 2 measurements; without them, estimated from the body
  height (Winter's ratios, ``controller.leg``); without either there is no leg model (the plan
  is checked without ROM limits and says so: ``leg`` is null).
- hip: measured at set-up (``leg.hip_mm``), else the default from the height and the seat the
  robot's device file describes; a robot without a seat (or no robot yet) and no measurement
  leaves no leg model.
- ankle offset: as set up, else straight above the pedal centre at 0.039 × height.
- limits: as set up for this session, else the subject's, else the clinical norms.
"""

from __future__ import annotations

from pydantic import ValidationError

from backend.errors import InvalidInput
from backend.models import Subject
from backend.schemas.sessions import LegSetup
from backend.schemas.subjects import ROM_FIELDS
from controller.device import DeviceConfig
from controller.leg import (
    CALF_PER_HEIGHT,
    THIGH_PER_HEIGHT,
    default_ankle_offset_mm,
    default_hip_mm,
    default_leg_lengths_mm,
)
from controller.session import LegSpec, RomSpec


def subject_rom(subject: Subject) -> RomSpec:
    """The subject's limits, the clinical norm for each one not set.

    Raises:
        InvalidInput: the subject's limits make an empty range (naming ``leg.rom``).
    """
    values = {
        name.removeprefix("rom_"): getattr(subject, name)
        for name in ROM_FIELDS
        if getattr(subject, name) is not None
    }
    try:
        return RomSpec(**values)
    except ValidationError as exc:
        message = exc.errors()[0]["msg"].removeprefix("Value error, ")
        raise InvalidInput("leg.rom", f"subject {subject.code}'s limits: {message}") from exc


def plan_leg(
    subject: Subject, setup: LegSetup | None, device: DeviceConfig | None
) -> LegSpec | None:
    """The session's leg, or None when the subject's lengths or the hip are unknown.

    Raises:
        InvalidInput: a hip given for a subject with neither segment lengths nor height
            (``leg.hip_mm``), or limits that make an empty range (``leg.rom``).
    """
    setup = setup or LegSetup()
    height = subject.height_mm
    thigh, calf = subject.thigh_length_mm, subject.calf_length_mm
    if thigh is None or calf is None:
        if height is None:
            if setup.hip_mm is not None:
                raise InvalidInput(
                    "leg.hip_mm",
                    f"subject {subject.code} has no thigh and calf lengths nor height: "
                    "record them to use a leg model",
                )
            return None
        estimated_thigh, estimated_calf = default_leg_lengths_mm(height)
        thigh = estimated_thigh if thigh is None else thigh
        calf = estimated_calf if calf is None else calf
    if height is None:
        height = (thigh + calf) / (THIGH_PER_HEIGHT + CALF_PER_HEIGHT)
    if setup.hip_mm is not None:
        hip, source = setup.hip_mm, "measured"
    elif device is not None and device.seat is not None:
        hip = default_hip_mm(height, device.seat.hip_y_mm, device.seat.surface_z_mm)
        source = "seat"
    else:
        return None
    ankle = setup.ankle_offset_mm or default_ankle_offset_mm(height)
    rom = setup.rom or subject_rom(subject)
    try:
        return LegSpec(
            thigh_mm=thigh, calf_mm=calf, hip_mm=hip, ankle_offset_mm=ankle, rom=rom,
            hip_source=source,
        )  # fmt: skip
    except ValidationError as exc:
        error = exc.errors()[0]
        field = ".".join(str(part) for part in error["loc"])
        raise InvalidInput(f"leg.{field}", error["msg"]) from exc


def replan_leg(
    subject: Subject, stored: dict[str, object] | None, device: DeviceConfig | None
) -> LegSpec | None:
    """The leg of a planned session moved to another robot (``device``, None while it reported
    none): a measured hip stays; a hip from the previous robot's seat is placed again on this
    one's, with the limits and ankle offset chosen at planning kept.

    Raises:
        InvalidInput: the new robot describes no seat for a hip that came from a seat
            (``leg.hip_mm``: measure it and plan again), or the limits of :func:`plan_leg`.
    """
    if stored is None:
        return plan_leg(subject, None, device)
    leg = LegSpec.model_validate(stored)
    if leg.hip_source == "measured":
        return leg
    if device is None or device.seat is None:
        raise InvalidInput(
            "leg.hip_mm",
            "the hip came from the previous robot's seat and this robot describes none: "
            "measure the hip and plan the session again",
        )
    return plan_leg(subject, LegSetup(ankle_offset_mm=leg.ankle_offset_mm, rom=leg.rom), device)
