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

Where each stage lives: ``ControlLoop._tick`` calls one method per stage, named for it
(``_read``, ``_kinematics``, ``_locate``, ``_supervise``, ``_transitions``, ``_plan_stage``,
``_limit``, ``_write``, ``_record``); the transitions themselves (verdicts, requests, the
program, a session's start and close) are ``controller.loop_transitions``; what a session
accumulates and its summary, ``controller.session_run``; the events and the status,
``controller.loop_events``; the maths, the pure core modules each stage calls.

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

import asyncio
import logging
import math
from collections import deque
from collections.abc import Callable
from typing import Final

from controller.approach import GAIN_PER_S
from controller.arming import DEFAULT_ARM_AFTER_TICKS, ArmingGate
from controller.clock import Clock, SimClock
from controller.device import DeviceConfig
from controller.fpvc import (
    Direction,
    FPVCParams,
    PlannerError,
)
from controller.kinematics import (
    JointAngles,
    KinematicsError,
    Vec3,
    forward_angles,
)
from controller.limiter import CommandLimits, limit_command
from controller.loop_events import (
    DirectionChanged,
    LoopEvent,
    LoopStatus,
    ParamsChanged,
    PauseCause,
    PhaseChanged,
    RequestRejected,
    SegmentStarted,
    SessionSummary,
    Source,
    StateChanged,
)
from controller.loop_transitions import (
    FINISH_TIMEOUT_S,
    REST_SPEED_MM_S,
    LoopTransitions,
    QueuedRequest,
)
from controller.plan_command import (
    active_command,
    approach_command,
    assisted_command,
    passive_command,
)
from controller.robot.base import CommandRejected, Robot, RobotError, RobotFlags, RobotState
from controller.robot.sim import SimRobot
from controller.safety import (
    OK,
    Kind,
    SafetyInputs,
    SafetySupervisor,
    SupervisorFlags,
    Verdict,
)
from controller.session import DEFAULT_SAFETY, SafetyConfig, SessionLimitError, SessionSpec
from controller.session_run import SessionRun
from controller.states import (
    LATCHED_STATES,
    SESSION_STATES,
    STATE_CODES,
    Phase,
    State,
    StateMachine,
    Transition,
    TransitionError,
    Trigger,
)
from controller.telemetry import BoundedQueue, TelemetryBuffer
from controller.trajectory import PathPoint, TrajectoryError
from controller.watchdog import EmergencyHalt, Watchdog

logger = logging.getLogger(__name__)

_ZERO: Vec3 = (0.0, 0.0, 0.0)  # not Final: a compiled Final float tuple reads as unset (mypyc)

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
_ASSISTED: Final = Phase.ASSISTED
_APPROACH: Final = Phase.APPROACH
_NOWHERE: Final = PathPoint(_ZERO, _ZERO, 0.0, 0.0, 0.0, 0.0)
"""``where`` of a tick whose pedal was not located on the path (the approach plans without)."""


class ControlLoop(LoopTransitions):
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
        lateness: called at the start of every tick with how late it started after its
            deadline, s (the loop process's shared histogram, ``controller.channels``).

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
        lateness: Callable[[float], object] | None = None,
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
        self._lateness = lateness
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
        self._requests: deque[QueuedRequest] = deque()
        self._inputs = SafetyInputs()
        self._session: SessionRun | None = None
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
        self._estop_by: str | None = None
        self._estop_requested = False
        self._estop_robot = False
        self._link_ok = True
        self._link_ever_up = False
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
        self._requests.append(QueuedRequest("start", request_id, spec=spec))

    def start_when_ready(self, spec: SessionSpec) -> None:
        """Start ``spec`` as soon as the loop is ready (e.g. right after start-up).

        Raises ``SessionLimitError`` like ``start``.
        """
        spec.validate_for(self.device)
        self._pending_spec = spec

    def pause(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Pause the running session (controlled stop, then hold). ``by``: the user who asked,
        named on the resulting :class:`StateChanged` (also for resume, stop and estop)."""
        if self.state is not State.PAUSED:
            self._require(Trigger.PAUSE, "pause")
        self._requests.append(QueuedRequest("pause", request_id, by=by))

    def resume(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Resume a paused session (refused while the backend link is down)."""
        self._require(Trigger.RESUME, "resume")
        if not self._link_ok:
            raise TransitionError("cannot resume while the backend link is lost")
        if self._storage_error is not None:
            raise TransitionError(f"cannot resume: the journal failed ({self._storage_error})")
        self._requests.append(QueuedRequest("resume", request_id, by=by))

    def stop(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """End the session now with a controlled stop (no cool-down)."""
        self._require(Trigger.STOP, "stop")
        self._requests.append(QueuedRequest("stop", request_id, by=by))

    def reverse(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Reverse a running MOTomed session's direction: a controlled stop to rest, the flip
        (a :class:`DirectionChanged` naming ``by``), then on in the same segment.

        Raises ``TransitionError`` for a CPM session, outside ``running``, during the
        approach, or while a reversal is already under way.
        """
        self._check_reverse(self._session, self.state)
        self._requests.append(QueuedRequest("reverse", request_id, by=by))

    def estop(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Emergency stop: judged as a safety trigger in the very next tick (any state)."""
        self._estop_requested = True
        self._estop_by = by
        logger.warning("emergency stop requested%s", f" ({request_id})" if request_id else "")

    def reset(self, *, by: str = "controller", request_id: str | None = None) -> None:
        """Leave fault, estop or stopped for idle; never moves the robot (re-arms once it is
        healthy)."""
        self._require(Trigger.RESET, "reset")
        self._requests.append(QueuedRequest("reset", request_id, by=by))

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
            QueuedRequest("set_params", request_id, params=params, source=source, by=by)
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
            if self._link_ever_up:
                logger.warning("backend link lost")
            else:  # the link client's start: nothing was lost yet
                logger.info("backend link not connected yet")
        self._link_ok = False

    def link_restored(self) -> None:
        """The backend link is back; motion resumes only on an explicit ``resume()``."""
        if not self._link_ok:
            logger.info("backend link %s", "restored" if self._link_ever_up else "connected")
        self._link_ok = True
        self._link_ever_up = True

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
        # Virtual time jumps to the deadline without a coroutine per tick (``SimClock.jump_to``);
        # a subclass may wait otherwise (tests make late clocks), so only SimClock itself.
        sim_clock = clock if type(clock) is SimClock else None
        if self.watchdog is not None:
            self.watchdog.start()
        interrupted: BaseException | None = None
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
                deadline_s = self._base_s + (self._k - self._base_k) * self.period_s
                if sim_clock is None:
                    await clock.sleep_until(deadline_s)
                elif sim_clock.jump_to(deadline_s):
                    await asyncio.sleep(0)
        except BaseException as exc:
            # Held and raised again after the zero command, not awaited in a ``finally``: in
            # the compiled loop (mypyc) an await inside an except or finally block leaves the
            # exception set in the thread's state across the suspension (it resurfaced in
            # another task).
            interrupted = exc
        self._running = False
        if self.watchdog is not None:
            self.watchdog.stop()
        self._command = _ZERO
        try:
            await self.robot.command(_ZERO)
        except RobotError as exc:
            logger.error("could not command zero velocity on exit: %s", exc)
        if interrupted is not None:
            raise interrupted

    # --- the tick ------------------------------------------------------------------------------

    async def _tick(self) -> None:
        # The stages in DESIGN.md §2's order, each a method named for it; what one stage hands
        # the next stays in locals and arguments (attribute traffic would cost the hot path).
        k = self._k
        now_s, late_s, flags = self._keep_time(k)
        # A simulated robot answers at once: no coroutine per exchange (_read_sim, _write_sim).
        robot = self.robot
        sim = robot if isinstance(robot, SimRobot) else None
        reading = await self._read() if sim is None else self._read_sim(sim)  # 1. read the robot
        if reading is None:
            await self._tick_without_state(k)
            return
        lengths = reading.lengths_mm
        pedal, angles, kinematics_error = self._kinematics(lengths)  # 2. forward kinematics
        session = self._session
        where = _NOWHERE
        if session is not None and kinematics_error is None:  # 3. trajectory
            found, kinematics_error = self._locate(session, pedal)
            if found is not None:
                where = found
        mcf = reading.mcf_n
        # A non-finite reading must not poison the filter; the supervisor faults on it.
        filtered = self._kalman.update(mcf) if mcf - mcf == 0.0 else self._kalman.value
        robot_flags = int(reading.flags)
        verdict = self._supervise(  # 4. safety checks
            k, session, reading, robot_flags, pedal, filtered, where, kinematics_error, now_s,
            late_s,
        )  # fmt: skip
        flags |= await self._transitions(k, verdict, robot_flags)  # 5. state transitions
        if self._session is not session and kinematics_error is None:
            # A session began at this tick: locate the pedal on its path before planning.
            session = self._session
            if session is not None:
                found, kinematics_error = self._locate(session, pedal)
                if found is not None:
                    where = found
        session = self._session
        state = self._state_now
        v_n = v_t = 0.0
        planned = _ZERO
        if (
            (state is _RUNNING or (state is _PAUSED and session is not None and session.backoff))
            and session is not None
            and (
                where is not _NOWHERE
                or (session.program.phase is _APPROACH and kinematics_error is None)
            )
        ):
            # 6.–7. planning and the inverse Jacobian
            planned, v_n, v_t, plan_flags = self._plan_stage(k, session, pedal, angles,
                                                             filtered, where)  # fmt: skip
            flags |= plan_flags
            state = self._state_now
        command, limited = self._limit(state, planned, lengths)  # 8. command limiting
        if sim is None or self._estop_robot:
            command = await self._write(k, command)  # 9. write the command
        else:
            command = self._write_sim(k, sim, command)
        self._record(  # 10. telemetry and session figures
            k, session, state, reading, robot_flags, pedal, command, v_n, v_t, filtered, where,
            kinematics_error, flags | limited,
        )  # fmt: skip
        self.machine.tick()

    # --- the stages ----------------------------------------------------------------------------

    def _keep_time(self, k: int) -> tuple[float, float, int]:
        """The tick's start (clock s), its lateness after its deadline (s) and the deadline
        flag; counts overruns, feeds the arming gate, beats the watchdog."""
        period = self.period_s
        now_s = self.clock.now()
        late_s = now_s - (self._base_s + (k - self._base_k) * period)
        if self._lateness is not None:
            self._lateness(late_s)
        flags = 0
        if late_s >= period:
            self._missed_streak += 1
            self.overruns += 1
            flags = _F_LATE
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
        return now_s, late_s, flags

    async def _read(self) -> RobotState | None:
        """1. The robot's state; on a failed exchange the last one (None: never any)."""
        try:
            reading = await self.robot.read()
        except RobotError as exc:
            return self._read_failed(exc)
        return self._read_answered(reading)

    def _read_sim(self, robot: SimRobot) -> RobotState | None:
        """1. ``_read`` from a simulated robot, without the await."""
        try:
            reading = robot.read_now()
        except RobotError as exc:
            return self._read_failed(exc)
        return self._read_answered(reading)

    def _read_failed(self, exc: RobotError) -> RobotState | None:
        self.comm_errors += 1
        if not self._comm_failing:
            logger.error("robot read failed: %s", exc)
            self._comm_failing = True
        return self._reading

    def _read_answered(self, reading: RobotState) -> RobotState:
        if self._comm_failing:
            logger.info("robot answers again after %d failed exchanges", self.comm_errors)
            self._comm_failing = False
        self._reading = reading
        return reading

    def _kinematics(self, lengths: Vec3) -> tuple[Vec3, JointAngles | None, str | None]:
        """2. Forward kinematics: the pedal (the last one on an error), its joint angles and
        the error, if any."""
        try:
            pedal, angles = forward_angles(lengths, self.geometry)
        except KinematicsError as exc:
            return self._pedal, None, f"forward kinematics: {exc}"
        self._pedal = pedal  # a session begun at this tick plans its approach from here
        return pedal, angles, None

    @staticmethod
    def _locate(session: SessionRun, pedal: Vec3) -> tuple[PathPoint | None, str | None]:
        """3. Trajectory: the pedal on the session's path (closest point, tangent, signed
        error, phase), or None and the error (none in the approach, which may begin off it)."""
        try:
            return session.trajectory.locate(pedal), None
        except TrajectoryError as exc:
            # Off the path (say, on the circle's axis) is where an approach may begin.
            if session.program.phase is not _APPROACH:
                return None, f"trajectory: {exc}"
            return None, None

    def _supervise(  # noqa: PLR0917 - the tick's own locals, handed on positionally
        self,
        k: int,
        session: SessionRun | None,
        reading: RobotState,
        robot_flags: int,
        pedal: Vec3,
        filtered: float,
        where: PathPoint,
        kinematics_error: str | None,
        now_s: float,
        late_s: float,
    ) -> Verdict:
        """4. Safety checks: the supervisor's verdict on this tick's inputs."""
        s = self._inputs
        if session is not None:
            stick = k - session.k0
            s.tick = stick
            s.time_s = stick * self.period_s
        else:
            s.tick = k
            s.time_s = k * self.period_s
        s.now_s = now_s
        s.lengths_mm = reading.lengths_mm
        s.velocities_mm_s = reading.velocities_mm_s
        s.mcf_n = reading.mcf_n
        s.mcf_filtered_n = filtered
        s.timestamp_s = reading.timestamp_s
        s.force_timestamp_s = reading.force_timestamp_s
        s.flags = robot_flags
        s.commanded_mm_s = self._command
        s.pedal_mm = pedal
        if session is not None and session.program.phase is _APPROACH and session.approach:
            # Until the path's start is reached the error judged is the approach's own.
            s.error_mm = session.approach.tracking_error_mm(pedal)
            s.approaching = True
        else:
            s.error_mm = where.signed_error_mm
            s.approaching = False
        s.kinematics_error = kinematics_error
        state = self._state_now
        s.missed_deadlines = 0 if state is _IDLE else self._missed_streak
        s.late_s = late_s
        s.link_ok = self._link_ok
        s.estop_requested = self._estop_requested
        self._estop_requested = False
        s.session_active = state in SESSION_STATES
        s.running = state is _RUNNING
        return self.supervisor.check(s)

    async def _transitions(self, k: int, verdict: Verdict, robot_flags: int) -> int:
        """5. State transitions: the supervisor's verdict, the reports of other tasks, the
        queued requests, then the program's own; returns the telemetry flags they set."""
        flags = 0
        if verdict is not OK:
            flags = _F_TRIGGERED
            self._on_verdict(verdict, k)
        while self._reports:
            flags |= _F_TRIGGERED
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
        return flags

    def _plan_stage(  # noqa: PLR0917 - the tick's own locals, handed on positionally
        self,
        k: int,
        session: SessionRun,
        pedal: Vec3,
        angles: JointAngles | None,
        filtered: float,
        where: PathPoint,
    ) -> tuple[Vec3, float, float, int]:
        """6.–7. Planning and the inverse Jacobian: actuator velocities, V_n, V_t and the
        telemetry flags (a planning failure or a non-finite plan is a safety trigger and plans
        nothing)."""
        flags = 0
        try:
            planned, v_n, v_t = self._plan(session, pedal, angles, filtered, where)
        except (KinematicsError, PlannerError, TrajectoryError) as exc:
            planned = _ZERO
            v_n = v_t = 0.0
            flags = _F_TRIGGERED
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
                flags = _F_TRIGGERED
                self._on_verdict(verdict, k)
        if session.reduced_ticks_left:
            flags |= _F_REDUCED
        return planned, v_n, v_t, flags

    def _limit(self, state: State, planned: Vec3, lengths: Vec3) -> tuple[Vec3, int]:
        """8. Command limiting (speed, acceleration, stroke); zero at once when latched."""
        if state in LATCHED_STATES:
            return _ZERO, 0
        return limit_command(planned, self._command, lengths, self._limits)

    async def _write(self, k: int, command: Vec3) -> Vec3:
        """9. Write the command (an e-stop first when one is due); returns what was sent."""
        robot = self.robot
        if self._estop_robot:
            self._estop_robot = False
            try:
                await robot.estop()
            except RobotError as exc:
                logger.error("robot e-stop not confirmed: %s", exc)
        try:
            await robot.command(command)
        except RobotError as exc:
            command = self._write_failed(k, command, exc)
        self._command = command
        return command

    def _write_sim(self, k: int, robot: SimRobot, command: Vec3) -> Vec3:
        """9. ``_write`` to a simulated robot, without the await (no e-stop due)."""
        try:
            robot.command_now(command)
        except RobotError as exc:
            command = self._write_failed(k, command, exc)
        self._command = command
        return command

    def _write_failed(self, k: int, command: Vec3, exc: RobotError) -> Vec3:
        """What was sent when the command failed: zero when the robot rejected it."""
        if isinstance(exc, CommandRejected):
            tick, time_s = self._labels(k)
            self._on_verdict(
                self.supervisor.trigger(
                    Kind.NON_FINITE, value=1.0, threshold=0.0, tick=tick, time_s=time_s,
                    message=f"robot rejected the command: {exc}",
                ),
                k,
            )  # fmt: skip
            return _ZERO
        self.comm_errors += 1
        if not self._comm_failing:
            logger.error("robot command failed: %s", exc)
            self._comm_failing = True
        return command

    def _record(  # noqa: PLR0917 - the tick's own locals, handed on positionally
        self,
        k: int,
        session: SessionRun | None,
        state: State,
        reading: RobotState,
        robot_flags: int,
        pedal: Vec3,
        command: Vec3,
        v_n: float,
        v_t: float,
        filtered: float,
        where: PathPoint,
        kinematics_error: str | None,
        flags: int,
    ) -> None:
        """10. Telemetry: the status figures, the session's figures and its sample."""
        mcf = reading.mcf_n
        error_mm = where.signed_error_mm
        self._pedal = pedal
        self._error_mm = error_mm
        self._mcf_n = mcf
        self._mcf_filtered_n = filtered
        self._v_t_mm_s = v_t
        if session is None:
            return
        if session.pause_cause is PauseCause.SPASM:
            flags |= _F_SPASM
        if not self._link_ok:
            flags |= _F_LINK
        phase = session.program.phase
        counting = where is not _NOWHERE and phase is not _APPROACH
        cycles = session.add_tick(
            pedal, where.along_mm if counting else None, kinematics_error is None,
            state is _RUNNING and (phase is _ACTIVE or phase is _ASSISTED), filtered, error_mm,
        )  # fmt: skip
        stick = k - session.k0
        px, py, pz = pedal
        l1, l2, l3 = reading.lengths_mm
        c1, c2, c3 = command
        m1, m2, m3 = reading.velocities_mm_s
        self.telemetry.append(
            stick, stick * self.period_s, _STATE_CODE[state], session.program.phase_code,
            robot_flags | flags, px, py, pz, l1, l2, l3, c1, c2, c3, m1, m2, m3,
            v_n, v_t, mcf, filtered, error_mm, where.phase, cycles,
        )  # fmt: skip
        session.samples += 1
        session.last_tick = stick
        if session.ended_at_k is not None and self._at_rest(reading, command, k, session):
            self._close_session(k)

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
        session: SessionRun,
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
        if session.override:
            return self._plan_override(session, pedal, angles, where)
        # The planner, the cut after a spasm, the speed cap and the inverse Jacobian run in one
        # compiled call (controller.plan_command).
        resume = spec.safety.resume_speed_factor if session.reduced_ticks_left else None
        phase = session.program.phase
        if phase is _ACTIVE:
            planned = active_command(
                pedal, angles, filtered_n, trajectory, params, session.direction, where,
                self.geometry, self._max_pedal_speed, resume,
            )  # fmt: skip
        elif phase is _ASSISTED:
            shuttle = session.shuttle
            heading = shuttle.update(where.along_mm) if shuttle is not None else 1
            planned = assisted_command(
                pedal, angles, filtered_n, trajectory, params, session.direction,
                session.assist_min_speed_mm_s, heading, where, self.geometry,
                self._max_pedal_speed, resume,
            )  # fmt: skip
            if shuttle is not None and planned[2] != 0.0:
                # The patient's push sets the heading the minimum speed keeps when it fades.
                shuttle.heading = 1 if planned[2] > 0.0 else -1
        else:
            heading = session.shuttle.update(where.along_mm) if session.shuttle is not None else 1
            planned = passive_command(
                pedal, angles, trajectory, session.passive_speed_mm_s, session.direction,
                params, heading, where, self.geometry, self._max_pedal_speed, resume,
            )  # fmt: skip
        if session.is_line:
            v_t = planned[2]
            if v_t != 0.0:
                session.travel = 1 if v_t > 0.0 else -1
        if session.reduced_ticks_left:
            session.reduced_ticks_left -= 1
        return planned

    def _plan_override(
        self, session: SessionRun, pedal: Vec3, angles: JointAngles | None, where: PathPoint
    ) -> tuple[Vec3, float, float]:
        """A spasm's back-off along the path (``safety.spasm_release_*``), else rest: the
        controlled stop of a reversal (the limiter's deceleration ramps the command down)."""
        if not session.backoff:
            return _ZERO, 0.0, 0.0
        safety = session.spec.safety
        if session.backoff_from_mm is None:
            session.backoff_from_mm = where.along_mm
        travelled = session.path_distance_mm(where.along_mm, session.backoff_from_mm)
        session.backoff_ticks_left -= 1
        if travelled >= safety.spasm_release_mm or session.backoff_ticks_left <= 0:
            session.end_backoff()
            # The hold of the spasm pause begins where the back-off ended.
            session.resume_at_k = self._k + session.spec.ticks(safety.spasm_pause_s)
            return _ZERO, 0.0, 0.0
        heading = session.backoff_heading
        direction: Direction = "ccw" if heading > 0 else "cw"
        return passive_command(
            pedal, angles, session.trajectory, safety.spasm_release_speed_mm_s, direction,
            session.params, heading, where, self.geometry, self._max_pedal_speed, None,
        )  # fmt: skip

    # --- helpers -------------------------------------------------------------------------------

    def _follow_state(self, transition: Transition) -> None:
        self._state_now = transition.to_state

    def _require(self, trigger: Trigger, what: str) -> None:
        # ``target`` raises a TransitionError naming the state and what it allows.
        if self.machine.target(trigger) is None:
            raise TransitionError(f"cannot {what} in state {self.state.value}")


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
    "FINISH_TIMEOUT_S",
    "REST_SPEED_MM_S",
    "CommandLimits",
    "ControlLoop",
    "DirectionChanged",
    "LoopEvent",
    "LoopStatus",
    "ParamsChanged",
    "PauseCause",
    "PhaseChanged",
    "RequestRejected",
    "SegmentStarted",
    "SessionSummary",
    "Source",
    "StateChanged",
    "limit_command",
    "run_session",
]
