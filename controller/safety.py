"""The safety supervisor: a small pure module that judges one control tick at a time.

The loop fills one ``SafetyInputs`` per tick (after forward kinematics and the trajectory
error, before any behaviour) and calls ``SafetySupervisor.check``. In the common case nothing
is wrong and ``check`` returns the shared ``OK`` verdict without allocating. When a trigger
fires, the verdict carries its ``SafetyEvent`` (kind, value, threshold, tick, time) and the
action the loop must take in the same tick:

=================  ==================================================  ======================
action             triggers (event kinds)                              loop outcome
=================  ==================================================  ======================
``ESTOP``          estop_request (API/GUI), estop_input (robot flag)   zero command now,
                                                                       robot.estop(), latched
                                                                       ``estop``
``FAULT``          non_finite, mcf_limit, force_saturated,             zero command now,
                   stale_position, stale_force, frozen_force,          latched ``fault``
                   stroke_limit, position_error, kinematics, runaway,  (reset needed)
                   stall, deadline_streak, drive_fault, loop_stall
``SAFE_STOP``      spasm_limit (more than ``max_spasms`` spasms in     desired velocity zero
                   ``spasm_window_s``), shutdown (the controller       now, ramp to rest at
                   process is exiting), rom_limit (the patient's hip   the acceleration cap,
                   or knee past its range of motion plus the margin,   session ends
                   see ``set_leg``)                                    (``stopped``)
``HOLD``           link_lost (backend link lost during a session),     controlled stop, then
                   journal_failed (the local journal cannot be         ``paused`` until an
                   written)                                            explicit resume
``NONE``           deadline_warning (a missed-deadline streak on a     recorded, the session
                   robot whose device does not enforce real time)      goes on
``SPASM_PAUSE``    spasm (|filtered MCF| above ``spasm_threshold_n``   controlled stop, hold
                   for ``spasm_min_s``)                                ``spasm_pause_s``, then
                                                                       resume at reduced speed
=================  ==================================================  ======================

Missed deadlines: what a streak means is the robot's (``DeviceConfig.deadlines_enforced``). A
late tick on the simulator endangers no one, so by default its streak is a ``deadline_warning``
with its figures; a real robot (or a device file with ``enforce_deadlines = true``) faults on
``deadline_streak``. The loop only feeds the streak once the robot is armed (see
``controller.arming``), so a slow start-up never latches a fault.

Events are edge-triggered: a condition that persists is reported once, when it appears, and
re-armed when it clears (or on ``reset``), so a latched fault does not flood the event stream.
Several triggers in one tick are all reported; the verdict's action is the most severe.

Frozen versus constant: a real force sensor's noise changes its last bits every sample, so a
reading bit-identical for ``frozen_force_s`` is a dead sensor, not a steady push. Positions are
quantised by the encoder and legitimately repeat at rest, so their freshness is judged by the
sample timestamp (stale) and their motion by the runaway/stall model.

Runaway and stall: the supervisor runs a model of each actuator's velocity loop (first-order
lag ``actuator_lag_s`` behind the command, rate-limited by the acceleration cap) and compares
the measured velocity with it. Moving faster than the model (or against it) for ``runaway_s``
is a runaway; lagging a non-zero command for ``stall_s`` is a stall. While the drives report
themselves off (not ENABLED, or tripped, or e-stopped) the model follows a zero set-point, so
motion with the power off is a runaway too, and braking faster than that is no stall.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum, IntFlag, StrEnum
from typing import Final

from controller.device import HardLimits
from controller.kinematics import Geometry, Vec3
from controller.leg import LegModel, RomLimits, estimate_angles, rom_violation
from controller.robot.reading import RobotFlags
from controller.session import LegSpec, SafetyConfig


class Action(IntEnum):
    """What the loop must do, ordered by severity (a larger value wins)."""

    NONE = 0
    SPASM_PAUSE = 1
    HOLD = 2
    SAFE_STOP = 3
    FAULT = 4
    ESTOP = 5


class Kind(StrEnum):
    """Safety event kinds (the ``kind`` of a ``SafetyEvent``)."""

    NON_FINITE = "non_finite"
    MCF_LIMIT = "mcf_limit"
    FORCE_SATURATED = "force_saturated"
    STALE_POSITION = "stale_position"
    STALE_FORCE = "stale_force"
    FROZEN_FORCE = "frozen_force"
    STROKE_LIMIT = "stroke_limit"
    POSITION_ERROR = "position_error"
    KINEMATICS = "kinematics"
    RUNAWAY = "runaway"
    STALL = "stall"
    DEADLINE_STREAK = "deadline_streak"
    DRIVE_FAULT = "drive_fault"
    LOOP_STALL = "loop_stall"
    LINK_LOST = "link_lost"
    ESTOP_REQUEST = "estop_request"
    ESTOP_INPUT = "estop_input"
    SPASM = "spasm"
    SPASM_LIMIT = "spasm_limit"
    DEADLINE_WARNING = "deadline_warning"
    JOURNAL_FAILED = "journal_failed"
    SHUTDOWN = "shutdown"
    ROM_LIMIT = "rom_limit"


ACTIONS: Final[dict[Kind, Action]] = {
    Kind.NON_FINITE: Action.FAULT,
    Kind.MCF_LIMIT: Action.FAULT,
    Kind.FORCE_SATURATED: Action.FAULT,
    Kind.STALE_POSITION: Action.FAULT,
    Kind.STALE_FORCE: Action.FAULT,
    Kind.FROZEN_FORCE: Action.FAULT,
    Kind.STROKE_LIMIT: Action.FAULT,
    Kind.POSITION_ERROR: Action.FAULT,
    Kind.KINEMATICS: Action.FAULT,
    Kind.RUNAWAY: Action.FAULT,
    Kind.STALL: Action.FAULT,
    Kind.DEADLINE_STREAK: Action.FAULT,
    Kind.DRIVE_FAULT: Action.FAULT,
    Kind.LOOP_STALL: Action.FAULT,
    Kind.LINK_LOST: Action.HOLD,
    Kind.ESTOP_REQUEST: Action.ESTOP,
    Kind.ESTOP_INPUT: Action.ESTOP,
    Kind.SPASM: Action.SPASM_PAUSE,
    Kind.SPASM_LIMIT: Action.SAFE_STOP,
    Kind.DEADLINE_WARNING: Action.NONE,
    Kind.JOURNAL_FAILED: Action.HOLD,
    Kind.SHUTDOWN: Action.SAFE_STOP,
    Kind.ROM_LIMIT: Action.SAFE_STOP,
}
"""Which action each trigger leads to (the table of the module docstring)."""

_BIT: Final[dict[Kind, int]] = {kind: 1 << i for i, kind in enumerate(Kind)}


class SupervisorFlags(IntFlag):
    """Bits 16–31 of the telemetry ``flags`` column (bits 0–15 are ``RobotFlags``)."""

    NONE = 0
    TRIGGERED = 1 << 16
    """A safety event fired in this tick."""
    COMMAND_LIMITED = 1 << 17
    """The command limiter scaled or clipped the planned actuator velocities."""
    STROKE_GUARD = 1 << 18
    """An actuator command toward a stroke end was braked or zeroed by the limiter."""
    SPASM_HOLD = 1 << 19
    """Holding at rest after a spasm."""
    REDUCED_SPEED = 1 << 20
    """Running at the reduced speed that follows a spasm."""
    LINK_LOST = 1 << 21
    """The backend link is down."""
    DEADLINE_MISSED = 1 << 22
    """This tick started a whole period late."""


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One safety trigger.

    Attributes:
        kind: the trigger (``Kind`` value).
        value: the measured quantity that tripped it, in the unit of ``threshold`` (1.0 for a
            yes/no input; for non_finite, the number of non-finite values).
        threshold: the limit it crossed (0.0 for a yes/no input).
        tick: control tick (session tick during a session, else loop tick).
        time_s: ``tick`` × period, s.
        message: one human-readable line naming the quantity.
        action: what the loop did about it.
        session_id: the session it happened in, if any (stamped by the loop).
    """

    kind: str
    value: float
    threshold: float
    tick: int
    time_s: float
    message: str
    action: Action = Action.FAULT
    session_id: str | None = None


