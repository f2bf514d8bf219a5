"""The simulated HE-LRR: three velocity-controlled actuators, a force sensor and a patient.

``SimRobot`` is an equal implementation of ``controller.robot.base.Robot``. Time comes from an
injected clock (``now`` in seconds: a virtual clock in fast simulations, monotonic time in real
ones); each ``read()`` integrates the physics from the last integration time up to ``now()`` on
a fixed grid of substeps t = k·``substep_s`` (integer k), so a run is deterministic for a seed
and a sequence of clock readings.

Physics per actuator and substep dt:

- the drive's velocity loop is a first-order lag from set-point u to velocity v with time
  constant τ, discretised exactly for a set-point held over the substep
  (v ← v + (u − v)(1 − e^(−dt/τ))), then limited to the acceleration and speed limits;
- the length integrates v (trapezoidal rule) and stops hard at the stroke ends
  (``Geometry.stroke_min_mm``/``stroke_max_mm``), which zeroes the velocity into the stop and
  raises STROKE_LIMIT;
- disabled drives track u = 0 (a controlled stop) and brake at rest; an e-stop brakes at the
  acceleration limit at once and latches until ``enable()``.

Speed: the physics advances in blocks of ``patient_period_s`` on the substep grid (the patient
feels the pedal at every block end). Within a block with fixed inputs, an actuator that touches
no limit follows the recurrence in closed form — v_m = u + (v₀ − u)·q^m with q = e^(−dt/τ),
and the trapezoidal sum of the lengths as a geometric series — which is the same recurrence
to rounding, not an approximation of it. No limit is touched over the block when the first
substep's change is within the acceleration step (later ones are smaller), u within the speed
limit (v₀ always is: v only ever moves toward a set-point or is clipped to the limit, so it
stays between them), v_m outside the rest band when u = 0, and the length farther than
m·dt·v_max from both stops. Otherwise (an e-stop brake, a large step, a stop nearby)
that actuator steps substep by substep as written above. Every state is computed from the last
block end or input change (a command, enable, fault edge …), never from a read in between, so
reading more or less often never changes the motion.

The pedal is kinematically rigid: the velocity-controlled actuators are far stiffer than a leg,
so the patient's force does not move the pedal, it only shows on the force sensor. The pedal
position follows from ``controller.kinematics.forward``; every ``patient_period_s`` the
patient feels the pedal's position and velocity and answers with its force. The sensor reads
that force plus ``external_force_n`` (a manual push/pull, e.g. from the 3-D view), with an
offset, Gaussian noise and saturation at ±``force_saturation_n``.

Faults (``SimFault``) are injected for a time window with ``inject`` and act as their
docstrings say; each is what one of the safety supervisor's checks is meant to catch.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Final, Literal, Protocol

import numpy as np

from controller.device import DeviceConfig
from controller.kinematics import KinematicsError, Vec3, forward, inverse
from controller.robot.base import CommandRejected, CommTimeout, DriveFault
from controller.robot.reading import RobotFlags, RobotState

__all__ = [
    "FAULT_TYPES",
    "ActuatorRunaway",
    "ActuatorStall",
    "CommLoss",
    "DriveTrip",
    "ForceDropout",
    "ForceFrozen",
    "ForceNaN",
    "ForceSpike",
    "InjectedFault",
    "PedalPatient",
    "PositionNaN",
    "SimConfig",
    "SimFault",
    "SimRobot",
    "StrokeOverrun",
]

logger = logging.getLogger(__name__)

_REST_SPEED_MM_S: Final = 1e-3
"""Below this speed with a zero set-point the brake closes and the velocity is exactly 0."""

_TIME_EPS_S: Final = 1e-9
"""Times closer than this (s) count as equal when fault windows meet the substep grid."""

_NOISE_BLOCK: Final = 1024
"""Standard normal draws generated at once for the force sensor's noise."""

_IDLE_SETTLE_S: Final = 0.5
"""When a long stretch of time passes at rest, only its last this-many seconds are simulated
(the patient's delay line and muscle settle well within it)."""


