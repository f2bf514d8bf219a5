"""The state-transition stage of the control loop (tick step 5 of DESIGN.md §2) and what it
does on the way: the supervisor's verdicts, the queued requests of other tasks, the program's
own transitions (arming, a pending start, phases, the approach, the spasm pause, the end), the
start and close of a session and the events that say so.

``LoopTransitions`` is a base of ``ControlLoop`` (``controller.loop``), which owns the state
these methods read and write (declared below for the type checker); its tick calls them.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Final

from controller.approach import REACHED_MM, SETTLE_S, ApproachTracker
from controller.arming import ArmingGate
from controller.device import DeviceConfig, HardLimits
from controller.fpvc import FPVCParams
from controller.kalman import DEFAULT_MEASUREMENT_VAR_N2, DEFAULT_PROCESS_VAR_N2, ScalarKalman
from controller.kinematics import Geometry, Vec3
from controller.limiter import CommandLimits
from controller.loop_events import (
    DirectionChanged,
    LoopEvent,
    ParamsChanged,
    PauseCause,
    PhaseChanged,
    RequestRejected,
    SegmentStarted,
    Source,
    StateChanged,
)
from controller.robot.base import Robot, RobotError, RobotFlags, RobotState
from controller.safety import Action, Kind, SafetySupervisor, Verdict
from controller.session import SafetyConfig, SessionSpec
from controller.session_run import SessionRun
from controller.states import SESSION_STATES, Phase, State, StateMachine, TransitionError, Trigger
from controller.telemetry import BoundedQueue, TelemetryBuffer
from controller.watchdog import Watchdog

logger = logging.getLogger("controller.loop")  # the loop's log, as before the split

REST_SPEED_MM_S: Final = 0.5
"""Every actuator slower than this (measured) counts as at rest, mm/s."""

FINISH_TIMEOUT_S: Final = 2.0
"""A session that ended is closed after this long even if the actuators never came to rest."""

_ZERO: Vec3 = (0.0, 0.0, 0.0)  # not Final: a compiled Final float tuple reads as unset (mypyc)
_ENABLED: Final = int(RobotFlags.ENABLED)
_NOT_READY: Final = int(RobotFlags.ESTOP_INPUT | RobotFlags.DRIVE_FAULT)
_IDLE: Final = State.IDLE
_READY: Final = State.READY
_RUNNING: Final = State.RUNNING
_PAUSED: Final = State.PAUSED
_ACTIVE: Final = Phase.ACTIVE
_APPROACH: Final = Phase.APPROACH

BACKOFF_SLACK_S: Final = 1.0
"""A spasm's back-off ends at the latest this long after its planned time (distance / speed,
doubled for the ramps): a path's end or a pedal held by the spasm must not keep it going."""


@dataclass(frozen=True, slots=True)
class QueuedRequest:
    """A request of another task, applied at the next tick boundary."""

    kind: str
    request_id: str | None = None
    spec: SessionSpec | None = None
    params: FPVCParams | None = None
    source: Source = "controller"
    by: str | None = None


