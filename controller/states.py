"""The controller's state machine and the session program's phases.

The transition table is declared once, in ``TRANSITIONS`` and ``FROM_ANY`` below; the machine
(``StateMachine``) logs every entry and exit and counts ticks per state, so the control loop
only supplies behaviour. This mirrors CANOpenRobotController's ``StateMachine`` with its
``addTransitionFromAny`` for the fault path.

::

    idle ──arm──► ready ──start──► running ◄──resume── paused
                                     │  └────pause────►  │
                                     └──stop─► stopped ◄─stop┘   stopped ──start──► running
    any ──fault──► fault        any ──estop──► estop        (latched)
    fault / estop / stopped ──reset──► idle   (reset never moves the robot)

``fault`` is not entered from ``estop``: an emergency stop dominates a fault. A fault or an
emergency stop stays latched until an explicit ``reset``; the loop re-arms (idle → ready) only
once the robot reports healthy again.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from types import MappingProxyType
from typing import Final

logger = logging.getLogger(__name__)


class State(StrEnum):
    IDLE = "idle"
    READY = "ready"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPED = "stopped"
    FAULT = "fault"
    ESTOP = "estop"


class Trigger(StrEnum):
    ARM = "arm"
    START = "start"
    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"
    FAULT = "fault"
    ESTOP = "estop"
    RESET = "reset"


STATE_CODES: Final[Mapping[str, int]] = MappingProxyType(
    {
        State.IDLE.value: 0,
        State.READY.value: 1,
        State.RUNNING.value: 2,
        State.PAUSED.value: 3,
        State.STOPPED.value: 4,
        State.FAULT.value: 5,
        State.ESTOP.value: 6,
    }
)
"""State name → u8 code of the telemetry ``state`` column."""

LATCHED_STATES: Final = frozenset({State.FAULT, State.ESTOP})
SESSION_STATES: Final = frozenset({State.RUNNING, State.PAUSED})

TRANSITIONS: Final[Mapping[tuple[State, Trigger], State]] = MappingProxyType(
    {
        (State.IDLE, Trigger.ARM): State.READY,
        (State.READY, Trigger.START): State.RUNNING,
        (State.STOPPED, Trigger.START): State.RUNNING,
        (State.RUNNING, Trigger.PAUSE): State.PAUSED,
        (State.PAUSED, Trigger.RESUME): State.RUNNING,
        (State.RUNNING, Trigger.STOP): State.STOPPED,
        (State.PAUSED, Trigger.STOP): State.STOPPED,
        (State.FAULT, Trigger.RESET): State.IDLE,
        (State.ESTOP, Trigger.RESET): State.IDLE,
        (State.STOPPED, Trigger.RESET): State.IDLE,
    }
)
"""The ordinary transitions: (from state, trigger) → to state."""


@dataclass(frozen=True, slots=True)
class FromAny:
    """A transition registered once for every state (CORC's ``addTransitionFromAny``)."""

    target: State
    excluded: frozenset[State] = frozenset()


FROM_ANY: Final[Mapping[Trigger, FromAny]] = MappingProxyType(
    {
        Trigger.FAULT: FromAny(State.FAULT, excluded=frozenset({State.ESTOP})),
        Trigger.ESTOP: FromAny(State.ESTOP),
    }
)


class TransitionError(ValueError):
    """A trigger that the current state does not accept."""


@dataclass(frozen=True, slots=True)
class Transition:
    """One state change: ``tick`` is the loop tick at which it took effect."""

    from_state: State
    to_state: State
    trigger: Trigger
    tick: int
    reason: str

    def __reduce__(self) -> tuple[type[Transition], tuple[State, State, Trigger, int, str]]:
        # Pickled by value: a compiled frozen dataclass cannot be restored field by field.
        return Transition, (self.from_state, self.to_state, self.trigger, self.tick, self.reason)


Listener = Callable[[Transition], None]


class StateMachine:
    """Applies triggers through the declared table, logs entry/exit and counts ticks.

    ``fire`` raises ``TransitionError`` for a trigger the current state does not accept.
    A from-any trigger fired while already in its target state (or in an excluded state) is
    not an error: the latched state simply stays and ``fire`` returns None.
    """

    def __init__(
        self,
        initial: State = State.IDLE,
        transitions: Mapping[tuple[State, Trigger], State] = TRANSITIONS,
        from_any: Mapping[Trigger, FromAny] = FROM_ANY,
    ) -> None:
        self._state = initial
        self._transitions = transitions
        self._from_any = from_any
        self._listeners: list[Listener] = []
        self.ticks_in_state = 0
        self.ticks_by_state: dict[State, int] = dict.fromkeys(State, 0)
        logger.info("state machine starts in %s", initial.value)

    @property
    def state(self) -> State:
        return self._state

    @property
    def latched(self) -> bool:
        """True in ``fault`` or ``estop``: only ``reset`` leaves."""
        return self._state in LATCHED_STATES

    def add_listener(self, listener: Listener) -> None:
        """Call ``listener(transition)`` after every state change."""
        self._listeners.append(listener)

    def target(self, trigger: Trigger) -> State | None:
        """The state ``trigger`` would lead to now, or None if it would be ignored.

        Raises ``TransitionError`` when the trigger is not accepted in the current state.
        """
        rule = self._from_any.get(trigger)
        if rule is not None:
            if self._state == rule.target or self._state in rule.excluded:
                return None
            return rule.target
        target = self._transitions.get((self._state, trigger))
        if target is None:
            allowed = sorted(t.value for (s, t) in self._transitions if s == self._state)
            allowed += sorted(t.value for t in self._from_any)
            raise TransitionError(
                f"cannot {trigger.value} in state {self._state.value}"
                f" (allowed: {', '.join(allowed)})"
            )
        return target

    def can_fire(self, trigger: Trigger) -> bool:
        """True when ``trigger`` would change the state now."""
        try:
            return self.target(trigger) is not None
        except TransitionError:
            return False

    def fire(self, trigger: Trigger, *, tick: int, reason: str = "") -> Transition | None:
        """Apply ``trigger`` at loop tick ``tick``; returns the transition made, if any."""
        target = self.target(trigger)
        if target is None:
            return None
        transition = Transition(self._state, target, trigger, tick, reason)
        logger.info(
            "tick %d: exit %s after %d ticks (%s%s)",
            tick,
            self._state.value,
            self.ticks_in_state,
            trigger.value,
            f": {reason}" if reason else "",
        )
        self._state = target
        self.ticks_in_state = 0
        logger.info("tick %d: enter %s", tick, target.value)
        for listener in self._listeners:
            listener(transition)
        return transition

    def tick(self) -> None:
        """Count one control tick spent in the current state."""
        self.ticks_in_state += 1
        self.ticks_by_state[self._state] += 1


class Phase(IntEnum):
    """Program phase of a running session; the value is the telemetry ``phase`` code."""

    WARMUP = 0
    ACTIVE = 1
    COOLDOWN = 2
    APPROACH = 3
    """Position control from where the pedal stood to the path's start (``controller.approach``);
    its code is 3 so that the older phases keep theirs in stored telemetry."""
    PASSIVE = 4
    """A passive segment of a segmented program (the planner moves the leg)."""
    ASSISTED = 5
    """An active-assisted segment of a segmented program (FPVC with a minimum speed)."""


PHASE_CODES: Final[Mapping[str, int]] = MappingProxyType(
    {
        "approach": Phase.APPROACH.value,
        "warmup": Phase.WARMUP.value,
        "active": Phase.ACTIVE.value,
        "cooldown": Phase.COOLDOWN.value,
        "passive": Phase.PASSIVE.value,
        "assisted": Phase.ASSISTED.value,
    }
)
"""Phase name → u8 code of the telemetry ``phase`` column."""

PASSIVE_PHASES: Final = frozenset({Phase.WARMUP, Phase.COOLDOWN, Phase.PASSIVE})
"""Phases in which the planner moves the leg along the path (no FPVC)."""

WORKING_PHASES: Final = frozenset({Phase.ACTIVE, Phase.ASSISTED})
"""Phases in which the patient works (FPVC): active minutes and features count these."""


class ProgramPhases:
    """Sequences approach → warm-up (passive) → active (FPVC) → cool-down (passive) → done, or
    with ``segments`` approach → the segments in order → done.

    With ``approach=True`` the program starts in the approach, which ends only when the loop
    calls ``end_approach`` (the pedal reached the path's start: a place, not a time).

    Durations are counted in ticks spent *running*: a pause does not eat into the program.
    The active phase ends when ``active_ticks`` have run or ``cycle_target`` cycles were
    completed during it, whichever comes first (at least one must be given, each ≥ 1).
    A passive phase of zero ticks is skipped.

    ``segments`` (phase, ticks ≥ 1) replaces warm-up, active and cool-down (which must then be
    0, None, None and 0): each segment runs its ticks in its phase (``Phase.PASSIVE``,
    ``Phase.ASSISTED`` or ``Phase.ACTIVE``); ``segment`` is the index of the current one and
    ``step`` reports the start of every segment, also one in the same phase as the last.
    """

    def __init__(
        self,
        *,
        warmup_ticks: int,
        active_ticks: int | None,
        cycle_target: int | None,
        cooldown_ticks: int,
        approach: bool = False,
        segments: list[tuple[Phase, int]] | None = None,
    ) -> None:
        self.segment_phases: list[Phase] = []
        self.segment_ticks: list[int] = []
        if segments:
            if warmup_ticks or cooldown_ticks or active_ticks is not None or cycle_target:
                raise ValueError("a program of segments has no warm-up, active phase or cool-down")
            for phase, ticks in segments:
                if ticks < 1:
                    raise ValueError(f"every segment needs ticks >= 1, got {ticks}")
                self.segment_phases.append(phase)
                self.segment_ticks.append(ticks)
        elif active_ticks is None and cycle_target is None:
            raise ValueError("the active phase needs a duration or a cycle target")
        if warmup_ticks < 0 or cooldown_ticks < 0:
            raise ValueError(
                f"warmup_ticks and cooldown_ticks must be >= 0, got {warmup_ticks}, "
                f"{cooldown_ticks}"
            )
        if (active_ticks is not None and active_ticks < 1) or (
            cycle_target is not None and cycle_target < 1
        ):
            raise ValueError(
                f"active_ticks and cycle_target must be >= 1, got {active_ticks}, {cycle_target}"
            )
        self.segmented = bool(self.segment_phases)
        self.segment = 0
        self.warmup_ticks = warmup_ticks
        self.active_ticks = active_ticks
        self.cycle_target = cycle_target
        self.cooldown_ticks = cooldown_ticks
        if self.segmented:
            self.phase = self.segment_phases[0]
        else:
            self.phase = Phase.WARMUP if warmup_ticks > 0 else Phase.ACTIVE
        if approach:
            self.phase = Phase.APPROACH
        self.phase_code = int(self.phase)
        self.done = False
        self.ticks_in_phase = 0

    def step(self, active_cycles: int) -> Phase | None:
        """Decide the phase of the running tick about to be executed, and count it.

        ``active_cycles`` is the number of cycles completed so far in the active phase. Returns
        the new phase when this tick starts one (a segmented program: when it starts a
        segment), else None. When the program is over, ``done`` becomes True instead (the phase
        attribute keeps its last value) and the tick is not counted. ``phase_code`` is
        ``int(phase)``, kept for the telemetry hot path.
        """
        if self.done:
            return None
        if self.phase is Phase.APPROACH:
            self.ticks_in_phase += 1
            return None
        changed: Phase | None = None
        if self.segmented:
            if self.ticks_in_phase >= self.segment_ticks[self.segment]:
                if self.segment + 1 >= len(self.segment_ticks):
                    self.done = True
                    return None
                self.segment += 1
                changed = self._enter(self.segment_phases[self.segment])
            self.ticks_in_phase += 1
            return changed
        if self.phase is Phase.WARMUP and self.ticks_in_phase >= self.warmup_ticks:
            changed = self._enter(Phase.ACTIVE)
        if self.phase is Phase.ACTIVE and (
            (self.active_ticks is not None and self.ticks_in_phase >= self.active_ticks)
            or (self.cycle_target is not None and active_cycles >= self.cycle_target)
        ):
            if self.cooldown_ticks > 0:
                changed = self._enter(Phase.COOLDOWN)
            else:
                self.done = True
                return None
        if self.phase is Phase.COOLDOWN and self.ticks_in_phase >= self.cooldown_ticks:
            self.done = True
            return None
        self.ticks_in_phase += 1
        return changed

    def end_approach(self) -> Phase:
        """Leave the approach for the warm-up (or the active phase without one; a segmented
        program: its first segment); returns it.

        Raises ``ValueError`` outside the approach.
        """
        if self.phase is not Phase.APPROACH:
            raise ValueError(f"end_approach in phase {self.phase.name.lower()}")
        if self.segmented:
            return self._enter(self.segment_phases[0])
        return self._enter(Phase.WARMUP if self.warmup_ticks > 0 else Phase.ACTIVE)

    def _enter(self, phase: Phase) -> Phase:
        self.phase = phase
        self.phase_code = int(phase)
        self.ticks_in_phase = 0
        return phase