@dataclass(frozen=True)
class SimConfig:
    """Parameters of the simulated robot (not of the device: those come from the device file).

    Attributes:
        velocity_time_constant_s: τ of each drive's velocity loop, s.
        max_speed_mm_s: drive speed limit, mm/s; None = the device's max_actuator_speed_mm_s.
        max_accel_mm_s2: drive acceleration limit, mm/s²; None = the device's
            max_actuator_accel_mm_s2.
        encoder_resolution_mm: length quantum of the position reading, mm.
        velocity_resolution_mm_s: quantum of the velocity reading, mm/s.
        force_noise_n: standard deviation of the force sensor's Gaussian noise, N.
        force_offset_n: the sensor's zero offset, N.
        force_saturation_n: the sensor's range, ±N.
        substep_s: physics integration step, s.
        patient_period_s: how often the patient feels the pedal and updates its force, s
            (a multiple of ``substep_s``). 10 ms (100 Hz): ten times a person's motor
            bandwidth (muscle lag 40–80 ms, reactions 120–250 ms, tremor ≤ 11 Hz), while each
            update costs a forward kinematics and the patient model, about a fifth of a whole
            simulated control tick; the sensor adds fresh noise to the held force at every read.
            Measured with the default patient (bench/bench_sim_speed.py, controller.experiments),
            a session's cycles, speed, path error and MCF features, and the experiments' peak
            forces, convergence times and Eq. 20 map agreement do not change from 2 ms beyond
            the run-to-run spread of the patient's noise.
        home_mm: where the pedal stands when the robot is created ({O-XYZ}, mm; the default
            is the centre of the reference circle of DESIGN.md §5).
    """

    velocity_time_constant_s: float = 0.05
    max_speed_mm_s: float | None = None
    max_accel_mm_s2: float | None = None
    encoder_resolution_mm: float = 0.01
    velocity_resolution_mm_s: float = 0.1
    force_noise_n: float = 0.5
    force_offset_n: float = 0.0
    force_saturation_n: float = 300.0
    substep_s: float = 0.0005
    patient_period_s: float = 0.01
    home_mm: Vec3 = (0.0, -670.0, 470.0)

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            for element in value if isinstance(value, tuple) else (value,):
                if element is None:
                    continue
                if isinstance(element, bool) or not isinstance(element, int | float):
                    raise ValueError(f"sim config {item.name} must be a number, got {value!r}")
                if not math.isfinite(element):
                    raise ValueError(f"sim config {item.name} must be finite, got {value!r}")
        for name in (
            "velocity_time_constant_s",
            "max_speed_mm_s",
            "max_accel_mm_s2",
            "encoder_resolution_mm",
            "velocity_resolution_mm_s",
            "force_saturation_n",
            "substep_s",
            "patient_period_s",
        ):
            value = getattr(self, name)
            if value is not None and value <= 0.0:
                raise ValueError(f"sim config {name} must be > 0, got {value}")
        if self.force_noise_n < 0.0:
            raise ValueError(f"sim config force_noise_n must be ≥ 0, got {self.force_noise_n}")
        ratio = self.patient_period_s / self.substep_s
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f"sim config patient_period_s ({self.patient_period_s}) must be a whole "
                f"multiple of substep_s ({self.substep_s})"
            )
        if len(self.home_mm) != 3:
            raise ValueError(f"sim config home_mm must have 3 coordinates, got {self.home_mm}")


_SIMULATED: Final = int(RobotFlags.SIMULATED)
_ENABLED: Final = int(RobotFlags.ENABLED)
_ESTOP_INPUT: Final = int(RobotFlags.ESTOP_INPUT)
_DRIVE_FAULT: Final = int(RobotFlags.DRIVE_FAULT)
_FORCE_SATURATED: Final = int(RobotFlags.FORCE_SATURATED)
_STROKE_LIMIT: Final = int(RobotFlags.STROKE_LIMIT)
_COMM_FAULT: Final = int(RobotFlags.COMM_FAULT)
_BRAKE_ENGAGED: Final = int(RobotFlags.BRAKE_ENGAGED)
_FLAG_CACHE: Final[dict[int, RobotFlags]] = {}
_ALL_MOVING: Final = (True, True, True)


def _flags(bits: int) -> RobotFlags:
    # Combining IntFlag members costs ~0.5 µs each; combine ints and build the member once.
    flags = _FLAG_CACHE.get(bits)
    if flags is None:
        flags = _FLAG_CACHE[bits] = RobotFlags(bits)
    return flags


# -- faults ------------------------------------------------------------------------------------


def _quantize(value: float, step: float) -> float:
    """``round(value / step) * step``, to the same bits (half to even, ``ValueError`` on a NaN,
    ``OverflowError`` on an infinity, as ``round``). Compiled, the builtin is a call through
    ``float.__round__``, about 5 % of a simulated tick for the six of every read;
    ``math.floor`` is native."""
    ratio = value / step
    whole = math.floor(ratio)
    rest = ratio - whole  # exact: ratio and its floor are less than 1 apart
    if rest > 0.5 or (rest == 0.5 and whole % 2 == 1):
        whole += 1
    return whole * step


def _check_actuator(actuator: int) -> None:
    if isinstance(actuator, bool) or actuator not in (1, 2, 3):
        raise ValueError(f"fault actuator must be 1, 2 or 3, got {actuator!r}")


