"""The control loop: one asyncio task that runs the FPVC strategy at a fixed period.

Every tick k (deadline t0 + k·T, integer ticks, never an accumulated float) runs in this
order (DESIGN.md §2):

1. read the robot state;
2. forward kinematics: pedal position from the actuator lengths;
3. trajectory: closest point, tangent, signed error, phase (one ``locate``);
4. safety checks (``SafetySupervisor.check``); a trigger acts in this same tick;
5. state transitions: the supervisor's verdict first, then the requests queued by other
   tasks (start, pause, resume, stop, reset, set_params), then the program's own (arming,
   phases, spasm pause over, session complete);
6. planning: V_d = V_n + V_t (FPVC) in the active phase, ``passive_velocity`` in warm-up and
   cool-down, the approach's position control (``controller.approach``) in the approach,
   nothing otherwise; feed-forward as the parameters say;
7. inverse Jacobian: actuator velocities at the planner's Jacobian point;
8. command limiting: actuator speed cap, acceleration cap (which also ramps every controlled
   stop down), and the stroke: within the stroke margin of an end no actuator is commanded
   further into it, and toward it the speed is capped so that it can still stop in time;
   in ``fault`` and ``estop`` the command is zero at once;
9. write the command;
10. telemetry sample, Kalman-filtered MCF, features of the active phase, cycles, distance.

The hot path uses plain floats, allocates little beyond floats and tuples, logs nothing and
does no I/O beyond the robot. Other tasks talk to the loop only through its methods, which
validate what they can at once (raising ``ValueError``/``TransitionError``) and queue the
request for the next tick boundary; what a request leads to shows on the event stream
(``events``): state changes, phase changes, parameter changes, rejections, safety events and
the end-of-session summary.

Outcomes (``controller.safety`` has the table): a fault or e-stop zeroes the command in the
same tick and latches until ``reset()``; a lost backend link pauses with a controlled stop
and holds until an explicit ``resume()`` after ``link_restored()``; a spasm pauses, holds for
the configured pause, then resumes at reduced speed; too many spasms stop the session.
A session ends on its duration or cycle target (→ cool-down → stopped), on ``stop()``, or on a
fault/e-stop; its telemetry runs on until the actuators are at rest, then the summary is
published.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Final, Literal

from controller.approach import GAIN_PER_S, REACHED_MM, SETTLE_S, ApproachTracker
from controller.arming import DEFAULT_ARM_AFTER_TICKS, ArmingGate
from controller.clock import Clock
from controller.device import DeviceConfig
from controller.features import FeatureAccumulator, MCFFeatures
from controller.fpvc import (
    CPMShuttle,
    FPVCParams,
    PlannerError,
)
from controller.kalman import DEFAULT_MEASUREMENT_VAR_N2, DEFAULT_PROCESS_VAR_N2, ScalarKalman
from controller.kinematics import (
    JointAngles,
    KinematicsError,
    Vec3,
    forward_angles,
)
from controller.limiter import CommandLimits, limit_command
from controller.plan_command import active_command, approach_command, passive_command
from controller.robot.base import CommandRejected, Robot, RobotError, RobotFlags, RobotState
from controller.safety import (
    OK,
    Action,
    Kind,
    SafetyEvent,
    SafetyInputs,
    SafetySupervisor,
    SupervisorFlags,
    Verdict,
)
from controller.session import DEFAULT_SAFETY, SafetyConfig, SessionLimitError, SessionSpec
from controller.states import (
    LATCHED_STATES,
    SESSION_STATES,
    STATE_CODES,
    Phase,
    ProgramPhases,
    State,
    StateMachine,
    Transition,
    TransitionError,
    Trigger,
)
from controller.telemetry import BoundedQueue, TelemetryBuffer
from controller.trajectory import CycleCounter, PathPoint, Trajectory, TrajectoryError
from controller.watchdog import EmergencyHalt, Watchdog

logger = logging.getLogger(__name__)

_ZERO: Final[Vec3] = (0.0, 0.0, 0.0)

REST_SPEED_MM_S: Final = 0.5
"""Every actuator slower than this (measured) counts as at rest, mm/s."""

FINISH_TIMEOUT_S: Final = 2.0
"""A session that ended is closed after this long even if the actuators never came to rest."""

DEFAULT_EVENTS_MAXLEN: Final = 10_000

_STATE_CODE: Final[dict[State, int]] = {state: STATE_CODES[state.value] for state in State}
_ENABLED: Final = int(RobotFlags.ENABLED)
_NOT_READY: Final = int(RobotFlags.ESTOP_INPUT | RobotFlags.DRIVE_FAULT)
_F_TRIGGERED: Final = int(SupervisorFlags.TRIGGERED)
_F_SPASM: Final = int(SupervisorFlags.SPASM_HOLD)
_F_REDUCED: Final = int(SupervisorFlags.REDUCED_SPEED)
_F_LINK: Final = int(SupervisorFlags.LINK_LOST)
_F_LATE: Final = int(SupervisorFlags.DEADLINE_MISSED)

# Module-level aliases: an Enum member lookup on the class costs more than a global read.
_IDLE: Final = State.IDLE
_READY: Final = State.READY
_RUNNING: Final = State.RUNNING
_PAUSED: Final = State.PAUSED
_ACTIVE: Final = Phase.ACTIVE
_APPROACH: Final = Phase.APPROACH
_NOWHERE: Final = PathPoint(_ZERO, _ZERO, 0.0, 0.0, 0.0, 0.0)
"""``where`` of a tick whose pedal was not located on the path (the approach plans without)."""

Source = Literal["web", "viser", "api", "controller"]


class PauseCause(StrEnum):
    """Why a session is paused: only a spasm pause ends by itself."""

    USER = "user"
    SPASM = "spasm"
    LINK = "link"
    JOURNAL = "journal"


# --- events ------------------------------------------------------------------------------------
#
# ``tick``/``time_s`` are the session's (tick 0 = session start) while a session is open, else
# the loop's own tick; ``session_id`` says which.


@dataclass(frozen=True, slots=True)
class StateChanged:
    tick: int
    time_s: float
    session_id: str | None
    from_state: State
    to_state: State
    trigger: Trigger
    reason: str
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class PhaseChanged:
    tick: int
    time_s: float
    session_id: str
    phase: Phase


@dataclass(frozen=True, slots=True)
class ParamsChanged:
    """An FPVC parameter change applied at this tick: before and after, and who asked."""

    tick: int
    time_s: float
    session_id: str
    before: FPVCParams
    after: FPVCParams
    source: Source
    by: str | None = None
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class RequestRejected:
    """A queued request that was no longer valid when its tick came."""

    tick: int
    time_s: float
    session_id: str | None
    request: str
    reason: str
    request_id: str | None = None


@dataclass(frozen=True, slots=True)
class SessionSummary:
    """End-of-session figures.

    Attributes:
        session_id, mode: the session.
        final_state: the state it ended in (stopped, fault or estop).
        reason: why it ended ("program complete", "stopped by request", "fault: <kind>", ...).
        duration_s: session time from start to close, s (pauses included).
        active_s: running time in the active phase, s.
        cycles: cycles completed over the whole session; active_cycles: in the active phase.
        distance_mm: pedal path length over the session; active_distance_mm: in the active
            phase, mm.
        mean_speed_mm_s: active_distance_mm / active_s (0 without an active phase), mm/s.
        rms_error_mm: RMS of the signed trajectory error over the active phase, mm.
        features: Eq. 21 features of the Kalman-filtered MCF over the active phase (None with
            fewer than two samples).
        first_tick, last_tick, samples: the telemetry recorded (session ticks).
        telemetry_chunks: chunks published (seq 0 … n − 1).
        dropped_samples: samples lost because the record queue overflowed in this session.
        spasms: spasms detected; safety_events: safety events in the session.
        overruns: ticks that started a whole period late during the session.
        final_params: the FPVC parameters in force at the end.
        approach_s: running time of the approach, s (None: the session had none).
        approach_from_mm, approach_to_mm: where the approach started (the pedal, at the first
            plan) and ended (the path's start), {O-XYZ} mm (None without an approach).
    """

    session_id: str
    mode: str
    final_state: State
    reason: str
    duration_s: float
    active_s: float
    cycles: int
    active_cycles: int
    distance_mm: float
    active_distance_mm: float
    mean_speed_mm_s: float
    rms_error_mm: float
    features: MCFFeatures | None
    first_tick: int
    last_tick: int
    samples: int
    telemetry_chunks: int
    dropped_samples: int
    spasms: int
    safety_events: int
    overruns: int
    final_params: FPVCParams
    approach_s: float | None = None
    approach_from_mm: Vec3 | None = None
    approach_to_mm: Vec3 | None = None


LoopEvent = (
    StateChanged | PhaseChanged | ParamsChanged | RequestRejected | SafetyEvent | SessionSummary
)


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """A snapshot for status messages and the view (built on request, never per tick)."""

    state: State
    phase: Phase | None
    session_id: str | None
    tick: int
    time_s: float
    pedal_mm: Vec3
    error_mm: float
    speed_mm_s: float
    mcf_n: float
    mcf_filtered_n: float
    cycles: int
    overruns: int
    missed_deadline_streak: int
    dropped_samples: int
    link_ok: bool
    pause_cause: PauseCause | None
    params: FPVCParams | None


@dataclass(frozen=True, slots=True)
class _Request:
    kind: str
    request_id: str | None = None
    spec: SessionSpec | None = None
    params: FPVCParams | None = None
    source: Source = "controller"
    by: str | None = None


class _Session:
    """Everything one session accumulates; lives from start until its summary."""

    def __init__(
        self,
        spec: SessionSpec,
        k0: int,
        zc_threshold_n: float | None,
        approach: ApproachTracker | None = None,
    ) -> None:
        self.spec = spec
        self.session_id = spec.session_id
        self.trajectory: Trajectory = spec.trajectory.build()
        self.is_line = self.trajectory.kind == "line"
        self.params = spec.params
        self.k0 = k0
        self.program = ProgramPhases(
            warmup_ticks=spec.ticks(spec.program.warmup_s),
            active_ticks=None if spec.duration_s is None else max(1, spec.ticks(spec.duration_s)),
            cycle_target=spec.cycle_target,
            cooldown_ticks=spec.ticks(spec.program.cooldown_s),
            approach=approach is not None,
        )
        self.approach = approach
        self.counter = CycleCounter.for_trajectory(self.trajectory)
        self.shuttle = CPMShuttle(self.trajectory.length_mm) if self.is_line else None
        self.features = (
            FeatureAccumulator() if zc_threshold_n is None else FeatureAccumulator(zc_threshold_n)
        )
        self.pause_cause: PauseCause | None = None
        self.resume_at_k = 0
        self.reduced_ticks_left = 0
        self.cycles_at_active_start: int | None = None
        self.active_ticks = 0
        self.distance_mm = 0.0
        self.active_distance_mm = 0.0
        self.error_sq_sum = 0.0
        self.error_count = 0
        self.spasms = 0
        self.safety_events = 0
        self.overruns = 0
        self.samples = 0
        self.last_tick = 0
        self.dropped_at_start = 0
        self.ended_at_k: int | None = None
        self.end_reason = ""
        self.prev_pedal: Vec3 | None = None


class ControlLoop:
    """The FPVC control loop for one robot.

    Args:
        robot: the robot, simulated or real.
        device: its device configuration (geometry, hard limits).
        clock: ``SimClock`` for fast simulation, ``RealClock`` for real time.
        spec: a session to start as soon as the loop is ready (optional).
        period_s: the control period, s, until a session asks for another.
        safety: supervisor thresholds outside sessions (sessions bring their own).
        telemetry: the buffer to record into (default: a new one with default sizes).
        events_maxlen: capacity of the event stream.
        watchdog_timeout_s: start a watchdog thread that halts the robot when no tick ran for
            this long (s); the robot must then provide ``emergency_halt()``.
        zc_threshold_n: the zero-crossing hysteresis of the features, N (None: the default).
        arm_after_ticks: consecutive on-time ticks before the robot is armed
            (``controller.arming``).
        approach: begin every session with the approach to its path's start (the default);
            False starts the program where the pedal stands, for the paper's experiments,
            whose convergence from a printed initial point is what they measure.

    Raises:
        ValueError: a bad period, or a watchdog for a robot without ``emergency_halt()``.
    """

    def __init__(
        self,
        robot: Robot,
        device: DeviceConfig,
        clock: Clock,
        *,
        spec: SessionSpec | None = None,
        period_s: float = 0.002,
        safety: SafetyConfig = DEFAULT_SAFETY,
        telemetry: TelemetryBuffer | None = None,
        events_maxlen: int = DEFAULT_EVENTS_MAXLEN,
        watchdog_timeout_s: float | None = None,
        zc_threshold_n: float | None = None,
        arm_after_ticks: int = DEFAULT_ARM_AFTER_TICKS,
        approach: bool = True,
    ) -> None:
        if not (math.isfinite(period_s) and 0.0 < period_s <= 0.1):
            raise ValueError(f"period_s must be in (0, 0.1] s, got {period_s!r}")
        self.robot = robot
        self.device = device
        self.clock = clock
        self.geometry = device.geometry
        self.limits = device.limits
        self.period_s = period_s
        self._default_safety = safety
        self._zc_threshold_n = zc_threshold_n
        enforce = device.deadlines_enforced
        self._approach = approach
        self.supervisor = SafetySupervisor(
            self.limits, self.geometry, safety, period_s, enforce_deadlines=enforce
        )
        self._arming = ArmingGate(arm_after_ticks)
        self.machine = StateMachine()
        # The tick reads the state several times: a mirror kept by the machine's own listener
        # is a plain attribute read instead of a property call each time.
        self._state_now = self.machine.state
        self.machine.add_listener(self._follow_state)
        self.telemetry = telemetry if telemetry is not None else TelemetryBuffer()
        self.events: BoundedQueue[LoopEvent] = BoundedQueue(events_maxlen)
        self._kalman = self._new_kalman(period_s)
        self._requests: deque[_Request] = deque()
        self._inputs = SafetyInputs()
        self._session: _Session | None = None
        self._pending_spec = spec

        self.watchdog: Watchdog | None = None
        if watchdog_timeout_s is not None:
            if not isinstance(robot, EmergencyHalt):
                raise ValueError(
                    f"a watchdog needs a robot with emergency_halt(); {type(robot).__name__} "
                    "has none"
                )
            self.watchdog = Watchdog(robot.emergency_halt, timeout_s=watchdog_timeout_s)
        self._stalls_seen = 0

        self._max_pedal_speed = self.limits.max_pedal_speed_mm_s
        self._limits = CommandLimits.for_device(device, period_s)

        self._k = 0
        self._base_k = 0
        self._base_s = 0.0
        self._running = False
        self._exit_requested = False
        self._started_once = False
        self._needs_enable = True
        self._estop_requested = False
        self._estop_robot = False
        self._link_ok = True
        self._reports: deque[tuple[Kind, str, float, float]] = deque()
        self._storage_error: str | None = None
        self._no_state_ticks = 0
        self._reading: RobotState | None = None
        self._command: Vec3 = _ZERO
        self._pedal: Vec3 = _ZERO
        self._error_mm = 0.0
        self._mcf_n = 0.0
        self._mcf_filtered_n = 0.0
        self._v_t_mm_s = 0.0
        self._missed_streak = 0
        self.overruns = 0
        self.comm_errors = 0
        self._comm_failing = False

    # --- public API (safe to call from other tasks; applied at the next tick boundary) -------

    @property
    def state(self) -> State:
        return self.machine.state

    @property
    def tick(self) -> int:
        """The loop tick about to run (ticks since the loop was created)."""
        return self._k

    def deadline_s(self, tick: int) -> float:
        """The clock time (s) at which loop tick ``tick`` is scheduled on the current grid."""
        return self._base_s + (tick - self._base_k) * self.period_s

    @property
    def session_id(self) -> str | None:
        return None if self._session is None else self._session.session_id

    @property
    def link_ok(self) -> bool:
        return self._link_ok

    @property
    def pending_session_id(self) -> str | None:
        """The session a queued or deferred start will begin, if any."""
        for request in self._requests:
            if request.spec is not None:
                return request.spec.session_id
        return None if self._pending_spec is None else self._pending_spec.session_id

    def start(self, spec: SessionSpec, *, request_id: str | None = None) -> None:
        """Start a session (from ready, or after a previous session stopped).

        Raises ``SessionLimitError`` (a ValueError) naming a session field beyond the device's
        hard caps or out of reach, and ``TransitionError`` if the state does not allow a start.
        """
        spec.validate_for(self.device)
        self._require(Trigger.START, "start")
        if self._storage_error is not None:
            raise TransitionError(f"cannot start: the journal failed ({self._storage_error})")
        if any(r.kind == "start" for r in self._requests):
            raise TransitionError("a session start is already pending")
        if self._approach:
            spec.plan_approach(self.device, self._pedal)  # refused now, not at the next tick
        self._requests.append(_Request("start", request_id, spec=spec))

    def start_when_ready(self, spec: SessionSpec) -> None:
        """Start ``spec`` as soon as the loop is ready (e.g. right after start-up).

        Raises ``SessionLimitError`` like ``start``.
        """
        spec.validate_for(self.device)
        self._pending_spec = spec

    def pause(self, *, request_id: str | None = None) -> None:
        """Pause the running session (controlled stop, then hold)."""
        if self.state is not State.PAUSED:
            self._require(Trigger.PAUSE, "pause")
        self._requests.append(_Request("pause", request_id))

    def resume(self, *, request_id: str | None = None) -> None:
        """Resume a paused session (refused while the backend link is down)."""
        self._require(Trigger.RESUME, "resume")
        if not self._link_ok:
            raise TransitionError("cannot resume while the backend link is lost")
        if self._storage_error is not None:
            raise TransitionError(f"cannot resume: the journal failed ({self._storage_error})")
        self._requests.append(_Request("resume", request_id))

    def stop(self, *, request_id: str | None = None) -> None:
        """End the session now with a controlled stop (no cool-down)."""
        self._require(Trigger.STOP, "stop")
        self._requests.append(_Request("stop", request_id))

    def estop(self, *, request_id: str | None = None) -> None:
        """Emergency stop: judged as a safety trigger in the very next tick (any state)."""
        self._estop_requested = True
        logger.warning("emergency stop requested%s", f" ({request_id})" if request_id else "")

    def reset(self, *, by: str = "controller", request_id: str | None = None) -> None:
        """Leave fault, estop or stopped for idle; never moves the robot (re-arms once it is
        healthy)."""
        self._require(Trigger.RESET, "reset")
        self._requests.append(_Request("reset", request_id, by=by))

    def set_params(
        self,
        params: FPVCParams,
        *,
        by: str | None = None,
        source: Source = "controller",
        request_id: str | None = None,
    ) -> None:
        """Change the running session's FPVC parameters at the next tick.

        Raises ``SessionLimitError`` when ``params.v_max_mm_s`` exceeds the device's pedal speed
        cap, and ``TransitionError`` outside a running or paused session.
        """
        session = self._session
        if session is None or self.state not in SESSION_STATES:
            raise TransitionError("set_params needs a running or paused session")
        if params.v_max_mm_s > self._max_pedal_speed:
            raise SessionLimitError(
                "params.v_max_mm_s",
                f"{params.v_max_mm_s:g} exceeds the device's hard cap max_pedal_speed_mm_s = "
                f"{self._max_pedal_speed:g}",
            )
        self._requests.append(
            _Request("set_params", request_id, params=params, source=source, by=by)
        )

    def report(self, kind: Kind, message: str, *, value: float = 1.0,
               threshold: float = 0.0) -> None:  # fmt: skip
        """A condition another task detected (``journal_failed``, ``shutdown``): a safety event
        judged at the next tick (``controller.safety`` says what each kind does)."""
        self._reports.append((kind, message, value, threshold))
        if kind is Kind.JOURNAL_FAILED:
            self._storage_error = message

    def link_lost(self) -> None:
        """The backend link is down: a running session stops under control and holds."""
        if self._link_ok:
            logger.warning("backend link lost")
        self._link_ok = False

    def link_restored(self) -> None:
        """The backend link is back; motion resumes only on an explicit ``resume()``."""
        if not self._link_ok:
            logger.info("backend link restored")
        self._link_ok = True

    def request_exit(self) -> None:
        """Make ``run`` return after the current tick (the robot is commanded to zero)."""
        self._exit_requested = True

    def status(self) -> LoopStatus:
        """The latest figures of the loop (for the link's status message and the view)."""
        session = self._session
        tick = self._k - 1 if session is None else max(0, self._k - 1 - session.k0)
        return LoopStatus(
            state=self.state,
            phase=None if session is None else session.program.phase,
            session_id=self.session_id,
            tick=max(0, tick),
            time_s=max(0, tick) * self.period_s,
            pedal_mm=self._pedal,
            error_mm=self._error_mm,
            speed_mm_s=abs(self._v_t_mm_s),
            mcf_n=self._mcf_n,
            mcf_filtered_n=self._mcf_filtered_n,
            cycles=0 if session is None else session.counter.count,
            overruns=self.overruns,
            missed_deadline_streak=self._missed_streak,
            dropped_samples=self.telemetry.dropped_samples,
            link_ok=self._link_ok,
            pause_cause=None if session is None else session.pause_cause,
            params=None if session is None else session.params,
        )

    async def run_for(self, ticks: int) -> None:
        """Run exactly ``ticks`` ticks (for simulations and tests)."""
        if ticks < 0:
            raise ValueError(f"ticks must be >= 0, got {ticks}")
        if ticks:
            await self.run(max_ticks=ticks)

    async def run(
        self, until: Callable[[], bool] | None = None, *, max_ticks: int | None = None
    ) -> None:
        """Run ticks on the clock's deadlines until ``until()`` is true (checked after each
        tick), ``max_ticks`` ticks have run, ``request_exit()`` was called, or the task is
        cancelled. Always ends by commanding zero velocity."""
        if self._running:
            raise RuntimeError("the control loop is already running")
        self._running = True
        self._exit_requested = False
        clock = self.clock
        if self._started_once:
            # Resume on the same tick grid when the next deadline is still ahead (always so on
            # virtual time); after a longer break start a new grid rather than run late.
            deadline_s = self._base_s + (self._k - self._base_k) * self.period_s
            if clock.now() <= deadline_s:
                await clock.sleep_until(deadline_s)
            else:
                self._base_s = clock.now()
                self._base_k = self._k
        else:
            self._base_s = clock.now()
            self._base_k = self._k
        ran = 0
        if self.watchdog is not None:
            self.watchdog.start()
        try:
            if not self._started_once:
                self._started_once = True
                logger.info(
                    "control loop starts at %.0f Hz on %s", 1.0 / self.period_s, self.device.name
                )
            while True:
                await self._tick()
                self._k += 1
                ran += 1
                if self._exit_requested or (max_ticks is not None and ran >= max_ticks):
                    break
                if until is not None and until():
                    break
                await clock.sleep_until(self._base_s + (self._k - self._base_k) * self.period_s)
        finally:
            self._running = False
            if self.watchdog is not None:
                self.watchdog.stop()
            self._command = _ZERO
            try:
                await self.robot.command(_ZERO)
            except RobotError as exc:
                logger.error("could not command zero velocity on exit: %s", exc)

    # --- the tick ------------------------------------------------------------------------------

    async def _tick(self) -> None:
        k = self._k
        period = self.period_s
        clock_now = self.clock.now()
        late_s = clock_now - (self._base_s + (k - self._base_k) * period)
        flags_extra = 0
        if late_s >= period:
            self._missed_streak += 1
            self.overruns += 1
            flags_extra |= _F_LATE
            if self._session is not None:
                self._session.overruns += 1
        else:
            self._missed_streak = 0
        self._arming.note(
            late_s < period, self._missed_streak >= self.supervisor.config.max_missed_deadlines
        )
        watchdog = self.watchdog
        if watchdog is not None:
            watchdog.beat()
            if watchdog.stall_count != self._stalls_seen:
                self._report_stalls(watchdog, k)

        # 1. read the robot state
        robot = self.robot
        try:
            reading = await robot.read()
        except RobotError as exc:
            self.comm_errors += 1
            if not self._comm_failing:
                logger.error("robot read failed: %s", exc)
                self._comm_failing = True
            reading_or_none = self._reading
            if reading_or_none is None:
                await self._tick_without_state(k)
                return
            reading = reading_or_none
        else:
            if self._comm_failing:
                logger.info("robot answers again after %d failed exchanges", self.comm_errors)
                self._comm_failing = False
            self._reading = reading
        lengths = reading.lengths_mm

        # 2. forward kinematics
        kinematics_error: str | None = None
        angles: JointAngles | None = None
        try:
            pedal, angles = forward_angles(lengths, self.geometry)
        except KinematicsError as exc:
            kinematics_error = f"forward kinematics: {exc}"
            pedal = self._pedal
        else:
            self._pedal = pedal  # a session begun at this tick plans its approach from here

        # 3. trajectory
        session = self._session
        error_mm = 0.0
        along_mm = 0.0
        path_phase = 0.0
        located = False
        where = _NOWHERE
        if session is not None and kinematics_error is None:
            try:
                where = session.trajectory.locate(pedal)
            except TrajectoryError as exc:
                # Off the path (say, on the circle's axis) is where an approach may begin.
                if session.program.phase is not _APPROACH:
                    kinematics_error = f"trajectory: {exc}"
            else:
                error_mm = where.signed_error_mm
                along_mm = where.along_mm
                path_phase = where.phase
                located = True

        mcf = reading.mcf_n
        # A non-finite reading must not poison the filter; the supervisor faults on it.
        filtered = self._kalman.update(mcf) if mcf - mcf == 0.0 else self._kalman.value

        # 4. safety checks
        machine = self.machine
        s = self._inputs
        if session is not None:
            stick = k - session.k0
            s.tick = stick
            s.time_s = stick * period
        else:
            s.tick = k
            s.time_s = k * period
        s.now_s = clock_now
        s.lengths_mm = lengths
        s.velocities_mm_s = reading.velocities_mm_s
        s.mcf_n = mcf
        s.mcf_filtered_n = filtered
        s.timestamp_s = reading.timestamp_s
        s.force_timestamp_s = reading.force_timestamp_s
        robot_flags = int(reading.flags)
        s.flags = robot_flags
        s.commanded_mm_s = self._command
        s.pedal_mm = pedal
        if session is not None and session.program.phase is _APPROACH and session.approach:
            # Until the path's start is reached the error judged is the approach's own.
            s.error_mm = session.approach.tracking_error_mm(pedal)
            s.approaching = True
        else:
            s.error_mm = error_mm
            s.approaching = False
        s.kinematics_error = kinematics_error
        s.missed_deadlines = 0 if self._state_now is _IDLE else self._missed_streak
        s.late_s = late_s
        s.link_ok = self._link_ok
        s.estop_requested = self._estop_requested
        self._estop_requested = False
        state = self._state_now
        s.session_active = state in SESSION_STATES
        s.running = state is _RUNNING
        verdict = self.supervisor.check(s)

        # 5. transitions
        if verdict is not OK:
            flags_extra |= _F_TRIGGERED
            self._on_verdict(verdict, k)
        while self._reports:
            flags_extra |= _F_TRIGGERED
            kind, message, value, threshold = self._reports.popleft()
            tick, time_s = self._labels(k)
            self._on_verdict(self.supervisor.trigger(kind, value=value, threshold=threshold,
                                                     tick=tick, time_s=time_s, message=message),
                             k)  # fmt: skip
        if self._requests:
            self._apply_requests(k)
        if self._state_now is _IDLE and self._needs_enable:
            await self._enable(k)
        else:
            self._program(k, robot_flags, verdict is OK)
        if self._session is not session and kinematics_error is None:
            # A session began at this tick: locate the pedal on its path before planning.
            session = self._session
            if session is not None:
                try:
                    where = session.trajectory.locate(pedal)
                except TrajectoryError as exc:
                    if session.program.phase is not _APPROACH:
                        kinematics_error = f"trajectory: {exc}"
                else:
                    error_mm = where.signed_error_mm
                    along_mm = where.along_mm
                    path_phase = where.phase
                    located = True
        session = self._session
        state = self._state_now

        # 6.–7. planning and the inverse Jacobian
        v_n = 0.0
        v_t = 0.0
        planned = _ZERO
        if (
            state is _RUNNING
            and session is not None
            and (located or (session.program.phase is _APPROACH and kinematics_error is None))
        ):
            try:
                planned, v_n, v_t = self._plan(session, pedal, angles, filtered, where)
            except (KinematicsError, PlannerError, TrajectoryError) as exc:
                planned = _ZERO
                v_n = v_t = 0.0
                flags_extra |= _F_TRIGGERED
                tick, time_s = self._labels(k)
                self._on_verdict(
                    self.supervisor.trigger(
                        Kind.KINEMATICS, value=1.0, threshold=0.0, tick=tick, time_s=time_s,
                        message=f"planning: {exc}",
                    ),
                    k,
                )  # fmt: skip
            else:
                total = planned[0] + planned[1] + planned[2]
                if total - total != 0.0:  # a NaN or infinity in the plan (never sent)
                    tick, time_s = self._labels(k)
                    verdict = self.supervisor.check_command(planned, tick, time_s)
                    planned = _ZERO
                    flags_extra |= _F_TRIGGERED
                    self._on_verdict(verdict, k)
            if session.reduced_ticks_left:
                flags_extra |= _F_REDUCED
            state = self._state_now

        # 8. command limiting
        if state in LATCHED_STATES:
            command = _ZERO
        else:
            command, limited = limit_command(planned, self._command, lengths, self._limits)
            flags_extra |= limited

        # 9. write the command
        if self._estop_robot:
            self._estop_robot = False
            try:
                await robot.estop()
            except RobotError as exc:
                logger.error("robot e-stop not confirmed: %s", exc)
        try:
            await robot.command(command)
        except CommandRejected as exc:
            command = _ZERO
            tick, time_s = self._labels(k)
            self._on_verdict(
                self.supervisor.trigger(
                    Kind.NON_FINITE, value=1.0, threshold=0.0, tick=tick, time_s=time_s,
                    message=f"robot rejected the command: {exc}",
                ),
                k,
            )  # fmt: skip
        except RobotError as exc:
            self.comm_errors += 1
            if not self._comm_failing:
                logger.error("robot command failed: %s", exc)
                self._comm_failing = True
        self._command = command

        # 10. telemetry and session figures
        self._pedal = pedal
        self._error_mm = error_mm
        self._mcf_n = mcf
        self._mcf_filtered_n = filtered
        self._v_t_mm_s = v_t
        if session is not None:
            if session.pause_cause is PauseCause.SPASM:
                flags_extra |= _F_SPASM
            if not self._link_ok:
                flags_extra |= _F_LINK
            counting = located and session.program.phase is not _APPROACH
            cycles = session.counter.update(along_mm) if counting else session.counter.count
            px, py, pz = pedal
            if kinematics_error is None:
                previous = session.prev_pedal
                if previous is not None:
                    dx = px - previous[0]
                    dy = py - previous[1]
                    dz = pz - previous[2]
                    step_mm = math.sqrt(dx * dx + dy * dy + dz * dz)
                    session.distance_mm += step_mm
                else:
                    step_mm = 0.0
                session.prev_pedal = pedal
                if state is _RUNNING and session.program.phase is _ACTIVE:
                    session.active_ticks += 1
                    session.active_distance_mm += step_mm
                    session.features.add(filtered)
                    session.error_sq_sum += error_mm * error_mm
                    session.error_count += 1
            stick = k - session.k0
            l1, l2, l3 = lengths
            c1, c2, c3 = command
            m1, m2, m3 = reading.velocities_mm_s
            self.telemetry.append(
                stick, stick * period, _STATE_CODE[state], session.program.phase_code,
                robot_flags | flags_extra, px, py, pz, l1, l2, l3, c1, c2, c3, m1, m2, m3,
                v_n, v_t, mcf, filtered, error_mm, path_phase, cycles,
            )  # fmt: skip
            session.samples += 1
            session.last_tick = stick
            if session.ended_at_k is not None and self._at_rest(reading, command, k, session):
                self._close_session(k)
        machine.tick()

    async def _tick_without_state(self, k: int) -> None:
        """No reading has ever arrived: keep the command at zero and fault once it is stale."""
        self._no_state_ticks += 1
        stale_ticks = self.supervisor.stale_s / self.period_s
        if self._no_state_ticks > stale_ticks and not self.machine.latched:
            self._on_verdict(
                self.supervisor.trigger(
                    Kind.STALE_POSITION, value=self._no_state_ticks * self.period_s,
                    threshold=self.supervisor.stale_s, tick=k, time_s=k * self.period_s,
                    message="no state has been read from the robot",
                ),
                k,
            )  # fmt: skip
        if self._requests:
            self._apply_requests(k)
        try:
            await self.robot.command(_ZERO)
        except RobotError:
            self.comm_errors += 1
        self._command = _ZERO
        self.machine.tick()

    # --- planning and limiting -----------------------------------------------------------------

    def _plan(
        self,
        session: _Session,
        pedal: Vec3,
        angles: JointAngles | None,
        filtered_n: float,
        where: PathPoint,
    ) -> tuple[Vec3, float, float]:
        # ``where`` is this tick's ``locate(pedal)``: handed on so the planner does not project
        # the pedal a second time; ``angles`` are the forward kinematics' joint angles of it.
        spec = session.spec
        params = session.params
        trajectory = session.trajectory
        approach = session.approach
        if session.program.phase is _APPROACH and approach is not None:
            (vx, vy, vz), v_t, error = approach.follow(self._k, pedal)
            v_n = GAIN_PER_S * error  # the speed of the pull back to the reference point
            cap = self._max_pedal_speed
            return approach_command(pedal, angles, vx, vy, vz, self.geometry, cap), v_n, v_t
        # The planner, the cut after a spasm, the speed cap and the inverse Jacobian run in one
        # compiled call (controller.plan_command).
        resume = spec.safety.resume_speed_factor if session.reduced_ticks_left else None
        if session.program.phase is _ACTIVE:
            planned = active_command(
                pedal, angles, filtered_n, trajectory, params, spec.direction, where,
                self.geometry, self._max_pedal_speed, resume,
            )  # fmt: skip
        else:
            heading = session.shuttle.update(where.along_mm) if session.shuttle is not None else 1
            planned = passive_command(
                pedal, angles, trajectory, spec.program.passive_speed_mm_s, spec.direction,
                params, heading, where, self.geometry, self._max_pedal_speed, resume,
            )  # fmt: skip
        if session.reduced_ticks_left:
            session.reduced_ticks_left -= 1
        return planned

    # --- transitions ---------------------------------------------------------------------------

    def _labels(self, k: int) -> tuple[int, float]:
        session = self._session
        tick = k - session.k0 if session is not None else k
        return tick, tick * self.period_s

    def _publish(self, event: LoopEvent) -> None:
        self.events.put(event)

    def _fire(self, trigger: Trigger, k: int, reason: str, request_id: str | None = None) -> bool:
        transition = self.machine.fire(trigger, tick=k, reason=reason)
        if transition is None:
            return False
        tick, time_s = self._labels(k)
        self._publish(
            StateChanged(
                tick, time_s, self.session_id, transition.from_state, transition.to_state,
                trigger, reason, request_id,
            )
        )  # fmt: skip
        return True

    def _on_verdict(self, verdict: Verdict, k: int) -> None:
        session = self._session
        for event in verdict.events:
            stamped = replace(event, session_id=self.session_id)
            if session is not None:
                session.safety_events += 1
            logger.warning("safety %s: %s", event.kind, event.message)
            self._publish(stamped)
        action = verdict.action
        kinds = ", ".join(e.kind for e in verdict.events)
        reason = "; ".join(e.message for e in verdict.events)
        state = self.machine.state
        if action is Action.ESTOP:
            # The robot's own e-stop input is already latched; a request must reach it.
            requested = any(e.kind == Kind.ESTOP_REQUEST for e in verdict.events)
            if self._fire(Trigger.ESTOP, k, reason) or requested:
                self._estop_robot = True
            self._end_session(k, f"estop: {kinds}")
        elif action is Action.FAULT:
            if self._fire(Trigger.FAULT, k, reason):
                self._end_session(k, f"fault: {kinds}")
        elif action is Action.SAFE_STOP:
            if state in SESSION_STATES:
                self._fire(Trigger.STOP, k, reason)
                self._end_session(k, f"safe stop: {kinds}")
        elif action is Action.HOLD and session is not None:
            if state is State.RUNNING:
                self._fire(Trigger.PAUSE, k, reason)
            if self.machine.state is State.PAUSED:
                journal = any(e.kind == Kind.JOURNAL_FAILED for e in verdict.events)
                session.pause_cause = PauseCause.JOURNAL if journal else PauseCause.LINK
        elif action is Action.SPASM_PAUSE and session is not None:
            session.spasms += 1
            if state is State.RUNNING:
                self._fire(Trigger.PAUSE, k, reason)
                session.pause_cause = PauseCause.SPASM
                session.resume_at_k = k + session.spec.ticks(session.spec.safety.spasm_pause_s)

    def _end_session(self, k: int, reason: str) -> None:
        session = self._session
        if session is not None and session.ended_at_k is None:
            session.ended_at_k = k
            session.end_reason = reason
            session.pause_cause = None

    def _reject(self, request: _Request, k: int, reason: str) -> None:
        tick, time_s = self._labels(k)
        logger.info("request %s rejected: %s", request.kind, reason)
        self._publish(
            RequestRejected(tick, time_s, self.session_id, request.kind, reason, request.request_id)
        )

    def _apply_requests(self, k: int) -> None:
        while self._requests:
            request = self._requests.popleft()
            try:
                self._apply(request, k)
            except TransitionError as exc:
                self._reject(request, k, str(exc))

    def _apply(self, request: _Request, k: int) -> None:
        machine = self.machine
        session = self._session
        kind = request.kind
        if kind == "start":
            assert request.spec is not None
            machine.target(Trigger.START)
            try:
                self._begin_session(request.spec, k, request.request_id)
            except ValueError as exc:
                # A session the planner cannot run is refused, never a crash of the loop.
                raise TransitionError(f"session {request.spec.session_id}: {exc}") from exc
        elif kind == "pause":
            if machine.state is State.PAUSED and session is not None:
                session.pause_cause = PauseCause.USER
                return
            machine.target(Trigger.PAUSE)
            self._fire(Trigger.PAUSE, k, "paused by request", request.request_id)
            if session is not None:
                session.pause_cause = PauseCause.USER
        elif kind == "resume":
            machine.target(Trigger.RESUME)
            if not self._link_ok:
                raise TransitionError("cannot resume while the backend link is lost")
            threshold = self.supervisor.config.spasm_threshold_n
            if abs(self._mcf_filtered_n) > threshold:
                raise TransitionError(
                    f"cannot resume while |MCF| {abs(self._mcf_filtered_n):.1f} N is above the "
                    f"spasm threshold {threshold:g} N"
                )
            self._fire(Trigger.RESUME, k, "resumed by request", request.request_id)
            if session is not None:
                session.pause_cause = None
        elif kind == "stop":
            machine.target(Trigger.STOP)
            self._fire(Trigger.STOP, k, "stopped by request", request.request_id)
            self._end_session(k, "stopped by request")
        elif kind == "reset":
            machine.target(Trigger.RESET)
            if session is not None:
                self._close_session(k)
            self._fire(Trigger.RESET, k, f"reset by {request.by}", request.request_id)
            self.supervisor.configure(self._default_safety)
            self.supervisor.reset()
            self._kalman = self._new_kalman(self.period_s)
            self._needs_enable = True
        elif kind == "set_params":
            assert request.params is not None
            if session is None or machine.state not in SESSION_STATES:
                raise TransitionError("set_params needs a running or paused session")
            before = session.params
            session.params = request.params
            tick, time_s = self._labels(k)
            logger.info("session %s: parameters changed by %s", session.session_id, request.by)
            self._publish(
                ParamsChanged(
                    tick, time_s, session.session_id, before, request.params, request.source,
                    request.by, request.request_id,
                )
            )  # fmt: skip

    def _begin_session(self, spec: SessionSpec, k: int, request_id: str | None) -> None:
        approach = None
        if self._approach:
            # From where the pedal stands now; a start it cannot reach is refused (ValueError).
            approach = ApproachTracker(
                spec.plan_approach(self.device, self._pedal), spec.period_s, self.geometry,
                self.limits.stroke_margin_mm,
            )  # fmt: skip
        if self._session is not None:
            self._close_session(k)
        if not math.isclose(spec.period_s, self.period_s, rel_tol=1e-9):
            # Re-base the deadline grid at this tick so the next deadline is one new period on.
            self._base_s += (k - self._base_k) * self.period_s
            self._base_k = k
            logger.info(
                "control period %.1f ms → %.1f ms", self.period_s * 1e3, spec.period_s * 1e3
            )
            self.period_s = spec.period_s
            self._kalman = self._new_kalman(spec.period_s)
            self._limits = CommandLimits.for_device(self.device, spec.period_s)
        self.supervisor.configure(spec.safety, spec.period_s)
        session = _Session(spec, k, self._zc_threshold_n, approach)
        session.dropped_at_start = self.telemetry.dropped_samples
        self._session = session
        self.telemetry.begin(spec.session_id)
        self._fire(Trigger.START, k, f"session {spec.session_id} ({spec.mode})", request_id)
        if session.program.phase is Phase.ACTIVE:
            session.cycles_at_active_start = 0
        self._publish(PhaseChanged(0, 0.0, spec.session_id, session.program.phase))
        logger.info("session %s started: %s", spec.session_id, spec.mode)

    async def _enable(self, k: int) -> None:
        """Power the drives (idle after start-up or a reset); a failure is a drive fault."""
        self._needs_enable = False
        try:
            await self.robot.enable()
        except RobotError as exc:
            tick, time_s = self._labels(k)
            self._on_verdict(
                self.supervisor.trigger(
                    Kind.DRIVE_FAULT, value=1.0, threshold=0.0, tick=tick, time_s=time_s,
                    message=f"robot enable failed: {exc}",
                ),
                k,
            )  # fmt: skip

    def _program(self, k: int, robot_flags: int, healthy: bool) -> None:
        """The loop's own transitions: arming, a pending start, phases, the spasm pause."""
        state = self._state_now
        session = self._session
        if state is _IDLE:
            if healthy and robot_flags & _ENABLED and not robot_flags & _NOT_READY \
                    and self._arming.ready:  # fmt: skip
                self._fire(Trigger.ARM, k, "robot enabled and healthy")
            return
        if state is _READY:
            spec = self._pending_spec
            if spec is None:
                return
            self._pending_spec = None
            try:
                spec.validate_for(self.device)
                self._begin_session(spec, k, None)
            except ValueError as exc:  # SessionLimitError, TransitionError, a planner refusal
                self._reject(_Request("start", spec=spec), k, str(exc))
                return
            state = self._state_now
            session = self._session
        if state is _RUNNING:
            if session is None:
                return
            program = session.program
            if program.phase is _APPROACH:
                self._approach_progress(k, session)
                if self._state_now is not _RUNNING or program.phase is _APPROACH:
                    return
            start = session.cycles_at_active_start
            new_phase = program.step(0 if start is None else session.counter.count - start)
            if new_phase is not None:
                if new_phase is _ACTIVE:
                    session.cycles_at_active_start = session.counter.count
                tick, time_s = self._labels(k)
                self._publish(PhaseChanged(tick, time_s, session.session_id, new_phase))
                logger.info("session %s: phase %s", session.session_id, new_phase.name.lower())
            if program.done:
                self._fire(Trigger.STOP, k, "program complete")
                self._end_session(k, "program complete")
        elif (
            state is _PAUSED
            and session is not None
            and session.pause_cause is PauseCause.SPASM
            and k >= session.resume_at_k
            and abs(self._kalman.value) <= session.spec.safety.spasm_threshold_n
        ):
            self._fire(Trigger.RESUME, k, "spasm pause over: resuming at reduced speed")
            session.pause_cause = None
            session.reduced_ticks_left = session.spec.ticks(session.spec.safety.reduced_speed_s)

    def _approach_progress(self, k: int, session: _Session) -> None:
        """End the approach once the pedal is at the path's start; fault when it is overdue."""
        tracker = session.approach
        pedal = self._pedal
        if tracker is None or tracker.reached(pedal):
            phase = session.program.end_approach()
            if phase is _ACTIVE:
                session.cycles_at_active_start = session.counter.count
            tick, time_s = self._labels(k)
            self._publish(PhaseChanged(tick, time_s, session.session_id, phase))
            logger.info(
                "session %s: start reached, phase %s", session.session_id, phase.name.lower()
            )
        elif tracker.overdue():
            tick, time_s = self._labels(k)
            off_mm = math.dist(pedal, tracker.plan.to_mm)
            self._on_verdict(
                self.supervisor.trigger(
                    Kind.POSITION_ERROR, value=off_mm, threshold=REACHED_MM, tick=tick,
                    time_s=time_s,
                    message=f"approach did not reach the path's start: {off_mm:.1f} mm away "
                    f"{SETTLE_S:g} s after its planned end",
                ),
                k,
            )  # fmt: skip

    def _at_rest(self, reading: RobotState, command: Vec3, k: int, session: _Session) -> bool:
        assert session.ended_at_k is not None
        if (k - session.ended_at_k) * self.period_s >= FINISH_TIMEOUT_S:
            return True
        v1, v2, v3 = reading.velocities_mm_s
        return (
            command == _ZERO
            and abs(v1) <= REST_SPEED_MM_S
            and abs(v2) <= REST_SPEED_MM_S
            and abs(v3) <= REST_SPEED_MM_S
        )

    def _close_session(self, k: int) -> None:
        session = self._session
        if session is None:
            return
        self.telemetry.end()
        self._session = None
        period = self.period_s
        features = session.features.features() if session.features.n_samples >= 2 else None
        approach = session.approach
        active_s = session.active_ticks * period
        active_cycles = (
            session.counter.count - session.cycles_at_active_start
            if session.cycles_at_active_start is not None
            else 0
        )
        summary = SessionSummary(
            session_id=session.session_id,
            mode=session.spec.mode,
            final_state=self.machine.state,
            reason=session.end_reason or f"closed in state {self.machine.state.value}",
            duration_s=(session.last_tick + 1) * period if session.samples else 0.0,
            active_s=active_s,
            cycles=session.counter.count,
            active_cycles=active_cycles,
            distance_mm=session.distance_mm,
            active_distance_mm=session.active_distance_mm,
            mean_speed_mm_s=session.active_distance_mm / active_s if active_s > 0.0 else 0.0,
            rms_error_mm=(
                math.sqrt(session.error_sq_sum / session.error_count)
                if session.error_count
                else 0.0
            ),
            features=features,
            first_tick=0,
            last_tick=session.last_tick,
            samples=session.samples,
            telemetry_chunks=self.telemetry.session_chunks,
            dropped_samples=self.telemetry.dropped_samples - session.dropped_at_start,
            spasms=session.spasms,
            safety_events=session.safety_events,
            overruns=session.overruns,
            final_params=session.params,
            approach_s=None if approach is None else approach.running_s,
            approach_from_mm=None if approach is None else approach.first_plan.from_mm,
            approach_to_mm=None if approach is None else approach.first_plan.to_mm,
        )
        logger.info(
            "session %s closed (%s): %.1f s, %d cycles, %.0f mm",
            summary.session_id,
            summary.reason,
            summary.duration_s,
            summary.cycles,
            summary.distance_mm,
        )
        self._publish(summary)

    def _report_stalls(self, watchdog: Watchdog, k: int) -> None:
        self._stalls_seen = watchdog.stall_count
        tick, time_s = self._labels(k)
        for stall in watchdog.take_stalls():
            verdict = self.supervisor.trigger(
                Kind.LOOP_STALL, value=stall.silent_s, threshold=stall.timeout_s, tick=tick,
                time_s=time_s,
                message=f"control loop stalled for {stall.silent_s * 1e3:.1f} ms "
                f"(watchdog timeout {stall.timeout_s * 1e3:.1f} ms); actuators "
                + ("halted" if stall.halted else "halt FAILED"),
            )  # fmt: skip
            self._on_verdict(verdict, k)

    # --- helpers -------------------------------------------------------------------------------

    def _follow_state(self, transition: Transition) -> None:
        self._state_now = transition.to_state

    def _require(self, trigger: Trigger, what: str) -> None:
        # ``target`` raises a TransitionError naming the state and what it allows.
        if self.machine.target(trigger) is None:
            raise TransitionError(f"cannot {what} in state {self.state.value}")

    @staticmethod
    def _new_kalman(period_s: float) -> ScalarKalman:
        # The default process variance is per 2 ms sample; a random walk's variance grows with
        # time, so it scales with the period.
        return ScalarKalman(DEFAULT_PROCESS_VAR_N2 * period_s / 0.002, DEFAULT_MEASUREMENT_VAR_N2)


async def run_session(loop: ControlLoop, spec: SessionSpec, *, max_s: float) -> SessionSummary:
    """Run ``loop`` until ``spec``'s session has published its summary (or ``max_s`` of loop
    time passed); returns the summary. Starts the session unless it is already running or
    queued. Events seen on the way are put back on the stream. For simulations and tests.

    Raises ``TimeoutError`` if the session did not finish in time.
    """
    summary: list[SessionSummary] = []
    seen: list[LoopEvent] = []

    def finished() -> bool:
        if not len(loop.events):
            return False
        for event in loop.events.drain():
            seen.append(event)
            if isinstance(event, SessionSummary) and event.session_id == spec.session_id:
                summary.append(event)
        return bool(summary)

    if spec.session_id in (loop.session_id, loop.pending_session_id):
        pass
    elif loop.state in (State.READY, State.STOPPED):
        loop.start(spec)
    else:
        loop.start_when_ready(spec)
    await loop.run(until=finished, max_ticks=math.ceil(max_s / loop.period_s))
    for event in seen:
        loop.events.put(event)
    if not summary:
        raise TimeoutError(f"session {spec.session_id} did not finish within {max_s:g} s")
    return summary[0]


__all__ = [
    "CommandLimits",
    "ControlLoop",
    "LoopEvent",
    "LoopStatus",
    "ParamsChanged",
    "PauseCause",
    "PhaseChanged",
    "RequestRejected",
    "SessionSummary",
    "StateChanged",
    "limit_command",
    "run_session",
]
