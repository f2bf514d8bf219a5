"""A training session as the controller receives it: mode, path, FPVC parameters, program, safety.

Sessions arrive from the backend's ``start`` message (or the command line) and are validated
twice: by the backend, and here against the robot's own hard caps (``validate_against``), so a
session can never ask a robot for more than its device file allows. Every model is frozen and
forbids unknown fields; a bad value is a ``ValueError`` (pydantic's ``ValidationError`` or
``SessionLimitError``) naming the field.

Program: approach (position control from where the pedal stands to the path's start, at
``program.approach_speed_mm_s``; ``controller.approach``) → warm-up (passive,
``program.warmup_s``) → active FPVC training → cool-down (passive, ``program.cooldown_s``) →
stopped. The active phase lasts ``duration_s`` of running time or
until ``cycle_target`` cycles are completed in it, whichever comes first; time spent paused
counts toward no phase.

Segments: a session with ``segments`` (``SegmentSpec``, at most ``MAX_SEGMENTS``) runs approach →
the segments in order → stopped instead: each segment is passive (the planner moves the pedal
at its speed), active-assisted (FPVC with a minimum assisting speed) or active (FPVC), for its
running time, in its direction (MOTomed). Such a session has no ``duration_s``, no
``cycle_target`` and no warm-up or cool-down: the segments are the whole program.

Leg: a session with a ``leg`` (``LegSpec``: the patient's segment lengths, hip position and
range-of-motion limits; docs/leg-model.md) refuses a path or an approach whose hip or knee
angles leave the limits, and the supervisor's ``rom_limit`` guards them while it runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller import defaults
from controller.approach import (
    DEFAULT_SPEED_MM_S,
    MAX_SPEED_MM_S,
    ApproachError,
    ApproachPlan,
    plan_approach,
    start_point,
)
from controller.device import DeviceConfig, HardLimits
from controller.fpvc import DEFAULT_PARAMS, Direction, FPVCParams
from controller.kinematics import KinematicsError, Vec3, inverse
from controller.leg import (
    DEFAULT_HIP_EXTENSION_DEG,
    DEFAULT_HIP_FLEXION_DEG,
    DEFAULT_KNEE_EXTENSION_DEG,
    DEFAULT_KNEE_FLEXION_DEG,
    DEFAULT_MARGIN_DEG,
    LegError,
    LegModel,
    RomLimits,
    RomViolation,
    rom_violation,
    solve,
)
from controller.trajectory import Circle, Line, Trajectory

Mode = Literal["motomed", "cpm"]
Training = Literal["passive", "active_assisted", "active"]
SpasmResponse = Literal["hold", "release", "reverse"]

MAX_SEGMENTS: Final = 50
"""Most segments a session's program may have."""

DEFAULT_ASSIST_MIN_SPEED_MM_S: Final = 20.0
"""Minimum assisting speed of an active-assisted segment that gives none, mm/s (≈ 1.9
cycles/min on the 100 mm circle: slow enough that the patient's own push shows above it)."""

ALLOWED_PERIODS_S: Final = (0.002, 0.005, 0.01)
"""Control periods a session may ask for (s): 500, 200 and 100 Hz."""

REACH_SAMPLES: Final = 72
"""Path points checked for reach by ``SessionSpec.validate_for``."""

ROM_SAMPLES: Final = 360
"""Path points checked against the leg's range of motion (1° of the circle)."""

ROM_APPROACH_STEP_MM: Final = 5.0
"""Spacing of the approach's points checked against the range of motion, mm."""

_FROZEN: Final = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

CIRCLE_FIELDS: Final = frozenset({"center_mm", "radius_mm"})
LINE_FIELDS: Final = frozenset({"start_mm", "inclination_deg", "length_mm"})