def _check_number(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"fault {name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class ForceDropout:
    """The force sensor stops delivering: its timestamp and value freeze, positions go on."""

    kind: Literal["force_dropout"] = "force_dropout"


@dataclass(frozen=True)
class ForceFrozen:
    """The force value is stuck at its last reading while its timestamp keeps advancing."""

    kind: Literal["force_frozen"] = "force_frozen"


@dataclass(frozen=True)
class ForceSpike:
    """The force sensor reads ``value_n`` (N, then clipped to the sensor range)."""

    value_n: float = 280.0
    kind: Literal["force_spike"] = "force_spike"

    def __post_init__(self) -> None:
        _check_number("value_n", self.value_n)


@dataclass(frozen=True)
class ForceNaN:
    """The force reading is not a number."""

    kind: Literal["force_nan"] = "force_nan"


@dataclass(frozen=True)
class PositionNaN:
    """The length reading of ``actuator`` (1–3; None = all three) is not a number."""

    actuator: int | None = None
    kind: Literal["position_nan"] = "position_nan"

    def __post_init__(self) -> None:
        if self.actuator is not None:
            _check_actuator(self.actuator)


@dataclass(frozen=True)
class ActuatorStall:
    """Actuator ``actuator`` (1–3) jams: it stands still whatever it is commanded."""

    actuator: int = 1
    kind: Literal["actuator_stall"] = "actuator_stall"

    def __post_init__(self) -> None:
        _check_actuator(self.actuator)


@dataclass(frozen=True)
class ActuatorRunaway:
    """Actuator ``actuator`` drives at ``speed_mm_s`` (signed, mm/s) whatever it is commanded,
    enabled or not, until it reaches an end stop; only an e-stop halts it."""

    actuator: int = 1
    speed_mm_s: float = 50.0
    kind: Literal["actuator_runaway"] = "actuator_runaway"

    def __post_init__(self) -> None:
        _check_actuator(self.actuator)
        _check_number("speed_mm_s", self.speed_mm_s)


@dataclass(frozen=True)
class StrokeOverrun:
    """Actuator ``actuator`` is driven toward its ``end`` of stroke at ``speed_mm_s`` (> 0) and
    through it by up to ``overshoot_mm`` (a slipped end stop), so its length leaves the
    stroke window."""

    actuator: int = 1
    end: Literal["min", "max"] = "max"
    speed_mm_s: float = 50.0
    overshoot_mm: float = 5.0
    kind: Literal["stroke_overrun"] = "stroke_overrun"

    def __post_init__(self) -> None:
        _check_actuator(self.actuator)
        if self.end not in ("min", "max"):
            raise ValueError(f"fault end must be 'min' or 'max', got {self.end!r}")
        _check_number("speed_mm_s", self.speed_mm_s)
        _check_number("overshoot_mm", self.overshoot_mm)
        if self.speed_mm_s <= 0.0:
            raise ValueError(f"fault speed_mm_s must be > 0, got {self.speed_mm_s}")
        if self.overshoot_mm < 0.0:
            raise ValueError(f"fault overshoot_mm must be ≥ 0, got {self.overshoot_mm}")


@dataclass(frozen=True)
class CommLoss:
    """The robot stops answering: ``read``, ``command`` and ``enable`` raise ``CommTimeout``;
    the drives keep their last set-point (the e-stop circuit still works)."""

    kind: Literal["comm_timeout"] = "comm_timeout"


@dataclass(frozen=True)
class DriveTrip:
    """A drive faults (``actuator`` 1–3, None = the common power stage): DRIVE_FAULT is set, the
    drives switch off and ``enable()`` raises ``DriveFault`` until the fault ends."""

    actuator: int | None = None
    kind: Literal["drive_fault"] = "drive_fault"

    def __post_init__(self) -> None:
        if self.actuator is not None:
            _check_actuator(self.actuator)


SimFault = (
    ForceDropout
    | ForceFrozen
    | ForceSpike
    | ForceNaN
    | PositionNaN
    | ActuatorStall
    | ActuatorRunaway
    | StrokeOverrun
    | CommLoss
    | DriveTrip
)
"""A fault the simulator can inject, tagged by its ``kind``."""


def _kind(cls: type[SimFault]) -> str:
    # The default of the ``kind`` field (compiled, a class has no class attribute for it).
    return str(next(field.default for field in fields(cls) if field.name == "kind"))


FAULT_TYPES: Final[dict[str, type[SimFault]]] = {
    _kind(cls): cls
    for cls in (
        ForceDropout,
        ForceFrozen,
        ForceSpike,
        ForceNaN,
        PositionNaN,
        ActuatorStall,
        ActuatorRunaway,
        StrokeOverrun,
        CommLoss,
        DriveTrip,
    )
}
"""Fault classes by kind, for building faults from a request (``FAULT_TYPES[kind](**params)``)."""


@dataclass(frozen=True)
class InjectedFault:
    """A fault with its window on the robot's clock: active for start_s ≤ t < end_s."""

    fault: SimFault
    start_s: float
    end_s: float

    def active(self, t_s: float) -> bool:
        """Whether the fault acts at physics time ``t_s`` (s)."""
        # The tolerance absorbs the rounding of k·substep_s against times given in seconds.
        return self.start_s - _TIME_EPS_S <= t_s < self.end_s - _TIME_EPS_S


# -- the robot ---------------------------------------------------------------------------------


class PedalPatient(Protocol):
    """What the simulated robot needs of the person on the pedal (``VirtualPatient`` is one)."""

    def force_n(self, t_s: float, pedal_mm: Vec3, pedal_velocity_mm_s: Vec3) -> float:
        """The force on the sensor at time ``t_s`` (s) for the pedal's position and velocity."""
        ...


class SimRobot:
    """A simulated HE-LRR behind the ``Robot`` protocol.

    Args:
        device: the device configuration (geometry, stroke, hard limits).
        now: the clock, s (monotonic; a virtual clock in fast simulations).
        patient: the person on the pedal; None = nobody (only ``external_force_n`` and the
            sensor's noise and offset show on the force reading).
        config: simulator parameters.
        seed: seeds the force sensor's noise.

    Attributes:
        external_force_n: an extra force along the sensor axis (N, + = push), e.g. a manual
            push from the 3-D view; it goes through the sensor model like the patient's.
        patient: the virtual patient, if any.
    """

    def __init__(
        self,
        device: DeviceConfig,
        now: Callable[[], float],
        patient: PedalPatient | None = None,
        config: SimConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.device = device
        self.config = config if config is not None else SimConfig()
        self.patient = patient
        self.external_force_n = 0.0
        self._now = now
        # The sensor's noise comes in blocks of standard normal draws (one numpy call per
        # _NOISE_BLOCK reads instead of a Python gauss() per read).
        self._noise_rng = np.random.default_rng(seed)
        self._noise_block: list[float] = []
        self._noise_index = 0
        geometry = device.geometry
        self._geometry = geometry
        cfg = self.config
        self._dt_s = cfg.substep_s
        self._max_speed = (
            cfg.max_speed_mm_s
            if cfg.max_speed_mm_s is not None
            else device.limits.max_actuator_speed_mm_s
        )
        self._max_step_dv = (
            cfg.max_accel_mm_s2
            if cfg.max_accel_mm_s2 is not None
            else device.limits.max_actuator_accel_mm_s2
        ) * self._dt_s
        self._lag_blend = 1.0 - math.exp(-self._dt_s / cfg.velocity_time_constant_s)
        # |u − v| up to which the lag's first substep stays within the acceleration step.
        self._max_lag_gap = self._max_step_dv / self._lag_blend
        self._patient_every = round(cfg.patient_period_s / cfg.substep_s)
        # Closed-form block tables for m = 0 … every substeps: q^m and Σ_{j=0..m} q^j.
        q = 1.0 - self._lag_blend
        self._q_pow = [q**m for m in range(self._patient_every + 1)]
        self._q_sum = [sum(q**j for j in range(m + 1)) for m in range(self._patient_every + 1)]
        self._res_mm = cfg.encoder_resolution_mm
        self._vres_mm_s = cfg.velocity_resolution_mm_s
        self._settle_substeps = round(_IDLE_SETTLE_S / self._dt_s)
        self._force_noise_n = cfg.force_noise_n
        self._force_offset_n = cfg.force_offset_n
        self._force_saturation_n = cfg.force_saturation_n
        self._stroke_lo = geometry.stroke_min_mm
        self._stroke_hi = geometry.stroke_max_mm

        self._k = math.floor(now() / self._dt_s + 1e-9)
        self._x = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        # The state at the last block end or input change, from which the physics goes on.
        self._seg_k = self._k
        self._seg_x = [0.0, 0.0, 0.0]
        self._seg_v = [0.0, 0.0, 0.0]
        self._dirty = False
        self._targets = [0.0, 0.0, 0.0]
        self._moving: tuple[bool, ...] | list[bool] = _ALL_MOVING
        self._cmd = [0.0, 0.0, 0.0]
        self._enabled = False
        self._estop = False
        self._drive_fault = False
        self._comm_failed = False
        self._at_stop = False

        # Fault effects, recomputed only when the set of active faults changes.
        self._faults: list[InjectedFault] = []
        self._next_fault_change_s = math.inf
        self._stalled = [False, False, False]
        self._forced_speed: list[float | None] = [None, None, None]
        self._lo = [self._stroke_lo] * 3
        self._hi = [self._stroke_hi] * 3

        self._pedal_mm: Vec3 = cfg.home_mm
        self._pedal_lengths: tuple[float, float, float] | None = None
        self._pedal_t_s = self._k * self._dt_s
        self._fk_failed = False
        self._patient_force_n = 0.0
        self._last_force_n = 0.0
        self._last_force_t_s = self._k * self._dt_s
        self.place(cfg.home_mm)

    # -- ground truth, for tests, experiments and the view ------------------------------------

    @property
    def time_s(self) -> float:
        """The physics time, s: the last substep integrated."""
        return self._k * self._dt_s

    @property
    def true_lengths_mm(self) -> Vec3:
        """Actuator lengths without quantisation or faults, mm."""
        return (self._x[0], self._x[1], self._x[2])

    @property
    def true_velocities_mm_s(self) -> Vec3:
        """Actuator velocities without quantisation, mm/s."""
        return (self._v[0], self._v[1], self._v[2])

    @property
    def pedal_mm(self) -> Vec3:
        """The pedal position the patient last felt ({O-XYZ}, mm)."""
        return self._pedal_mm

    @property
    def patient_force_n(self) -> float:
        """The patient's force before the sensor, N."""
        return self._patient_force_n

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def faults(self) -> tuple[InjectedFault, ...]:
        """Faults injected and not yet over."""
        return tuple(self._faults)

    # -- set-up ---------------------------------------------------------------------------------

    def place(self, point: Vec3) -> None:
        """Put the pedal at ``point`` ({O-XYZ}, mm) at rest, with a zero set-point.

        Raises:
            KinematicsError: the point is unreachable or needs a length outside the stroke.
        """
        lengths = inverse(point, self._geometry)
        self._advance(self._now())
        self._x = list(lengths)
        self._v = [0.0, 0.0, 0.0]
        self._cmd = [0.0, 0.0, 0.0]
        self._pedal_mm = forward(lengths, self._geometry)
        self._pedal_lengths = lengths
        self._pedal_t_s = self.time_s
        self._at_stop = False
        self._seg_k = self._k
        self._seg_x = list(lengths)
        self._seg_v = [0.0, 0.0, 0.0]
        self._rebase()

    def inject(
        self, fault: SimFault, at_s: float | None = None, duration_s: float | None = None
    ) -> InjectedFault:
        """Inject a fault.

        Args:
            fault: what goes wrong.
            at_s: when it starts, s on the robot's clock; None = now.
            duration_s: how long it lasts, s; None = until ``clear_faults``.

        Returns:
            the fault with its window.

        Raises:
            ValueError: a non-finite time or a duration that is not positive.
        """
        self._advance(self._now())
        start_s = self.time_s if at_s is None else at_s
        _check_number("at_s", start_s)
        if duration_s is not None:
            _check_number("duration_s", duration_s)
            if duration_s <= 0.0:
                raise ValueError(f"fault duration_s must be > 0, got {duration_s}")
        end_s = math.inf if duration_s is None else start_s + duration_s
        injected = InjectedFault(fault=fault, start_s=start_s, end_s=end_s)
        self._faults.append(injected)
        logger.info("sim fault %s injected for [%.3f, %.3f) s", fault.kind, start_s, end_s)
        self._update_faults(self.time_s)
        return injected

    def clear_faults(self) -> None:
        """End every injected fault now (a tripped drive stays off until ``enable()``)."""
        self._advance(self._now())
        self._faults.clear()
        self._update_faults(self.time_s)

    def _update_faults(self, t_s: float) -> None:
        self._faults = [fault for fault in self._faults if fault.end_s - _TIME_EPS_S > t_s]
        active = [fault.fault for fault in self._faults if fault.active(t_s)]
        self._next_fault_change_s = min(
            (
                edge
                for fault in self._faults
                for edge in (fault.start_s, fault.end_s)
                if edge - _TIME_EPS_S > t_s
            ),
            default=math.inf,
        )
        self._stalled = [False, False, False]
        self._forced_speed = [None, None, None]
        self._lo = [self._stroke_lo] * 3
        self._hi = [self._stroke_hi] * 3
        drive_fault = False
        for fault in active:
            if isinstance(fault, ActuatorStall):
                self._stalled[fault.actuator - 1] = True
            elif isinstance(fault, ActuatorRunaway):
                self._forced_speed[fault.actuator - 1] = fault.speed_mm_s
            elif isinstance(fault, StrokeOverrun):
                index = fault.actuator - 1
                if fault.end == "max":
                    self._forced_speed[index] = fault.speed_mm_s
                    self._hi[index] = self._stroke_hi + fault.overshoot_mm
                else:
                    self._forced_speed[index] = -fault.speed_mm_s
                    self._lo[index] = self._stroke_lo - fault.overshoot_mm
            elif isinstance(fault, DriveTrip):
                drive_fault = True
        if drive_fault and not self._drive_fault:
            logger.warning("sim drive fault: drives switched off")
            self._enabled = False
            self._cmd = [0.0, 0.0, 0.0]
        self._drive_fault = drive_fault
        self._rebase()

    def _active(self, kind: str, t_s: float) -> SimFault | None:
        for fault in self._faults:
            if fault.fault.kind == kind and fault.active(t_s):
                return fault.fault
        return None

    # -- physics --------------------------------------------------------------------------------

    def _rebase(self) -> None:
        """The inputs just changed: make the current state the start of the next segment and
        work out each actuator's set-point for it."""
        self._dirty = False
        driven = self._enabled and not self._estop
        if driven and not self._faults:
            # The common case: no fault forces or stalls an actuator, the set-points rule.
            self._targets = self._cmd
            self._moving = _ALL_MOVING
        else:
            targets = [0.0, 0.0, 0.0]
            moving = [True, True, True]
            for i in range(3):
                forced = self._forced_speed[i]
                if self._stalled[i]:
                    moving[i] = False
                elif forced is not None:
                    targets[i] = forced
                elif driven:
                    targets[i] = self._cmd[i]
            self._targets = targets
            self._moving = moving
        if self._seg_k == self._k:
            return
        self._seg_k = self._k
        x = self._x
        v = self._v
        self._seg_x = [x[0], x[1], x[2]]
        self._seg_v = [v[0], v[1], v[2]]

    def _advance(self, now_s: float) -> None:
        dt = self._dt_s
        target_k = math.floor(now_s / dt + 1e-9)
        if target_k <= self._k:
            return
        if self._dirty:
            self._rebase()
        settle = self._settle_substeps
        if target_k - self._k > settle and not self._faults and self._at_rest():
            # Nothing moves and nothing will start moving: skip to shortly before now.
            self._k = target_k - settle
            self._pedal_t_s = self._k * dt
            self._rebase()
        while self._k < target_k:
            # Fault effects are constant between fault edges: integrate segment by segment.
            end_k = target_k
            if self._next_fault_change_s != math.inf:
                edge_k = math.ceil(self._next_fault_change_s / dt - 1e-9)
                end_k = min(end_k, max(edge_k, self._k + 1))
            self._integrate(end_k)
            if self._k * dt >= self._next_fault_change_s - _TIME_EPS_S:
                self._update_faults(self._k * dt)

    def _at_rest(self) -> bool:
        v = self._v
        if v[0] != 0.0 or v[1] != 0.0 or v[2] != 0.0:
            return False
        if not self._enabled or self._estop:
            return True
        cmd = self._cmd
        return cmd[0] == 0.0 and cmd[1] == 0.0 and cmd[2] == 0.0

    def _integrate(self, end_k: int) -> None:
        """Step the actuators (and the patient) from the segment start to ``end_k`` with fixed
        inputs, block by block; block ends become segment starts, ``end_k`` need not be one."""
        targets = self._targets
        moving = self._moving
        patient = self.patient
        every = self._patient_every
        dt = self._dt_s
        k = self._seg_k
        x = self._x
        v = self._v
        while True:
            block_end = (k // every + 1) * every
            stop = block_end if block_end <= end_k else end_k
            self._piece(stop - k, targets, moving)
            self._k = stop
            if stop != block_end:
                break
            # A block end: the segment goes on from here, and the patient feels the pedal.
            self._seg_k = stop
            self._seg_x[:] = x
            self._seg_v[:] = v
            if patient is not None:
                self._feel(patient, stop * dt)
            k = stop
            if stop == end_k:
                break
        stroke_lo = self._stroke_lo
        stroke_hi = self._stroke_hi
        self._at_stop = not (
            stroke_lo < x[0] < stroke_hi
            and stroke_lo < x[1] < stroke_hi
            and stroke_lo < x[2] < stroke_hi
        )

    def _piece(self, m: int, targets: list[float], moving: tuple[bool, ...] | list[bool]) -> None:
        """Set the state ``m`` substeps (at most one block) after the segment start."""
        dt = self._dt_s
        half_dt = 0.5 * dt
        seg_x = self._seg_x
        seg_v = self._seg_v
        x = self._x
        v = self._v
        brake = self._estop
        lo = self._lo
        hi = self._hi
        max_dv = self._max_step_dv
        max_gap = self._max_lag_gap
        max_speed = self._max_speed
        blend = self._lag_blend
        q_m = self._q_pow[m]
        twice_sum_m = 2.0 * self._q_sum[m]
        # No speed exceeds the limit, so no piece travels farther than this.
        reach = max_speed * m * dt
        twice_steps = 2.0 * (m + 1)
        for i in 0, 1, 2:
            x0 = seg_x[i]
            v0 = seg_v[i]
            if not moving[i]:
                x[i] = x0
                v[i] = 0.0
                continue
            target = targets[i]
            gap = target - v0
            # No limit within the piece (see the module docstring): the first substep's change
            # gap·blend is within the acceleration step (later ones are smaller); the set-point
            # is within the speed limit (so is v₀, always: v stays between its set-points); v
            # stays outside the rest band; the stops are farther than the piece can travel.
            if not brake and -max_gap <= gap <= max_gap and -max_speed <= target <= max_speed:
                vm = target - gap * q_m
                if (target != 0.0 or not -_REST_SPEED_MM_S < vm < _REST_SPEED_MM_S) and (
                    lo[i] + reach < x0 < hi[i] - reach
                ):
                    # Trapezoid sum: Σ_{j<m} (v_j + v_{j+1}) = 2·Σ_{j≤m} v_j − v₀ − v_m, with
                    # v_j = target − gap·q^j.
                    x[i] = x0 + (twice_steps * target - gap * twice_sum_m - v0 - vm) * half_dt
                    v[i] = vm
                    continue
            # A limit may act within the block: step it substep by substep.
            xi = x0
            vi = v0
            for _ in range(m):
                if brake:
                    # The e-stop cuts the power stages (a runaway drive included) and brakes:
                    # straight to rest at the acceleration limit.
                    v1 = vi - max_dv if vi > max_dv else (vi + max_dv if vi < -max_dv else 0.0)
                elif vi == target:
                    v1 = vi
                else:
                    dv = (target - vi) * blend
                    if dv > max_dv:
                        dv = max_dv
                    elif dv < -max_dv:
                        dv = -max_dv
                    v1 = vi + dv
                    if v1 > max_speed:
                        v1 = max_speed
                    elif v1 < -max_speed:
                        v1 = -max_speed
                    if target == 0.0 and -_REST_SPEED_MM_S < v1 < _REST_SPEED_MM_S:
                        v1 = 0.0
                xi += (vi + v1) * half_dt
                if xi <= lo[i]:
                    xi = lo[i]
                    v1 = max(v1, 0.0)
                elif xi >= hi[i]:
                    xi = hi[i]
                    v1 = min(v1, 0.0)
                vi = v1
            x[i] = xi
            v[i] = vi

    def _feel(self, patient: PedalPatient, t_s: float) -> None:
        x = self._x
        lengths = (x[0], x[1], x[2])
        previous_mm = self._pedal_mm
        if lengths != self._pedal_lengths:
            try:
                self._pedal_mm = forward(lengths, self._geometry)
            except KinematicsError as exc:
                # Lengths outside the mechanism's range (a stroke overrun): the pedal is where
                # it was last seen and the patient feels it stopped.
                if not self._fk_failed:
                    logger.warning("sim pedal position undefined: %s", exc)
                self._fk_failed = True
            else:
                self._fk_failed = False
            self._pedal_lengths = lengths
        elapsed_s = t_s - self._pedal_t_s
        self._pedal_t_s = t_s
        pedal = self._pedal_mm
        if elapsed_s > 0.0:
            velocity: Vec3 = (
                (pedal[0] - previous_mm[0]) / elapsed_s,
                (pedal[1] - previous_mm[1]) / elapsed_s,
                (pedal[2] - previous_mm[2]) / elapsed_s,
            )
        else:
            velocity = (0.0, 0.0, 0.0)
        self._patient_force_n = patient.force_n(t_s, pedal, velocity)

    # -- the sensors ----------------------------------------------------------------------------

    def _sample(self) -> RobotState:
        t_s = self._k * self._dt_s
        res = self._res_mm
        vres = self._vres_mm_s
        x = self._x
        v = self._v
        lengths: Vec3 = (_quantize(x[0], res), _quantize(x[1], res), _quantize(x[2], res))
        velocities: Vec3 = (_quantize(v[0], vres), _quantize(v[1], vres), _quantize(v[2], vres))
        flags = _SIMULATED
        force_t_s = t_s
        noise = 0.0
        noise_n = self._force_noise_n
        if noise_n:
            block = self._noise_block
            index = self._noise_index
            if index >= len(block):
                block = self._noise_block = self._noise_rng.standard_normal(_NOISE_BLOCK).tolist()
                index = 0
            self._noise_index = index + 1
            noise = noise_n * block[index]
        force_n = self._patient_force_n + self.external_force_n + self._force_offset_n + noise
        if self._faults:
            for injected in self._faults:
                fault = injected.fault
                if not injected.active(t_s):
                    continue
                if isinstance(fault, PositionNaN):
                    if fault.actuator is None:
                        lengths = (math.nan, math.nan, math.nan)
                    else:
                        values = list(lengths)
                        values[fault.actuator - 1] = math.nan
                        lengths = (values[0], values[1], values[2])
                elif isinstance(fault, ForceSpike):
                    force_n = fault.value_n
            # Sensor failures override a spike: a dead sensor reads nothing new.
            if self._active("force_nan", t_s) is not None:
                force_n = math.nan
            if self._active("force_frozen", t_s) is not None:
                force_n = self._last_force_n
            if self._active("force_dropout", t_s) is not None:
                force_n = self._last_force_n
                force_t_s = self._last_force_t_s
        saturation = self._force_saturation_n
        if force_n >= saturation:
            force_n = saturation
            flags |= _FORCE_SATURATED
        elif force_n <= -saturation:
            force_n = -saturation
            flags |= _FORCE_SATURATED
        self._last_force_n = force_n
        self._last_force_t_s = force_t_s
        if self._enabled:
            flags |= _ENABLED
        if self._estop:
            flags |= _ESTOP_INPUT
        if self._drive_fault:
            flags |= _DRIVE_FAULT
        if self._at_stop:
            flags |= _STROKE_LIMIT
        if self._comm_failed:
            flags |= _COMM_FAULT
            self._comm_failed = False
        if (not self._enabled or self._estop) and v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0:
            flags |= _BRAKE_ENGAGED
        # Positional (lengths, velocities, force, timestamps, flags): cheaper than keywords.
        return RobotState(
            lengths, velocities, force_n, t_s, force_t_s, _FLAG_CACHE.get(flags) or _flags(flags)
        )

    def _check_comm(self) -> None:
        if self._faults and self._active("comm_timeout", self.time_s) is not None:
            self._comm_failed = True
            raise CommTimeout("simulated robot does not answer (injected comm_timeout)")

    # -- the Robot protocol ---------------------------------------------------------------------

    async def read(self) -> RobotState:
        """Integrate up to ``now()`` and return the sensor readings (see ``Robot.read``).

        Raises:
            CommTimeout: while a ``CommLoss`` fault is active.
        """
        return self.read_now()

    def read_now(self) -> RobotState:
        """``read`` without the await (a simulation answers at once): the control loop calls
        this directly, a coroutine per exchange being a part of a simulated tick."""
        self._advance(self._now())
        if self._faults:
            self._check_comm()
        return self._sample()

    async def command(self, velocities_mm_s: Vec3) -> None:
        """Set the velocity set-points, mm/s, clipped to the drive's speed limit; ignored while
        disabled or e-stopped (see ``Robot.command``).

        Raises:
            CommandRejected: a non-finite velocity (the set-points become zero).
            CommTimeout: while a ``CommLoss`` fault is active (the old set-points stay).
        """
        self.command_now(velocities_mm_s)

    def command_now(self, velocities_mm_s: Vec3) -> None:
        """``command`` without the await (as ``read_now``)."""
        self._advance(self._now())
        if self._faults:
            self._check_comm()
        v1, v2, v3 = velocities_mm_s
        total = v1 + v2 + v3
        if total - total != 0.0 and not (
            math.isfinite(v1) and math.isfinite(v2) and math.isfinite(v3)
        ):  # a NaN or an infinity (a finite overflow of the sum is checked one by one)
            self._cmd = [0.0, 0.0, 0.0]
            self._rebase()
            raise CommandRejected(f"non-finite actuator velocity command {velocities_mm_s}")
        if not self._enabled or self._estop:
            return
        limit = self._max_speed
        low = -limit
        cmd = [
            v1 if low <= v1 <= limit else (limit if v1 > limit else low),
            v2 if low <= v2 <= limit else (limit if v2 > limit else low),
            v3 if low <= v3 <= limit else (limit if v3 > limit else low),
        ]
        if cmd != self._cmd:
            self._cmd = cmd
            self._rebase()

    async def enable(self) -> None:
        """Power the drives at a zero set-point and clear a latched e-stop.

        Raises:
            DriveFault: while a ``DriveTrip`` fault is active.
            CommTimeout: while a ``CommLoss`` fault is active.
        """
        self._advance(self._now())
        self._check_comm()
        if self._drive_fault:
            raise DriveFault("simulated drive is in fault (injected drive_fault)")
        self._cmd = [0.0, 0.0, 0.0]
        self._estop = False
        self._enabled = True
        self._rebase()

    async def disable(self) -> None:
        """Switch the drives off: a controlled stop, then the brakes close.

        Raises:
            CommTimeout: while a ``CommLoss`` fault is active (the drives stay as they are).
        """
        self._advance(self._now())
        self._check_comm()
        self._cmd = [0.0, 0.0, 0.0]
        self._enabled = False
        self._rebase()

    async def estop(self) -> None:
        """Latch the e-stop and brake at once (works even while communication is lost)."""
        self._advance(self._now())
        self._cmd = [0.0, 0.0, 0.0]
        self._estop = True
        self._enabled = False
        self._rebase()

    def emergency_halt(self) -> None:
        """Latch the e-stop from any thread without the event loop (the loop watchdog's stop).

        Synchronous and thread-safe: it only sets flags, which the physics obeys from the last
        integrated instant on (a stalled loop integrates nothing, so the whole stall brakes);
        ``enable()`` clears it like any e-stop.
        """
        self._cmd = [0.0, 0.0, 0.0]
        self._estop = True
        self._enabled = False
        # The next _advance re-bases the physics at the last integrated instant.
        self._dirty = True