class LoopTransitions:
    """Step 5 of the tick and the session's start and close (see the module text)."""

    robot: Robot
    device: DeviceConfig
    geometry: Geometry
    limits: HardLimits
    period_s: float
    machine: StateMachine
    supervisor: SafetySupervisor
    telemetry: TelemetryBuffer
    events: BoundedQueue[LoopEvent]
    _state_now: State
    _session: SessionRun | None
    _pending_spec: SessionSpec | None
    _requests: deque[QueuedRequest]
    _kalman: ScalarKalman
    _limits: CommandLimits
    _arming: ArmingGate
    _default_safety: SafetyConfig
    _zc_threshold_n: float | None
    _approach: bool
    _pedal: Vec3
    _base_s: float
    _base_k: int
    _link_ok: bool
    _needs_enable: bool
    _estop_robot: bool
    _estop_by: str | None
    _mcf_filtered_n: float
    _stalls_seen: int
    _command: Vec3
    _reading: RobotState | None

    @property
    def session_id(self) -> str | None:
        return None if self._session is None else self._session.session_id

    @staticmethod
    def _new_kalman(period_s: float) -> ScalarKalman:
        # The default process variance is per 2 ms sample; a random walk's variance grows with
        # time, so it scales with the period.
        return ScalarKalman(DEFAULT_PROCESS_VAR_N2 * period_s / 0.002, DEFAULT_MEASUREMENT_VAR_N2)

    def _labels(self, k: int) -> tuple[int, float]:
        session = self._session
        tick = k - session.k0 if session is not None else k
        return tick, tick * self.period_s

    def _publish(self, event: LoopEvent) -> None:
        self.events.put(event)

    def _fire(self, trigger: Trigger, k: int, reason: str, request_id: str | None = None,
              by: str | None = None) -> bool:  # fmt: skip
        transition = self.machine.fire(trigger, tick=k, reason=reason)
        if transition is None:
            return False
        tick, time_s = self._labels(k)
        self._publish(
            StateChanged(
                tick, time_s, self.session_id, transition.from_state, transition.to_state,
                trigger, reason, request_id, by,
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
            by, self._estop_by = (self._estop_by if requested else None), None
            if self._fire(Trigger.ESTOP, k, reason, by=by) or requested:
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
                self._spasm_response(session)

    @staticmethod
    def _spasm_response(session: SessionRun) -> None:
        """Release or reverse (``safety.spasm_response``): back off along the path before the
        hold; reverse also flips the motion when the hold ends. The approach holds only."""
        safety = session.spec.safety
        if safety.spasm_response == "hold" or session.program.phase is _APPROACH:
            return
        planned_s = 2.0 * safety.spasm_release_mm / safety.spasm_release_speed_mm_s
        session.start_backoff(session.spec.ticks(planned_s + BACKOFF_SLACK_S))
        session.flip_on_resume = safety.spasm_response == "reverse"

    def _check_reverse(self, session: SessionRun | None, state: State) -> None:
        if session is None or state is not State.RUNNING:
            raise TransitionError(f"cannot reverse in state {state.value}: only a running "
                                  "session changes direction")  # fmt: skip
        if session.is_line:
            raise TransitionError("cannot reverse a CPM session: the patient's push sets its "
                                  "heading")  # fmt: skip
        if session.program.phase is _APPROACH:
            raise TransitionError("cannot reverse during the approach to the path's start")
        if session.reverse_pending:
            raise TransitionError("a reversal is already under way")

    def _resumed(self, k: int, session: SessionRun) -> None:
        """After any resume: the spasm response "reverse" flips the motion now."""
        session.end_backoff()
        if session.flip_on_resume:
            session.flip_on_resume = False
            direction = session.flip_direction()
            if direction is not None:
                tick, time_s = self._labels(k)
                self._publish(
                    DirectionChanged(tick, time_s, session.session_id, direction, "spasm")
                )
                logger.info("session %s: direction %s after a spasm", session.session_id,
                            direction)  # fmt: skip

    def _at_standstill(self) -> bool:
        """The command written is zero and every actuator measures at rest."""
        reading = self._reading
        if reading is None or self._command != _ZERO:
            return False
        v1, v2, v3 = reading.velocities_mm_s
        return abs(v1) <= REST_SPEED_MM_S and abs(v2) <= REST_SPEED_MM_S \
            and abs(v3) <= REST_SPEED_MM_S  # fmt: skip

    def _finish_reversal(self, k: int, session: SessionRun) -> None:
        session.reverse_pending = False
        session.override = session.backoff
        direction = session.flip_direction()
        assert direction is not None  # a CPM session is refused before
        tick, time_s = self._labels(k)
        self._publish(
            DirectionChanged(tick, time_s, session.session_id, direction, "therapist",
                             session.reverse_by, session.reverse_request_id)
        )  # fmt: skip
        logger.info("session %s: direction %s (asked by %s)", session.session_id, direction,
                    session.reverse_by)  # fmt: skip

    def _start_segment(self, k: int, session: SessionRun) -> None:
        """Segment ``program.segment`` begins at this tick: its settings, its events."""
        index = session.program.segment
        segment, before = session.enter_segment(index)
        tick, time_s = self._labels(k)
        if session.params != before:
            self._publish(ParamsChanged(tick, time_s, session.session_id, before,
                                        session.params, "controller"))  # fmt: skip
        self._publish(PhaseChanged(tick, time_s, session.session_id, session.program.phase))
        self._publish(
            SegmentStarted(
                tick, time_s, session.session_id, index, segment.training,
                None if session.is_line else session.direction, segment.label,
            )
        )  # fmt: skip
        logger.info("session %s: segment %d (%s)", session.session_id, index, segment.training)

    def _end_session(self, k: int, reason: str) -> None:
        session = self._session
        if session is not None and session.ended_at_k is None:
            session.ended_at_k = k
            session.end_reason = reason
            session.pause_cause = None

    def _reject(self, request: QueuedRequest, k: int, reason: str) -> None:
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

    def _apply(self, request: QueuedRequest, k: int) -> None:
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
                session.end_backoff()  # a therapist's pause holds the pedal where it is
                return
            machine.target(Trigger.PAUSE)
            self._fire(Trigger.PAUSE, k, "paused by request", request.request_id, request.by)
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
            self._fire(Trigger.RESUME, k, "resumed by request", request.request_id, request.by)
            if session is not None:
                session.pause_cause = None
                self._resumed(k, session)
        elif kind == "stop":
            machine.target(Trigger.STOP)
            self._fire(Trigger.STOP, k, "stopped by request", request.request_id, request.by)
            self._end_session(k, "stopped by request")
        elif kind == "reverse":
            self._check_reverse(session, machine.state)
            assert session is not None
            session.reverse_pending = True
            session.override = True
            session.reverse_by = request.by
            session.reverse_request_id = request.request_id
        elif kind == "reset":
            machine.target(Trigger.RESET)
            if session is not None:
                self._close_session(k)
            self._fire(Trigger.RESET, k, f"reset by {request.by}", request.request_id, request.by)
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
        self.supervisor.set_leg(spec.leg)  # rom_limit: the patient's joint angles every tick
        session = SessionRun(spec, k, self._zc_threshold_n, approach)
        session.dropped_at_start = self.telemetry.dropped_samples
        self._session = session
        self.telemetry.begin(spec.session_id)
        self._fire(Trigger.START, k, f"session {spec.session_id} ({spec.mode})", request_id)
        if session.program.segmented and session.program.phase is not _APPROACH:
            self._start_segment(k, session)
        else:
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
                self._reject(QueuedRequest("start", spec=spec), k, str(exc))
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
            if session.reverse_pending and self._at_standstill():
                self._finish_reversal(k, session)
            start = session.cycles_at_active_start
            new_phase = program.step(0 if start is None else session.counter.count - start)
            if new_phase is not None and program.segmented:
                self._start_segment(k, session)
            elif new_phase is not None:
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
            and not session.backoff
            and abs(self._kalman.value) <= session.spec.safety.spasm_threshold_n
        ):
            self._fire(Trigger.RESUME, k, "spasm pause over: resuming at reduced speed")
            session.pause_cause = None
            session.reduced_ticks_left = session.spec.ticks(session.spec.safety.reduced_speed_s)
            self._resumed(k, session)

    def _approach_progress(self, k: int, session: SessionRun) -> None:
        """End the approach once the pedal is at the path's start; fault when it is overdue."""
        tracker = session.approach
        pedal = self._pedal
        if tracker is None or tracker.reached(pedal):
            phase = session.program.end_approach()
            if session.program.segmented:
                self._start_segment(k, session)
                return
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

    def _at_rest(self, reading: RobotState, command: Vec3, k: int, session: SessionRun) -> bool:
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
        summary = session.summary(self.machine.state, self.period_s,
                                  self.telemetry.session_chunks,
                                  self.telemetry.dropped_samples)  # fmt: skip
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


__all__ = ["FINISH_TIMEOUT_S", "REST_SPEED_MM_S", "LoopTransitions", "QueuedRequest"]
