"""``PatientCoach``: tells the simulator's virtual patient when to pedal, from the loop's events.

The patient pedals while the session runs and rests while it is paused: the virtual patient
keeps trying to hold its cadence, and against a held pedal its effort would wind up to its full
strength, far above the spasm threshold a resume must be under. It rests while the robot brings
the pedal to the path's start (a person is asked to relax then) and starts pedalling when the
program begins. It runs wherever the patient lives: beside the loop, in the loop's process.
"""

from __future__ import annotations

from collections.abc import Callable

from controller.loop import LoopEvent, PhaseChanged, SessionSummary, StateChanged
from controller.robot.patient import VirtualPatient
from controller.session import SessionSpec
from controller.states import Phase, State


class PatientCoach:
    """Starts and ends the patient's task on loop events (off the tick).

    Args:
        patient: the simulator's virtual patient.
        state: the loop's state now.
        spec_of: the spec of a session by id (None when unknown: the patient then stays idle).
    """

    def __init__(
        self,
        patient: VirtualPatient,
        state: Callable[[], State],
        spec_of: Callable[[str | None], SessionSpec | None],
    ) -> None:
        self.patient = patient
        self._state = state
        self._spec_of = spec_of
        self._phase: Phase | None = None

    def observe(self, event: LoopEvent) -> None:
        patient = self.patient
        if isinstance(event, PhaseChanged):
            self._phase = event.phase
            if event.phase is Phase.APPROACH:
                if patient.in_task:
                    patient.end_task()
            elif not patient.in_task and self._state() is State.RUNNING:
                self._start_task(event.session_id)
        elif isinstance(event, StateChanged):
            if event.to_state is State.RUNNING:
                if event.from_state is State.PAUSED and self._phase is not Phase.APPROACH:
                    self._start_task(event.session_id)
            elif patient.in_task:
                patient.end_task()
        elif isinstance(event, SessionSummary) and patient.in_task:
            patient.end_task()

    def _start_task(self, session_id: str | None) -> None:
        spec = self._spec_of(session_id)
        if spec is not None:
            self.patient.start_task(spec.trajectory.build(), spec.mode, spec.direction)


__all__ = ["PatientCoach"]