class SessionLimitError(ValueError):
    """A session value beyond a device hard cap or outside the robot's reach.

    ``field`` is the dotted path of the offending session field (e.g. ``params.v_max_mm_s``).
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class TrajectorySpec(BaseModel):
    """The reference path in the sagittal plane, {O-XYZ} mm (DESIGN.md §5).

    ``kind="circle"`` (MOTomed) uses ``center_mm`` and ``radius_mm``, normal +X, positive
    direction counter-clockwise seen from +X. ``kind="line"`` (CPM) uses ``start_mm`` (P₀),
    ``inclination_deg`` (of d above +Y, toward +Z) and ``length_mm`` (the segment along d).
    Giving a field of the other kind a value other than its default is an error (a dump holds
    every field, so the defaults must pass); the defaults are the paper's paths.
    """

    model_config = _FROZEN

    kind: Literal["circle", "line"]
    center_mm: tuple[float, float, float] = Field(
        default=(0.0, -670.0, 470.0), description="Circle centre C, mm in {O-XYZ}."
    )
    radius_mm: float = Field(
        default=100.0, ge=20.0, le=400.0, description="Circle radius, mm (20–400)."
    )
    start_mm: tuple[float, float, float] = Field(
        default=(0.0, -810.0, 290.0), description="Line start P₀, mm in {O-XYZ}."
    )
    inclination_deg: float = Field(
        default=10.0, ge=-80.0, le=80.0, description="Line inclination above +Y toward +Z, deg."
    )
    length_mm: float = Field(
        default=250.0, ge=50.0, le=1000.0, description="Line segment length along d, mm (50–1000)."
    )

    @model_validator(mode="after")
    def _fields_match_kind(self) -> Self:
        foreign = LINE_FIELDS if self.kind == "circle" else CIRCLE_FIELDS
        fields = type(self).model_fields
        stray = sorted(
            name
            for name in foreign & self.model_fields_set
            if getattr(self, name) != fields[name].default
        )
        if stray:
            raise ValueError(f"{stray[0]} does not apply to a {self.kind} trajectory")
        return self

    def build(self) -> Trajectory:
        """The trajectory object the planner uses."""
        if self.kind == "circle":
            return Circle(self.center_mm, self.radius_mm)
        return Line.from_inclination(self.start_mm, self.inclination_deg, self.length_mm)


class ProgramSpec(BaseModel):
    """The passive phases around the active training.

    ``warmup_s`` and ``cooldown_s``: running time of each passive phase, s (0 skips it; the
    paper's protocol has none, a clinical program typically uses 60–300 s).
    ``passive_speed_mm_s``: pedal speed along the path in the passive phases, mm/s (50 mm/s is
    4.8 cycles/min on the 100 mm circle).
    ``approach_speed_mm_s``: cruise speed of the approach that brings the pedal from where it
    stands to the path's start before everything else, mm/s (gentle ramps either side; at most
    60 mm/s and the device's pedal-speed cap).
    """

    model_config = _FROZEN

    warmup_s: float = Field(default=0.0, ge=0.0, le=3600.0, description="Warm-up time, s.")
    cooldown_s: float = Field(default=0.0, ge=0.0, le=3600.0, description="Cool-down time, s.")
    passive_speed_mm_s: float = Field(
        default=50.0, gt=0.0, le=300.0, description="Passive pedal speed, mm/s."
    )
    approach_speed_mm_s: float = Field(
        default=DEFAULT_SPEED_MM_S,
        ge=1.0,
        le=MAX_SPEED_MM_S,
        description="Speed of the approach to the path's start, mm/s (1–60, within the "
        "device's pedal-speed cap).",
    )


class SafetyConfig(BaseModel):
    """Thresholds of the safety supervisor (``controller.safety``), each with its unit.

    Which trigger leads where is documented in ``controller.safety``. ``None`` for a limit means
    the device's hard cap.
    """

    model_config = _FROZEN

    mcf_limit_n: float | None = Field(
        default=None,
        gt=0.0,
        description="|MCF| above which the session faults, N (None: the device's max_mcf_n).",
    )
    spasm_threshold_n: float = Field(
        default=120.0,
        gt=0.0,
        description="|filtered MCF| above which, held for spasm_min_s, a spasm is declared, N "
        "(the paper's subjects peaked at 74 N).",
    )
    spasm_min_s: float = Field(
        default=0.1, ge=0.02, le=2.0, description="How long above the threshold makes a spasm, s."
    )
    spasm_pause_s: float = Field(
        default=3.0, ge=0.5, le=60.0, description="Hold at rest after a spasm before resuming, s."
    )
    resume_speed_factor: float = Field(
        default=0.5,
        gt=0.0,
        le=1.0,
        description="Tangential speed factor after a spasm resume (reduced speed), 1.",
    )
    reduced_speed_s: float = Field(
        default=30.0,
        ge=0.0,
        le=3600.0,
        description="Running time the reduced speed lasts after a spasm resume, s.",
    )
    max_spasms: int = Field(
        default=3,
        ge=1,
        le=20,
        description="More spasms than this within spasm_window_s end the session (safe stop).",
    )
    spasm_window_s: float = Field(
        default=60.0, ge=1.0, le=3600.0, description="Window of the spasm count, s."
    )
    max_position_error_mm: float | None = Field(
        default=None,
        gt=0.0,
        description="|signed trajectory error| above which the session faults, mm "
        "(None: the device's max_position_error_mm).",
    )
    stale_periods: float = Field(
        default=defaults.STALE_PERIODS,
        ge=1.0,
        le=50.0,
        description="A position or force sample older than this many periods is stale (2 = 2T).",
    )
    frozen_force_s: float = Field(
        default=0.1,
        ge=0.01,
        le=5.0,
        description="A force reading bit-identical for this long is frozen, s (a live sensor's "
        "noise always moves its last bits).",
    )
    # 10 late ticks are 20 ms at 500 Hz: a command held that long moves the pedal at most
    # 3.2 mm at the 160 mm/s cap, while 3 (6 ms) faulted an idle robot on any scheduler hiccup
    # of a shared machine. Longer stalls are the watchdog thread's to catch.
    max_missed_deadlines: int = Field(
        default=defaults.MAX_MISSED_DEADLINES,
        ge=1,
        le=1000,
        description="Consecutive ticks started a whole period late that make a deadline streak "
        "(a fault on a robot that enforces deadlines, else a recorded timing warning).",
    )
    motion_tolerance_mm_s: float = Field(
        default=20.0,
        gt=0.0,
        le=200.0,
        description="Measured-vs-commanded actuator speed difference tolerated, mm/s (covers "
        "the actuators' lag at full acceleration).",
    )
    actuator_lag_s: float = Field(
        default=0.05,
        ge=0.001,
        le=0.5,
        description="Time constant of the actuators' velocity loop in the supervisor's "
        "runaway/stall model, s.",
    )
    runaway_s: float = Field(
        default=0.1,
        ge=0.01,
        le=5.0,
        description="How long an actuator may move faster than commanded (or against it), s.",
    )
    stall_s: float = Field(
        default=0.3,
        ge=0.01,
        le=5.0,
        description="How long an actuator may lag a non-zero command (not moving), s.",
    )

    spasm_response: SpasmResponse = Field(
        default="hold",
        description="What the robot does on a spasm: hold (stop and hold at rest), release "
        "(back off spasm_release_mm along the path, then hold) or reverse (back off, then go "
        "on in the opposite direction after the hold).",
    )
    spasm_release_mm: float = Field(
        default=20.0,
        gt=0.0,
        le=100.0,
        description="Release/reverse: how far the pedal backs off along the path, mm.",
    )
    spasm_release_speed_mm_s: float = Field(
        default=10.0,
        gt=0.0,
        le=50.0,
        description="Release/reverse: the pedal's speed while it backs off, mm/s.",
    )

    @model_validator(mode="after")
    def _spasm_below_limit(self) -> Self:
        if self.mcf_limit_n is not None and self.spasm_threshold_n >= self.mcf_limit_n:
            raise ValueError(
                f"spasm_threshold_n ({self.spasm_threshold_n} N) must be below mcf_limit_n "
                f"({self.mcf_limit_n} N)"
            )
        return self

    def effective_mcf_limit_n(self, limits: HardLimits) -> float:
        """The |MCF| fault threshold in force: the session's limit within the hard cap, N."""
        if self.mcf_limit_n is None:
            return limits.max_mcf_n
        return min(self.mcf_limit_n, limits.max_mcf_n)

    def effective_position_error_mm(self, limits: HardLimits) -> float:
        """The |signed error| fault threshold in force, mm."""
        if self.max_position_error_mm is None:
            return limits.max_position_error_mm
        return min(self.max_position_error_mm, limits.max_position_error_mm)


DEFAULT_SAFETY: Final = SafetyConfig()


class RomSpec(BaseModel):
    """The range-of-motion limits a session keeps the patient within, degrees (the clinical
    convention of ``controller.leg``: 0° hip = thigh hanging down, 0° knee = straight). The
    defaults are the AAOS normal ranges (``controller.leg``); a therapist sets the patient's."""

    model_config = _FROZEN

    hip_flexion_deg: float = Field(
        default=DEFAULT_HIP_FLEXION_DEG, ge=0.0, le=150.0, description="Most hip flexion, °."
    )
    hip_extension_deg: float = Field(
        default=DEFAULT_HIP_EXTENSION_DEG,
        ge=-90.0,
        le=60.0,
        description="Most hip extension beyond neutral, ° (negative: the hip must stay flexed "
        "by at least that much).",
    )
    knee_flexion_deg: float = Field(
        default=DEFAULT_KNEE_FLEXION_DEG, ge=0.0, le=160.0, description="Most knee flexion, °."
    )
    knee_extension_deg: float = Field(
        default=DEFAULT_KNEE_EXTENSION_DEG,
        ge=0.0,
        le=120.0,
        description="Least knee flexion, ° (0: full extension allowed).",
    )
    margin_deg: float = Field(
        default=DEFAULT_MARGIN_DEG,
        ge=0.0,
        le=20.0,
        description="How far past a limit the running session may go before rom_limit stops it, °.",
    )

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        try:
            self.limits()
        except LegError as exc:
            raise ValueError(str(exc)) from exc
        return self

    def limits(self) -> RomLimits:
        """The limits as ``controller.leg`` takes them."""
        return RomLimits(
            self.hip_flexion_deg, self.hip_extension_deg, self.knee_flexion_deg,
            self.knee_extension_deg, self.margin_deg,
        )  # fmt: skip


class LegSpec(BaseModel):
    """The patient's leg for this session (``controller.leg``): link lengths from the subject,
    the hip's position in {O-XYZ} measured at set-up (or its default from the seat), the ankle's
    offset from the pedal centre, and the range-of-motion limits. mm and degrees."""

    model_config = _FROZEN

    thigh_mm: float = Field(ge=150.0, le=800.0, description="Hip to knee, mm.")
    calf_mm: float = Field(ge=150.0, le=800.0, description="Knee to ankle, mm.")
    hip_mm: tuple[float, float] = Field(
        description="The hip joint (Y, Z), mm in {O-XYZ}, in the sagittal plane x = 0."
    )
    ankle_offset_mm: tuple[float, float] = Field(
        default=(0.0, 0.0), description="The ankle relative to the pedal centre (Y, Z), mm."
    )
    rom: RomSpec = RomSpec()
    hip_source: Literal["measured", "seat"] = Field(
        default="measured",
        description="Where hip_mm comes from: measured at set-up, or the default from the "
        "subject's height and the robot's seat.",
    )

    def model(self) -> LegModel:
        """The leg as ``controller.leg`` takes it."""
        return LegModel(
            self.thigh_mm, self.calf_mm, self.hip_mm[0], self.hip_mm[1],
            self.ankle_offset_mm[0], self.ankle_offset_mm[1],
        )  # fmt: skip


def _at(point: Vec3) -> str:
    return f"({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) mm"


def check_rom(leg: LegSpec, points: tuple[Vec3, ...], place_of: Callable[[int], str]) -> None:
    """Refuse points the leg cannot take within its limits (no margin); ``place_of(i)`` says
    where point ``i`` lies ("at 25 % of the path"). The refusal names the worst point: the
    first the leg cannot reach, else the one furthest past a limit.

    Raises:
        SessionLimitError: naming ``trajectory``, the joint, the angle, the limit and the
            point.
    """
    model = leg.model()
    limits = leg.rom.limits()
    worst: tuple[float, int, RomViolation] | None = None
    for i, point in enumerate(points):
        try:
            hip_deg, knee_deg = solve(point[1], point[2], model)
        except LegError as exc:
            raise SessionLimitError(
                "trajectory", f"{place_of(i)}, pedal at {_at(point)}: {exc}"
            ) from exc
        violation = rom_violation(hip_deg, knee_deg, limits)
        if violation is not None:
            excess = abs(violation.angle_deg - violation.limit_deg)
            if worst is None or excess > worst[0]:
                worst = (excess, i, violation)
    if worst is not None:
        _, i, violation = worst
        raise SessionLimitError(
            "trajectory", f"{violation.describe()} {place_of(i)}, pedal at {_at(points[i])}"
        )


class SegmentSpec(BaseModel):
    """One segment of a session's program: a training mode for a running time.

    ``training``: "passive" (the robot moves the leg along the path at ``speed_mm_s``),
    "active_assisted" (FPVC, but never slower than ``min_speed_mm_s`` along the path in the
    direction of travel) or "active" (FPVC as the paper's). ``direction`` (MOTomed only):
    the segment's direction, None to keep the session's current one. ``speed_mm_s`` is for
    passive segments only (None: ``program.passive_speed_mm_s``), ``min_speed_mm_s`` for
    active-assisted only (None: ``DEFAULT_ASSIST_MIN_SPEED_MM_S``), ``params`` for the FPVC
    segments only (None: the session's parameters).
    """

    model_config = _FROZEN

    training: Training
    duration_s: float = Field(gt=0.0, le=4 * 3600.0, description="Running time, s.")
    direction: Direction | None = Field(
        default=None,
        description="MOTomed: the direction of this segment (None: the session's current one).",
    )
    speed_mm_s: float | None = Field(
        default=None,
        gt=0.0,
        le=300.0,
        description="Passive: pedal speed along the path, mm/s (None: program.passive_speed_mm_s).",
    )
    min_speed_mm_s: float | None = Field(
        default=None,
        gt=0.0,
        le=300.0,
        description="Active-assisted: the minimum assisting speed along the path, mm/s (None: "
        f"{DEFAULT_ASSIST_MIN_SPEED_MM_S:g} mm/s).",
    )
    params: FPVCParams | None = Field(
        default=None,
        description="Active/active-assisted: this segment's FPVC parameters (None: the session's).",
    )
    label: str = Field(
        default="",
        max_length=60,
        # Printable characters only, the rule of every text the backend takes (backend.text).
        pattern=r"^[^\u0000-\u001f\u007f-\u009f]*$",
        description="The therapist's name for it.",
    )

    @model_validator(mode="after")
    def _fields_match_training(self) -> Self:
        if self.speed_mm_s is not None and self.training != "passive":
            raise ValueError(f"speed_mm_s applies to passive segments only, not {self.training}")
        if self.min_speed_mm_s is not None and self.training != "active_assisted":
            raise ValueError(
                f"min_speed_mm_s applies to active_assisted segments only, not {self.training}"
            )
        if self.params is not None and self.training == "passive":
            raise ValueError("params apply to active and active_assisted segments only")
        return self

    def passive_speed_mm_s(self, program: ProgramSpec) -> float:
        """The pedal speed of a passive segment, mm/s."""
        return program.passive_speed_mm_s if self.speed_mm_s is None else self.speed_mm_s

    def assist_min_speed_mm_s(self) -> float:
        """The minimum assisting speed of an active-assisted segment, mm/s."""
        if self.min_speed_mm_s is None:
            return DEFAULT_ASSIST_MIN_SPEED_MM_S
        return self.min_speed_mm_s


def _default_trajectory(mode: object) -> dict[str, str]:
    return {"kind": "line" if mode == "cpm" else "circle"}


class SessionSpec(BaseModel):
    """One training session.

    ``mode``: "motomed" (circle, direction from ``direction``) or "cpm" (line, direction from
    the MCF sign; ``direction`` is ignored). ``trajectory`` defaults to the paper's path of the
    mode. ``duration_s`` (active running time, s) and/or ``cycle_target`` (cycles completed in
    the active phase) end the active phase; at least one is required. ``period_s``: control
    period (0.002, 0.005 or 0.01 s).
    """

    model_config = _FROZEN

    session_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._:-]*$")
    mode: Mode
    trajectory: TrajectorySpec
    direction: Direction = "ccw"
    params: FPVCParams = DEFAULT_PARAMS
    program: ProgramSpec = ProgramSpec()
    duration_s: float | None = Field(default=None, gt=0.0, le=4 * 3600.0)
    cycle_target: int | None = Field(default=None, ge=1, le=100_000)
    safety: SafetyConfig = DEFAULT_SAFETY
    period_s: float = 0.002
    leg: LegSpec | None = Field(
        default=None,
        description="The patient's leg and range-of-motion limits (None: no leg model, no ROM "
        "checks — the simulated experiments have no subject).",
    )
    segments: tuple[SegmentSpec, ...] = Field(
        default=(),
        max_length=MAX_SEGMENTS,
        description="The program's segments in order (empty: the classic warm-up → active → "
        "cool-down).",
    )

    @model_validator(mode="before")
    @classmethod
    def _trajectory_for_mode(cls, data: object) -> object:
        if isinstance(data, dict) and data.get("trajectory") is None:
            return {**data, "trajectory": _default_trajectory(data.get("mode"))}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        wanted = "line" if self.mode == "cpm" else "circle"
        if self.trajectory.kind != wanted:
            raise ValueError(
                f"trajectory.kind must be {wanted!r} for mode {self.mode!r}, "
                f"got {self.trajectory.kind!r}"
            )
        if self.segments:
            self._segments_consistent()
        elif self.duration_s is None and self.cycle_target is None:
            raise ValueError("give duration_s or cycle_target (or both) to end the session")
        if not any(math.isclose(self.period_s, p, rel_tol=1e-9) for p in ALLOWED_PERIODS_S):
            allowed = ", ".join(f"{p:g}" for p in ALLOWED_PERIODS_S)
            raise ValueError(f"period_s must be one of {allowed} s, got {self.period_s}")
        return self

    def _segments_consistent(self) -> None:
        for name in ("duration_s", "cycle_target"):
            if getattr(self, name) is not None:
                raise ValueError(f"{name} must be null in a session with segments")
        for name in ("warmup_s", "cooldown_s"):
            if getattr(self.program, name) != 0.0:
                raise ValueError(f"program.{name} must be 0 in a session with segments")
        for i, segment in enumerate(self.segments):
            if self.mode == "cpm" and segment.direction is not None:
                raise ValueError(
                    f"segments.{i}.direction must be null for mode 'cpm' (the patient's push "
                    "sets the shuttle's heading)"
                )
            if segment.training == "active_assisted":
                v_max = (segment.params or self.params).v_max_mm_s
                if segment.assist_min_speed_mm_s() > v_max:
                    raise ValueError(
                        f"segments.{i}.min_speed_mm_s ({segment.assist_min_speed_mm_s():g} mm/s) "
                        f"must not exceed the segment's params.v_max_mm_s ({v_max:g} mm/s)"
                    )

    def total_duration_s(self) -> float | None:
        """The program's planned running time, s: the segments' sum, or ``duration_s`` (the
        active phase's; None with a cycle target alone)."""
        if self.segments:
            return math.fsum(segment.duration_s for segment in self.segments)
        return self.duration_s

    def ticks(self, seconds: float) -> int:
        """A duration in s as a whole number of control periods (rounded)."""
        return round(seconds / self.period_s)

    def validate_against(self, limits: HardLimits) -> None:
        """Refuse session values beyond the device's hard caps.

        Raises ``SessionLimitError`` (a ValueError) naming the session field and the cap.
        """
        caps: list[tuple[str, float | None, str, float]] = [
            ("params.v_max_mm_s", self.params.v_max_mm_s, "max_pedal_speed_mm_s",
             limits.max_pedal_speed_mm_s),
            ("program.passive_speed_mm_s", self.program.passive_speed_mm_s,
             "max_pedal_speed_mm_s", limits.max_pedal_speed_mm_s),
            ("program.approach_speed_mm_s", self.program.approach_speed_mm_s,
             "max_pedal_speed_mm_s", limits.max_pedal_speed_mm_s),
            ("safety.mcf_limit_n", self.safety.mcf_limit_n, "max_mcf_n", limits.max_mcf_n),
            ("safety.max_position_error_mm", self.safety.max_position_error_mm,
             "max_position_error_mm", limits.max_position_error_mm),
            ("safety.spasm_release_speed_mm_s", self.safety.spasm_release_speed_mm_s,
             "max_pedal_speed_mm_s", limits.max_pedal_speed_mm_s),
        ]  # fmt: skip
        speed_cap = ("max_pedal_speed_mm_s", limits.max_pedal_speed_mm_s)
        for i, segment in enumerate(self.segments):
            caps += [
                (f"segments.{i}.speed_mm_s", segment.speed_mm_s, *speed_cap),
                (f"segments.{i}.min_speed_mm_s", segment.min_speed_mm_s, *speed_cap),
                (f"segments.{i}.params.v_max_mm_s",
                 None if segment.params is None else segment.params.v_max_mm_s, *speed_cap),
            ]  # fmt: skip
        for field, value, cap_name, cap in caps:
            if value is not None and value > cap:
                raise SessionLimitError(
                    field, f"{value:g} exceeds the device's hard cap {cap_name} = {cap:g}"
                )
        mcf_limit = self.safety.effective_mcf_limit_n(limits)
        if self.safety.spasm_threshold_n >= mcf_limit:
            raise SessionLimitError(
                "safety.spasm_threshold_n",
                f"{self.safety.spasm_threshold_n:g} N must be below the MCF limit {mcf_limit:g} N",
            )

    def validate_for(self, device: DeviceConfig) -> None:
        """``validate_against(device.limits)``, and check the path lies inside the robot's reach.

        Every sampled path point must be reachable with each actuator at least the stroke
        margin inside its stroke window. Raises ``SessionLimitError`` naming the field.
        """
        self.validate_against(device.limits)
        geometry = device.geometry
        margin = device.limits.stroke_margin_mm
        low, high = geometry.stroke_min_mm + margin, geometry.stroke_max_mm - margin
        for point in self.trajectory.build().sample(REACH_SAMPLES):
            try:
                lengths = inverse(point, geometry)
            except KinematicsError as exc:
                raise SessionLimitError("trajectory", f"unreachable: {exc}") from exc
            for i, length in enumerate(lengths):
                if not low <= length <= high:
                    raise SessionLimitError(
                        "trajectory",
                        f"at ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) mm actuator "
                        f"{i + 1} needs {length:.1f} mm, outside {low:g}–{high:g} mm "
                        f"(stroke less the {margin:g} mm margin)",
                    )
        self.validate_rom()

    def validate_rom(self) -> None:
        """Check the path against the patient's range of motion (nothing without a ``leg``).

        Raises ``SessionLimitError`` naming ``trajectory``, the joint, its angle and the
        place on the path (percent of the path from its start, and the pedal point).
        """
        if self.leg is not None:
            check_rom(self.leg, self.trajectory.build().sample(ROM_SAMPLES),
                      lambda i: f"at {100.0 * i / ROM_SAMPLES:.0f} % of the path")  # fmt: skip

    def plan_approach(self, device: DeviceConfig, pedal_mm: Vec3) -> ApproachPlan:
        """The approach from the pedal at ``pedal_mm`` ({O-XYZ}, mm) to the path's start, at
        ``program.approach_speed_mm_s``, proved runnable on ``device`` (``controller.approach``).

        Raises ``SessionLimitError`` naming ``trajectory`` (its start cannot be reached safely
        from where the pedal stands) with the point and the actuator at fault, or the joint
        that the approach would take beyond the leg's range of motion.
        """
        try:
            plan = plan_approach(
                pedal_mm, start_point(self.trajectory.build()), self.program.approach_speed_mm_s,
                device.geometry, stroke_margin_mm=device.limits.stroke_margin_mm,
            )  # fmt: skip
        except ApproachError as exc:
            raise SessionLimitError("trajectory", f"start cannot be reached: {exc}") from exc
        if self.leg is not None:
            steps = max(1, math.ceil(plan.length_mm / ROM_APPROACH_STEP_MM))
            (ax, ay, az), (bx, by, bz) = plan.from_mm, plan.to_mm
            points = tuple(
                (ax + (bx - ax) * j / steps, ay + (by - ay) * j / steps, az + (bz - az) * j / steps)
                for j in range(steps + 1)
            )
            length = plan.length_mm
            check_rom(
                self.leg, points,
                lambda j: f"on the approach to the path's start, {length * j / steps:.0f} mm "
                f"of its {length:.0f} mm",
            )  # fmt: skip
        return plan