@dataclass(frozen=True, slots=True)
class Verdict:
    """The supervisor's answer for one tick: the action and the events behind it."""

    action: Action
    events: tuple[SafetyEvent, ...] = ()

    @property
    def ok(self) -> bool:
        return self.action is Action.NONE


OK: Final = Verdict(Action.NONE)
"""The shared verdict of a tick in which nothing tripped."""

# Not Final: mypyc (1.20) loses a Final tuple of floats ("value for final name was not set").
_ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclass(slots=True)
class SafetyInputs:
    """Everything the supervisor judges in one tick; the loop owns one and refills it.

    Attributes:
        tick, time_s: labels for events (session tick and time during a session).
        now_s: the loop clock's time, s, to age the samples.
        lengths_mm, velocities_mm_s, mcf_n, timestamp_s, force_timestamp_s, flags: the
            robot's reading (``RobotState``), flags as an int.
        mcf_filtered_n: the Kalman-filtered MCF, N (spasm detection).
        commanded_mm_s: the actuator command in effect since the previous tick, mm/s.
        pedal_mm: forward kinematics of ``lengths_mm``, mm (only meaningful without a
            ``kinematics_error``).
        error_mm: signed trajectory error, mm (only judged when ``session_active``); during
            the approach the distance from its reference point instead (``approaching``).
        approaching: the session is in its approach (``controller.approach``).
        kinematics_error: the message of a KinematicsError raised this tick, else None.
        missed_deadlines: current streak of ticks started a whole period late (0 while the
            robot is not armed).
        late_s: how late this tick started, s (the figure of a deadline event).
        link_ok: False while the backend link is down.
        estop_requested: an emergency stop was requested since the previous tick.
        session_active: a session is running or paused.
        running: the state is ``running`` (spasm detection applies).
    """

    tick: int = 0
    time_s: float = 0.0
    now_s: float = 0.0
    lengths_mm: Vec3 = _ZERO3
    velocities_mm_s: Vec3 = _ZERO3
    mcf_n: float = 0.0
    mcf_filtered_n: float = 0.0
    timestamp_s: float = 0.0
    force_timestamp_s: float = 0.0
    flags: int = 0
    commanded_mm_s: Vec3 = _ZERO3
    pedal_mm: Vec3 = _ZERO3
    error_mm: float = 0.0
    approaching: bool = False
    kinematics_error: str | None = None
    missed_deadlines: int = 0
    late_s: float = 0.0
    link_ok: bool = True
    estop_requested: bool = False
    session_active: bool = False
    running: bool = False


_ACTUATOR_FIELDS: Final = ("lengths_mm", "velocities_mm_s", "commanded_mm_s", "pedal_mm")
# Plain ints: an IntFlag operation builds an enum member, several times the cost of an int AND.
_ENABLED: Final = int(RobotFlags.ENABLED)
_ESTOP_INPUT: Final = int(RobotFlags.ESTOP_INPUT)
_DRIVE_FAULT: Final = int(RobotFlags.DRIVE_FAULT)
_FORCE_SATURATED: Final = int(RobotFlags.FORCE_SATURATED)
_STROKE_FLAG: Final = int(RobotFlags.STROKE_LIMIT)
_HALTED: Final = int(RobotFlags.ESTOP_INPUT | RobotFlags.DRIVE_FAULT | RobotFlags.BRAKE_ENGAGED)


class SafetySupervisor:
    """Judges each tick against the device's hard limits and the session's safety settings.

    Inputs: the device's ``HardLimits`` and ``Geometry`` (stroke window), a ``SafetyConfig``
    and the control period (s). ``check`` is called once per tick; ``trigger`` reports a
    condition the loop detected itself (a kinematics error while planning, a loop stall, a
    non-finite planned command). ``reset`` clears every latch and counter.
    ``enforce_deadlines`` False makes a missed-deadline streak a ``deadline_warning`` (recorded,
    no action) instead of a ``deadline_streak`` fault.
    """

    def __init__(
        self,
        limits: HardLimits,
        geometry: Geometry,
        config: SafetyConfig,
        period_s: float,
        *,
        enforce_deadlines: bool = True,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be a positive number of seconds, got {period_s!r}")
        self.limits = limits
        self.geometry = geometry
        self.deadline_kind = Kind.DEADLINE_STREAK if enforce_deadlines else Kind.DEADLINE_WARNING
        guard_mm = 0.5 * limits.stroke_margin_mm
        self.stroke_low_mm = geometry.stroke_min_mm + guard_mm
        self.stroke_high_mm = geometry.stroke_max_mm - guard_mm
        self._spasm_ticks_at: deque[int] = deque()
        self._active = 0
        self._n = 0
        self._events: list[SafetyEvent] = []
        self.leg: LegModel | None = None
        self.rom: RomLimits | None = None
        self.hip_deg = math.nan
        self.knee_deg = math.nan
        self.configure(config, period_s)
        self.reset()

    def set_leg(self, leg: LegSpec | None) -> None:
        """Adopt the session's leg model and range-of-motion limits (None: no ROM checks).

        While a session is active and forward kinematics gave the pedal, every ``check``
        estimates the hip and knee angles (``hip_deg``, ``knee_deg``, degrees; NaN when not
        estimated) and fires ``rom_limit`` past a limit by more than the limits' margin.
        """
        self.leg = None if leg is None else leg.model()
        self.rom = None if leg is None else leg.rom.limits()
        self.hip_deg = self.knee_deg = math.nan

    def configure(self, config: SafetyConfig, period_s: float | None = None) -> None:
        """Adopt new session thresholds (and period, s); counters keep running."""
        if period_s is not None:
            self.period_s = period_s
        period = self.period_s
        self.config = config
        # Read every tick: plain attributes of the supervisor, not a pydantic model's (a
        # compiled attribute read of those is a dictionary look-up).
        self._motion_tolerance_mm_s = config.motion_tolerance_mm_s
        self._max_missed_deadlines = config.max_missed_deadlines
        self._spasm_threshold_n = config.spasm_threshold_n
        self.mcf_limit_n = config.effective_mcf_limit_n(self.limits)
        self.position_error_mm = config.effective_position_error_mm(self.limits)
        self.stale_s = config.stale_periods * period
        self.frozen_ticks = max(2, round(config.frozen_force_s / period))
        self.spasm_ticks = max(1, round(config.spasm_min_s / period))
        self.spasm_window_ticks = max(1, round(config.spasm_window_s / period))
        self.runaway_ticks = max(1, round(config.runaway_s / period))
        self.stall_ticks = max(1, round(config.stall_s / period))
        self._model_gain = 1.0 - math.exp(-period / config.actuator_lag_s)
        self._model_step_mm_s = self.limits.max_actuator_accel_mm_s2 * period

    def reset(self) -> None:
        """Clear every latch, counter and the actuator model (after an explicit reset)."""
        self._active = 0
        self._last_mcf = math.nan
        self._same_mcf = 0
        self._above_spasm = 0
        self._spasm_ticks_at.clear()
        self._model = [0.0, 0.0, 0.0]
        self._runaway = [0, 0, 0]
        self._stall = [0, 0, 0]

    @property
    def spasm_count(self) -> int:
        """Spasms within the current window."""
        return len(self._spasm_ticks_at)

    @property
    def expected_velocities_mm_s(self) -> Vec3:
        """The actuator model's expected velocities, mm/s (for diagnostics and tests)."""
        m = self._model
        return (m[0], m[1], m[2])

    def check(self, s: SafetyInputs) -> Verdict:
        """Judge one tick. Returns ``OK`` or a verdict with the events that fired."""
        self._n += 1
        now_mask = 0

        # Non-finite values first: every later comparison with a NaN would be silently False.
        # One sum instead of fourteen isfinite() calls: a NaN or an infinity anywhere makes it
        # non-finite (an overflow of huge finite values only costs the exact count).
        a1, a2, a3 = s.lengths_mm
        b1, b2, b3 = s.velocities_mm_s
        c1, c2, c3 = s.commanded_mm_s
        total = (
            a1 + a2 + a3 + b1 + b2 + b3 + c1 + c2 + c3
            + s.mcf_n + s.mcf_filtered_n + s.timestamp_s + s.force_timestamp_s
        )  # fmt: skip
        if s.kinematics_error is None:
            p1, p2, p3 = s.pedal_mm
            total += p1 + p2 + p3 + s.error_mm
        bad = 0 if total - total == 0.0 else self._count_non_finite(s)
        if bad:
            now_mask |= _BIT[Kind.NON_FINITE]
            self._fire(s, Kind.NON_FINITE, float(bad), 0.0, self._describe_non_finite(s))

        flags = s.flags
        if flags & _ESTOP_INPUT:
            now_mask |= _BIT[Kind.ESTOP_INPUT]
            self._fire(s, Kind.ESTOP_INPUT, 1.0, 0.0, "robot e-stop input")
        if flags & _DRIVE_FAULT:
            now_mask |= _BIT[Kind.DRIVE_FAULT]
            self._fire(s, Kind.DRIVE_FAULT, 1.0, 0.0, "drive reports a fault")
        if s.estop_requested:
            now_mask |= _BIT[Kind.ESTOP_REQUEST]
            self._fire(s, Kind.ESTOP_REQUEST, 1.0, 0.0, "emergency stop requested")

        mcf = s.mcf_n
        limit = self.mcf_limit_n if s.session_active else self.limits.max_mcf_n
        if mcf > limit or mcf < -limit:  # |mcf| > limit (a NaN is non_finite's)
            now_mask |= _BIT[Kind.MCF_LIMIT]
            self._fire(
                s, Kind.MCF_LIMIT, abs(mcf), limit,
                f"|MCF| {abs(mcf):.1f} N above the limit {limit:g} N",
            )  # fmt: skip
        if flags & _FORCE_SATURATED:
            now_mask |= _BIT[Kind.FORCE_SATURATED]
            self._fire(
                s, Kind.FORCE_SATURATED, abs(mcf), self.limits.max_mcf_n,
                f"force sensor saturated at {mcf:.1f} N",
            )  # fmt: skip

        age_s = s.now_s - s.timestamp_s
        if age_s > self.stale_s:
            now_mask |= _BIT[Kind.STALE_POSITION]
            self._fire(
                s, Kind.STALE_POSITION, age_s, self.stale_s,
                f"position sample {age_s * 1e3:.1f} ms old (limit {self.stale_s * 1e3:.1f} ms)",
            )  # fmt: skip
        force_age_s = s.now_s - s.force_timestamp_s
        if force_age_s > self.stale_s:
            now_mask |= _BIT[Kind.STALE_FORCE]
            self._fire(
                s, Kind.STALE_FORCE, force_age_s, self.stale_s,
                f"force sample {force_age_s * 1e3:.1f} ms old "
                f"(limit {self.stale_s * 1e3:.1f} ms)",
            )  # fmt: skip

        if mcf == self._last_mcf:
            self._same_mcf += 1
        else:
            self._same_mcf = 0
            self._last_mcf = mcf
        if self._same_mcf + 1 >= self.frozen_ticks:
            now_mask |= _BIT[Kind.FROZEN_FORCE]
            frozen_s = (self._same_mcf + 1) * self.period_s
            self._fire(
                s, Kind.FROZEN_FORCE, frozen_s, self.config.frozen_force_s,
                f"force reading stuck at {mcf!r} N for {frozen_s:.3f} s",
            )  # fmt: skip

        l1, l2, l3 = s.lengths_mm
        low, high = self.stroke_low_mm, self.stroke_high_mm
        if not (low <= l1 <= high and low <= l2 <= high and low <= l3 <= high) or (
            flags & _STROKE_FLAG
        ):
            now_mask |= _BIT[Kind.STROKE_LIMIT]
            self._fire_stroke(s)

        if s.kinematics_error is not None:
            now_mask |= _BIT[Kind.KINEMATICS]
            self._fire(s, Kind.KINEMATICS, 1.0, 0.0, s.kinematics_error)

        if s.session_active:
            error = s.error_mm if s.error_mm >= 0.0 else -s.error_mm
            if error > self.position_error_mm:
                now_mask |= _BIT[Kind.POSITION_ERROR]
                self._fire(
                    s, Kind.POSITION_ERROR, error, self.position_error_mm,
                    f"{'approach tracking' if s.approaching else 'trajectory'} error "
                    f"{s.error_mm:.1f} mm beyond ±{self.position_error_mm:g} mm",
                )  # fmt: skip
            if not s.link_ok:
                now_mask |= _BIT[Kind.LINK_LOST]
                self._fire(s, Kind.LINK_LOST, 1.0, 0.0, "backend link lost during a session")

        max_missed = self._max_missed_deadlines
        if s.missed_deadlines >= max_missed:
            kind = self.deadline_kind
            now_mask |= _BIT[kind]
            self._fire(
                s, kind, float(s.missed_deadlines), float(max_missed),
                f"{s.missed_deadlines} consecutive control deadlines missed (limit "
                f"{max_missed}); this tick started {s.late_s * 1e3:.1f} ms late "
                f"at a {self.period_s * 1e3:g} ms period",
            )  # fmt: skip

        leg = self.leg
        if leg is not None and s.session_active and s.kinematics_error is None:
            now_mask = self._check_rom(s, leg, now_mask)

        now_mask = self._check_motion(s, now_mask)
        self._check_spasm(s)

        self._active = now_mask
        events = self._events
        if not events:
            return OK
        action = max(event.action for event in events)
        verdict = Verdict(action, tuple(events))
        events.clear()
        return verdict

    def trigger(
        self,
        kind: Kind,
        *,
        value: float,
        threshold: float,
        tick: int,
        time_s: float,
        message: str,
    ) -> Verdict:
        """Report a condition the loop detected itself; always returns a verdict with it."""
        event = SafetyEvent(kind.value, value, threshold, tick, time_s, message, ACTIONS[kind])
        return Verdict(event.action, (event,))

    def check_command(self, velocities_mm_s: Vec3, tick: int, time_s: float) -> Verdict:
        """Judge the planned actuator command before it is sent (non-finite → fault)."""
        v1, v2, v3 = velocities_mm_s
        if math.isfinite(v1) and math.isfinite(v2) and math.isfinite(v3):
            return OK
        bad = sum(not math.isfinite(v) for v in velocities_mm_s)
        return self.trigger(
            Kind.NON_FINITE,
            value=float(bad),
            threshold=0.0,
            tick=tick,
            time_s=time_s,
            message=f"planned actuator command {velocities_mm_s!r} mm/s is not finite",
        )

    # --- the parts of check() that keep state ---------------------------------------------

    def _check_motion(self, s: SafetyInputs, now_mask: int) -> int:
        model = self._model
        runaway = self._runaway
        stall = self._stall
        tol = self._motion_tolerance_mm_s
        flags = s.flags
        enabled = bool(flags & _ENABLED) and not (flags & _HALTED)
        gain, step = self._model_gain, self._model_step_mm_s
        commanded = s.commanded_mm_s
        measured = s.velocities_mm_s
        runaway_ticks = self.runaway_ticks
        stall_ticks = self.stall_ticks
        runaway_at = stall_at = -1
        for i in 0, 1, 2:
            expected = model[i]
            # Drives that are off (or tripped, or e-stopped) follow a zero set-point.
            change = gain * ((commanded[i] if enabled else 0.0) - expected)
            if change > step:
                change = step
            elif change < -step:
                change = -step
            expected += change
            model[i] = expected
            v = measured[i]
            deviation = v - expected
            if deviation > tol or deviation < -tol:  # |v − expected| > tol
                speed = v if v >= 0.0 else -v
                if speed >= (expected if expected >= 0.0 else -expected) or v * expected < 0.0:
                    runaway[i] += 1
                    stall[i] = 0
                elif enabled:
                    stall[i] += 1
                    runaway[i] = 0
                else:
                    # Braking faster than a controlled stop (an e-stop) is not a fault.
                    runaway[i] = stall[i] = 0
                    continue
            else:
                if runaway[i] or stall[i]:
                    runaway[i] = stall[i] = 0
                continue  # both counts are 0, below any threshold (≥ 1 tick)
            if runaway[i] >= runaway_ticks and runaway_at < 0:
                runaway_at = i
            if stall[i] >= stall_ticks and stall_at < 0:
                stall_at = i
        if runaway_at >= 0:
            now_mask |= _BIT[Kind.RUNAWAY]
            i = runaway_at
            self._fire(
                s, Kind.RUNAWAY, abs(measured[i] - model[i]), tol,
                f"actuator {i + 1} moves at {measured[i]:.1f} mm/s, expected {model[i]:.1f} "
                f"mm/s (command {commanded[i]:.1f} mm/s) for {self.config.runaway_s:g} s",
            )  # fmt: skip
        if stall_at >= 0:
            now_mask |= _BIT[Kind.STALL]
            i = stall_at
            self._fire(
                s, Kind.STALL, abs(measured[i] - model[i]), tol,
                f"actuator {i + 1} moves at {measured[i]:.1f} mm/s, expected {model[i]:.1f} "
                f"mm/s (command {commanded[i]:.1f} mm/s) for {self.config.stall_s:g} s",
            )  # fmt: skip
        return now_mask

    def _check_rom(self, s: SafetyInputs, leg: LegModel, now_mask: int) -> int:
        pedal = s.pedal_mm
        hip_deg, knee_deg = estimate_angles(pedal[1], pedal[2], leg)
        self.hip_deg = hip_deg
        self.knee_deg = knee_deg
        rom = self.rom
        if rom is None:
            return now_mask
        violation = rom_violation(hip_deg, knee_deg, rom, rom.margin_deg)
        if violation is not None:
            now_mask |= _BIT[Kind.ROM_LIMIT]
            margin = rom.margin_deg if violation.limit.endswith("flexion_deg") else -rom.margin_deg
            self._fire(
                s, Kind.ROM_LIMIT, violation.angle_deg, violation.limit_deg + margin,
                f"{violation.describe()} (margin {rom.margin_deg:g}°)",
            )  # fmt: skip
        return now_mask

    def _check_spasm(self, s: SafetyInputs) -> None:
        window = self._spasm_ticks_at
        while window and self._n - window[0] >= self.spasm_window_ticks:
            window.popleft()
        if not s.running:
            self._above_spasm = 0
            return
        filtered = s.mcf_filtered_n
        force = filtered if filtered >= 0.0 else -filtered
        if force > self._spasm_threshold_n:
            self._above_spasm += 1
        else:
            self._above_spasm = 0
        if self._above_spasm != self.spasm_ticks:
            return
        cfg = self.config
        window.append(self._n)
        if len(window) > cfg.max_spasms:
            self._emit(
                s, Kind.SPASM_LIMIT, float(len(window)), float(cfg.max_spasms),
                f"{len(window)} spasms within {cfg.spasm_window_s:g} s (more than "
                f"{cfg.max_spasms}): session ends",
            )  # fmt: skip
            return
        self._emit(
            s, Kind.SPASM, force, cfg.spasm_threshold_n,
            f"spasm: |filtered MCF| {force:.1f} N above {cfg.spasm_threshold_n:g} N for "
            f"{cfg.spasm_min_s:g} s ({len(window)} in {cfg.spasm_window_s:g} s)",
        )  # fmt: skip

    # --- event plumbing (only reached when something tripped) ------------------------------

    def _fire(
        self, s: SafetyInputs, kind: Kind, value: float, threshold: float, message: str
    ) -> None:
        if not self._active & _BIT[kind]:
            self._emit(s, kind, value, threshold, message)

    def _emit(
        self, s: SafetyInputs, kind: Kind, value: float, threshold: float, message: str
    ) -> None:
        self._events.append(
            SafetyEvent(kind.value, value, threshold, s.tick, s.time_s, message, ACTIONS[kind])
        )

    def _fire_stroke(self, s: SafetyInputs) -> None:
        low, high = self.stroke_low_mm, self.stroke_high_mm
        for i, length in enumerate(s.lengths_mm):
            if length < low:
                message = f"actuator {i + 1} at {length:.1f} mm, below {low:g} mm"
                self._fire(s, Kind.STROKE_LIMIT, length, low, message)
                return
            if length > high:
                message = f"actuator {i + 1} at {length:.1f} mm, above {high:g} mm"
                self._fire(s, Kind.STROKE_LIMIT, length, high, message)
                return
        self._fire(s, Kind.STROKE_LIMIT, 1.0, 0.0, "robot reports an actuator at a stroke end")

    @staticmethod
    def _count_non_finite(s: SafetyInputs) -> int:
        return len(SafetySupervisor._non_finite_fields(s))

    @staticmethod
    def _non_finite_fields(s: SafetyInputs) -> list[str]:
        names: list[str] = []
        for name in _ACTUATOR_FIELDS:
            if name == "pedal_mm" and s.kinematics_error is not None:
                continue
            values: Vec3 = getattr(s, name)
            names.extend(f"{name}[{i}]" for i, v in enumerate(values) if not math.isfinite(v))
        scalars = ["mcf_n", "mcf_filtered_n", "timestamp_s", "force_timestamp_s"]
        if s.kinematics_error is None:
            scalars.append("error_mm")
        names.extend(name for name in scalars if not math.isfinite(getattr(s, name)))
        return names

    def _describe_non_finite(self, s: SafetyInputs) -> str:
        parts = [f"{name} = {self._value_of(s, name)!r}" for name in self._non_finite_fields(s)]
        return "non-finite value: " + ", ".join(parts)

    @staticmethod
    def _value_of(s: SafetyInputs, name: str) -> float:
        if "[" in name:
            base, index = name.rstrip("]").split("[")
            values: Vec3 = getattr(s, base)
            return values[int(index)]
        value: float = getattr(s, name)
        return value
